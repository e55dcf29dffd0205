"""pendata.transitions: a dataset's transitions in the control env's own encoding, and the plant option."""
import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import pendata
from pendata import store
from pendata.env import ENV_ACTIONS, OBS_SETS, PenSimVectorEnv, deviation_inputs, deviation_of_inputs
from pendata.generate import GenerateConfig, generate
from pendata.sim.recipes import Recipe
from pendata.transitions import Transitions, TransitionsError
from pendata.variants import make_variant


def run(*args):
    return subprocess.run([sys.executable, "-m", "pendata.cli", *args], capture_output=True, text=True)


def env_rollout(seeds, obs, dt_minutes=12.0, steps=None):
    """The env's observations (batches x steps + 1 x n_obs), rewards and terminations under the recipe (action 0)."""
    env = PenSimVectorEnv(len(seeds), obs=obs, dt_minutes=dt_minutes)
    o, _ = env.reset(seed=list(seeds))
    obs_, rew, term = [o], [], []
    while not env.done and (steps is None or len(rew) < steps):
        o, r, t, tr, _ = env.step(np.zeros((len(seeds), len(ENV_ACTIONS)), np.float32))
        assert not tr.any()
        obs_.append(o)
        rew.append(r)
        term.append(t)
    return np.stack(obs_, 1), np.stack(rew, 1), np.stack(term, 1)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("troot")


@pytest.fixture(scope="module")
def recipe_env(root):
    """Recipe batches on the env's plant (the PAA loop on)."""
    return generate(GenerateConfig(batches=2, strategy="recipe", plant="env"), root, name="recipe-env")


@pytest.fixture(scope="module")
def mixed(root):
    """IndPenSim's mix on its own plant: recipe, operator, APC and fault batches."""
    return generate(GenerateConfig(batches=10, seed=5), root, name="mixed")


def test_rewards_sum_to_each_batchs_yield_and_recipe_actions_are_zero(recipe_env):
    tr = pendata.transitions(recipe_env.path)
    assert isinstance(tr, Transitions) and len(tr) == 2 * 1150
    yields = dict(zip(tr.episode_info["strategy"], tr.episode_info["yield_kg"]))
    assert set(yields) == {"recipe"}
    for i, seed in enumerate(tr.episode_ids):
        sl = tr.episode_slice(i)
        assert np.all(tr.episode[sl] == seed) and np.array_equal(tr.step[sl], np.arange(1150))
        # float32 rewards summed in float64: the batch's yield to its float32 rounding (about 1e-4 kg of 3000)
        assert tr.rewards[sl].astype(np.float64).sum() == pytest.approx(tr.episode_info["yield_kg"][i], rel=1e-7)
        assert tr.terminations[sl].tolist() == [False] * 1149 + [True]
    assert tr.rewards.dtype == np.float32 and tr.actions.dtype == np.float32 and tr.observations.dtype == np.float32
    assert not tr.truncations.any() and np.array_equal(tr.dones, tr.terminations)
    assert np.array_equal(tr.actions, np.zeros((len(tr), 6), np.float32))       # the recipe is action 0, exactly
    assert tr.clipped == dict.fromkeys(ENV_ACTIONS, 0) and tr.clipped_steps == 0 and tr.missing_steps == 0
    assert tr.episode_starts.tolist() == [0, 1150] and tr.episode_lengths.tolist() == [1150, 1150]
    assert tr.source["id"] == recipe_env.id and tr.source["fingerprint"] == recipe_env.manifest["fingerprint"]
    # within an episode the next observation is the following observation
    assert np.array_equal(tr.next_observations[:1149], tr.observations[1:1150])


@pytest.mark.parametrize("obs", ["online", "oracle"])
def test_observations_equal_the_envs_for_the_same_seeds_on_the_same_plant(recipe_env, obs):
    tr = pendata.transitions(recipe_env.id, obs=obs, root=recipe_env.path.parent)
    assert tr.obs_names == OBS_SETS[obs]
    env_obs, env_rew, env_term = env_rollout(tr.episode_ids, obs)
    for i in range(len(tr.episode_ids)):
        sl = tr.episode_slice(i)
        assert np.array_equal(tr.observations[sl], env_obs[i, :-1])             # bit for bit
        assert np.array_equal(tr.next_observations[sl], env_obs[i, 1:])
        assert np.array_equal(tr.rewards[sl], env_rew[i].astype(np.float32))
        assert np.array_equal(tr.terminations[sl], env_term[i])


def test_the_default_plant_is_not_the_envs(root, recipe_env):
    """IndPenSim's recipe batches take the PAA feed from the recipe; the env's plant runs the PAA loop."""
    own = generate(GenerateConfig(batches=2, strategy="recipe"), root, name="recipe-own")
    a, b = pendata.transitions(own.path), pendata.transitions(recipe_env.path)
    assert np.array_equal(a.episode_ids, b.episode_ids)
    k = OBS_SETS["online"].index("Fpaa")
    assert np.array_equal(a.observations[:40, k], b.observations[:40, k])        # the loop starts at 10 h
    assert not np.array_equal(a.observations[:, k], b.observations[:, k])
    assert np.array_equal(a.actions, b.actions)                                   # both are the recipe: action 0
    assert own.manifest["config"].get("plant") is None and recipe_env.manifest["config"]["plant"] == "env"
    assert not any(pq.read_table(own.path / "data" / "batches-train.parquet").column("paa_control").to_pylist())
    assert all(pq.read_table(recipe_env.path / "data" / "batches-train.parquet").column("paa_control").to_pylist())
    assert "Plant: `env`" in (recipe_env.path / "README.md").read_text()
    assert "Plant: `indpensim`" in (own.path / "README.md").read_text()


def test_the_plant_option_leaves_the_default_config_and_reuse_alone(tmp_path):
    assert "plant" not in GenerateConfig().to_dict()
    assert GenerateConfig.from_dict(GenerateConfig().to_dict()) == GenerateConfig()
    cfg = GenerateConfig(plant="env")
    assert cfg.to_dict()["plant"] == "env" and GenerateConfig.from_dict(cfg.to_dict()) == cfg
    r = run("generate", "--batches", "2", "--out", str(tmp_path / "r"), "--plant", "moon")
    assert r.returncode == 2 and "invalid choice: 'moon'" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run("generate", "--batches", "2", "--strategy", "recipe", "--out", str(tmp_path / "r"), "--plant", "env",
            "--quiet")
    assert r.returncode == 0, r.stderr
    info = run("info", "pensim/indpensim-v1", "--root", str(tmp_path / "r"))
    assert "plant env" in info.stdout


def test_actions_invert_the_envs_encoding_and_what_it_cannot_reproduce_is_clipped_and_counted(mixed):
    tr = pendata.transitions(mixed.path)
    strat = tr.episode_info["strategy"]
    assert sorted(set(strat)) == ["apc", "fault", "operator", "recipe"]
    assert np.all(np.abs(tr.actions) <= 1.0)
    # the logged inputs of every step, against the recipe of the env's clock
    steps = pa.concat_tables([pq.read_table(p) for p in sorted((mixed.path / "data").glob("steps-*.parquet"))])
    base = Recipe().table(0.2, 1150)
    n_bad, n_bad_steps = dict.fromkeys(ENV_ACTIONS, 0), 0
    for i, seed in enumerate(tr.episode_ids):
        rows = steps.filter(pa.compute.equal(steps.column("batch"), int(seed)))
        u = np.stack([rows.column(c).to_numpy() for c in (*ENV_ACTIONS, "Fpaa")], axis=1)[1:]
        a = tr.actions[tr.episode_slice(i)].astype(np.float64)
        gap, room = np.abs(u[:, :6] - base[:, :6]), 0.1 * base[:, :6]
        assert not np.any((room > 0) & (np.abs(gap - room) < 1e-9 * room))     # no input on the border
        outside = (gap > room) | ((base[:, :6] == 0) & (u[:, :6] != 0))
        # where the encoding reproduces the input, the env's forward map gives it back (to float32 rounding)
        back = deviation_inputs(base, a)[:, :6]
        ok = ~outside
        assert np.allclose(back[ok], u[:, :6][ok], rtol=1e-6, atol=1e-9)
        # where it cannot, the action sits at the bound on the input's side
        assert np.all(np.abs(a[outside & (base[:, :6] != 0)]) == 1.0)
        for j, c in enumerate(ENV_ACTIONS):
            n_bad[c] += int(outside[:, j].sum())
        n_bad_steps += int(outside.any(axis=1).sum())
        assert np.array_equal(tr.clipped_step[tr.episode_slice(i)], outside.any(axis=1))
        if strat[i] in ("recipe", "apc"):
            assert not a.any(), strat[i]
        if strat[i] == "operator":
            assert outside[:, 0].any()           # the PRBS on the sugar feed goes past +-10 % of the recipe
    assert tr.clipped == n_bad and tr.clipped_steps == n_bad_steps and tr.clipped["Fs"] > 0 and tr.clipped["Fg"] > 0
    assert f"Fs {n_bad['Fs']}" in tr.summary()
    # without them: what is left is reproducible by the env's actions, the episodes and their order kept
    kept = tr.select(~tr.clipped_step)
    assert len(kept) == len(tr) - n_bad_steps and not kept.clipped_step.any() and np.all(np.abs(kept.actions) < 1)
    assert np.array_equal(kept.observations, tr.observations[~tr.clipped_step])
    assert np.array_equal(kept.rewards, tr.rewards[~tr.clipped_step])
    assert kept.episode_ids.tolist() == tr.episode_ids.tolist() and kept.episode_lengths.sum() == len(kept)
    for i in range(len(tr.episode_ids)):
        assert kept.episode_lengths[i] == int((~tr.clipped_step[tr.episode_slice(i)]).sum())
        assert np.all(kept.episode[kept.episode_slice(i)] == tr.episode_ids[i])
    with pytest.raises(ValueError, match="bool mask"):
        tr.select(np.ones(3, bool))


def test_deviation_of_inputs_is_the_inverse_and_a_zero_recipe_value_gives_zero():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 200, (50, 7))
    base[:5, 4] = 0.0                                           # no discharge in the recipe there
    a = rng.uniform(-1, 1, (50, 6))
    u = deviation_inputs(base, a)
    back = deviation_of_inputs(base, u)
    assert np.allclose(back[5:], a[5:], rtol=0, atol=1e-12)
    assert np.all(back[:5, 4] == 0.0) and np.allclose(np.delete(back[:5], 4, axis=1), np.delete(a[:5], 4, axis=1))
    # beyond the encoding's range it is not clipped (the caller clips and counts)
    assert deviation_of_inputs(np.full(7, 100.0), np.full(7, 150.0))[0] == pytest.approx(5.0)


def test_splits_and_bad_requests(mixed, tmp_path):
    whole = pendata.transitions(mixed.path)
    parts = [pendata.transitions(mixed.path, split=s) for s in store.SPLITS]
    assert sum(len(p) for p in parts) == len(whole)
    assert sorted(np.concatenate([p.episode_ids for p in parts]).tolist()) == sorted(whole.episode_ids.tolist())
    assert all(set(p.episode_info["split"]) == {s} for p, s in zip(parts, store.SPLITS))
    with pytest.raises(TransitionsError, match="unknown observation set 'truth'"):
        pendata.transitions(mixed.path, obs="truth")
    with pytest.raises(TransitionsError, match="unknown split 'dev'"):
        pendata.transitions(mixed.path, split="dev")
    with pytest.raises(TransitionsError, match=r"no state estimates .* --kalman ukf"):
        pendata.transitions(mixed.path, obs="estimated")
    with pytest.raises(store.StoreError, match="no dataset pensim/nothing"):
        pendata.transitions("pensim/nothing", root=tmp_path)


def test_pendata_transitions_is_callable_before_and_after_its_module_is_imported(recipe_env):
    code = ("import pendata; a = len(pendata.transitions({p!r})); import pendata.transitions as m; "
            "from pendata.transitions import transitions; b = len(pendata.transitions({p!r})); "
            "print(a, b, len(transitions({p!r})), len(m({p!r})))").format(p=str(recipe_env.path))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["2300"] * 4


def test_an_irregular_dataset_is_refused(root, recipe_env):
    irr = make_variant(recipe_env.id, "irregular", root)
    with pytest.raises(TransitionsError, match="not on a regular control interval"):
        pendata.transitions(irr.path)


@pytest.mark.slow
def test_estimated_equals_the_envs_own_ukf_on_the_same_seeds(root):
    """The UKF variant and the env's online UKF filter the same rows with the same assays.

    Tolerance: the observations are compared as float32, within 1e-5 of each value (and 1e-6 absolute).
    Both run pendata.estimation.Estimator('ukf') with default noise on the same logged inputs; they differ
    only in how a row's time is formed (the env's k * dt_h against the dataset's t_h column), a float64
    round-off that the filter could carry far below float32 resolution. In practice they are bit-identical.
    A 60-min dataset keeps it cheap (230 filter steps) and checks a non-default control interval.
    """
    parent = generate(GenerateConfig(batches=1, seed=3, strategy="recipe", plant="env", dt_minutes=60.0), root,
                      name="recipe-env-60min")
    ukf = make_variant(parent.id, "kalman", root, method="ukf")
    tr = pendata.transitions(ukf.path, obs="estimated")
    assert tr.obs_names == OBS_SETS["estimated"] and tr.dt_minutes == 60.0 and len(tr) == 230
    env_obs, env_rew, _ = env_rollout(tr.episode_ids, "estimated", dt_minutes=60.0)
    n_online = len(OBS_SETS["online"])
    assert np.array_equal(tr.observations[:, :n_online], env_obs[0, :-1, :n_online])
    assert np.allclose(tr.observations, env_obs[0, :-1], rtol=1e-5, atol=1e-6)
    assert np.allclose(tr.next_observations, env_obs[0, 1:], rtol=1e-5, atol=1e-6)
    assert np.array_equal(tr.rewards, env_rew[0].astype(np.float32))
    assert np.array_equal(tr.actions, np.zeros_like(tr.actions))
    # an EKF variant is another estimator than the env's: refused
    ekf = make_variant(parent.id, "kalman", root, method="ekf")
    with pytest.raises(TransitionsError, match="EKF estimates"):
        pendata.transitions(ekf.path, obs="estimated")
    assert json.loads((ukf.path / "manifest.json").read_text())["config"]["method"] == "ukf"
