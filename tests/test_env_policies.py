"""The control environment, the baselines, the metrics and `policies evaluate`."""
import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from operators import load_pretrained
from pendata import simulate
from pendata.env import ENV_ACTIONS, OBS_SETS, PenSimEnv, PenSimVectorEnv
from pendata.sim.engine import RECORD
from policies.baselines import LearnedMPCPolicy, MPCConfig, MPCPolicy, RecipePolicy
from policies.evaluate import run_policy
from policies.metrics import batch_metrics, summarize, tracking

from .inprocess import run_main


@pytest.mark.parametrize("obs", sorted(OBS_SETS))
def test_check_env_passes(obs):
    env = gym.make("pendata/PenSim-v0", obs=obs).unwrapped
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (len(OBS_SETS[obs]),)


def test_the_recipe_through_the_env_reproduces_simulate_exactly():
    env = PenSimEnv()
    env.reset(seed=7)
    rewards = []
    while True:
        _, r, term, _, info = env.step(np.zeros(len(ENV_ACTIONS)))
        rewards.append(r)
        if term:
            break
    ref = simulate([7]).table.column("yield_kg").to_numpy()[1:]
    assert np.array_equal(np.array(rewards), ref)
    assert info["plant_steps"] == 1150 and info["constraint_violations"] == 0


def test_the_vector_env_equals_single_envs_and_resets_by_seed():
    v = PenSimVectorEnv(3)
    obs, _ = v.reset(seed=[4, 5, 6])
    single = PenSimEnv()
    o1, _ = single.reset(seed=5)
    assert np.array_equal(obs[1], o1)
    a = np.tile(np.array([0.5, -0.2, 0.1, 0.0, 0.0, 0.3], dtype=np.float32), (3, 1))
    for _ in range(50):
        obs, r, *_ = v.step(a)
        o1, r1, *_ = single.step(a[1])
    assert np.array_equal(obs[1], o1) and r[1] == r1
    again = PenSimEnv()
    assert np.array_equal(again.reset(seed=5)[0], single.reset(seed=5)[0])


def test_bad_actions_are_clipped_and_counted_never_a_crash():
    env = PenSimEnv()
    env.reset(seed=1)
    _, r, _, _, info = env.step(np.array([np.nan, 5.0, -3.0, 0, 0, 0]))
    assert np.isfinite(r) and info["constraint_violations"] == 1
    _, _, _, _, info = env.step(np.zeros(6))
    assert info["constraint_violations"] == 1
    absolute = PenSimEnv(action_mode="absolute")
    absolute.reset(seed=1)
    _, _, _, _, info = absolute.step(np.array([1e6, 22, 30, 0.6, 0, 0]))
    assert info["constraint_violations"] == 1


def test_tracking_metrics_match_hand_computed_values():
    y = np.array([28.0, 29.0, 31.0])
    t = np.array([1.0, 2.0, 3.0])
    m = tracking(y, 30.0, t)
    # errors 2, 1, -1
    assert m["MAE"] == pytest.approx(4 / 3)
    assert m["MSE"] == pytest.approx(6 / 3)
    assert m["ITAE"] == pytest.approx((1 * 2 + 2 * 1 + 3 * 1) / 3)
    assert m["ITSE"] == pytest.approx((1 * 4 + 2 * 1 + 3 * 1) / 3)
    rows = {"t_h": np.array([0.0, 1, 2, 3]), "X": np.array([0.5, 24, 25, 26]), "P": np.array([0, 28, 29, 31.0]),
            "yield_kg": np.array([0, 1, 2, 3.0])}
    b = batch_metrics(rows, {"P": 30.0}, violations=2)
    assert b["yield_kg"] == 6 and b["final_P_g_L"] == 31 and b["P_MAE"] == pytest.approx(4 / 3)
    assert b["plant_steps"] == 3 and b["constraint_violations"] == 2
    s = summarize([{"a": 1.0}, {"a": 3.0}])
    assert s["a"]["mean"] == 2 and s["a"]["std"] == pytest.approx(np.sqrt(2))
    with pytest.raises(ValueError):
        tracking(np.ones(3), 1.0, np.ones(2))


def test_the_perfect_model_mpc_is_never_worse_than_the_recipe_and_here_better():
    seeds = [111]
    rec = run_policy(RecipePolicy(), seeds)
    mpc = run_policy(MPCPolicy(MPCConfig(population=8, iterations=2, every_h=60.0, block_h=60.0)), seeds)
    gain = mpc["summary"]["yield_kg"]["mean"] - rec["summary"]["yield_kg"]["mean"]
    assert gain > 10.0
    assert mpc["model_steps_per_batch"] > 0


def test_policies_evaluate_cli(tmp_path):
    out = tmp_path / "eval.json"
    r = subprocess.run([sys.executable, "-m", "policies.cli", "evaluate", "--policy", "recipe", "--seeds", "3-4",
                        "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "| recipe |" in r.stdout
    res = json.loads(out.read_text())
    assert res[0]["policy"] == "recipe" and len(res[0]["per_batch"]) == 2
    assert res[0]["per_batch"][0]["yield_kg"] == pytest.approx(simulate([3]).yields[0], rel=1e-12)
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    r = subprocess.run([sys.executable, "-m", "policies.cli", "evaluate", "--policy", "recipe", "--seeds", "3",
                        "--track", "P=25", "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0 and "P_MAE" in json.loads(out.read_text())[0]["per_batch"][0]
    assert "X_MAE" not in json.loads(out.read_text())[0]["per_batch"][0]


@pytest.mark.parametrize("args,msg", [
    (["--policy", "td3", "--seeds", "1"], "choose from"),
    (["--policy", "mpc-psychic", "--seeds", "1"], "choose from"),
    (["--policy", "recipe", "--seeds", "1,x"], "malformed seed list"),
    (["--policy", "recipe", "--seeds", "1", "--obs", "x"], "--obs"),
    (["--policy", "recipe", "--seeds", "1", "--track", "P=thirty"], "channel=target"),
    (["--policy", "mpc:nope", "--seeds", "1", "--obs", "oracle"], "neither a checkpoint"),
    (["--policy", "mpc:mlp-pensim-v1", "--seeds", "1"], "use obs 'estimated' or 'oracle'"),
    (["--policy", "mpc:mlp-pensim-v1", "--seeds", "1", "--obs", "oracle", "--mpc-minutes", "18"],
     "multiple of the plant's 12-min")])
def test_policies_evaluate_refuses_bad_input(args, msg):
    r = run_main("policies.cli", "evaluate", *args)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_policies_evaluate_names_the_mechanistic_mpc_by_what_it_knows():
    from policies.baselines import KNOWLEDGE, MPCConfig
    from policies.cli import _make_policy

    for kn in KNOWLEDGE[1:]:
        p = _make_policy(f"mpc-{kn}", MPCConfig(), "online")
        assert isinstance(p, MPCPolicy) and p.knowledge == kn and p.name == f"mpc-{kn}"
        # the estimated levels read the environment's filter whatever --obs says; the others clone the plant
        assert p.obs == ("estimated" if kn.startswith("estimated") else None)


def _recipe_run_with_learned_mpc_history(model, seed, until):
    env = PenSimVectorEnv(1, obs="oracle")
    o, _ = env.reset(seed=[seed])
    pol = LearnedMPCPolicy(model, MPCConfig())
    pol.reset(env)
    rewards, preds = [], {}
    for k in range(env.n_steps):
        pol.observe(o, env, k)
        if k in until:
            preds[k] = float(pol.evaluate(env, k, np.zeros((1, 1, pol.n_blocks, 1)))[0, 0])
        o, r, *_ = env.step(np.zeros((1, len(ENV_ACTIONS)), np.float32))
        rewards.append(r[0])
    return preds, np.array(rewards)


def test_the_learned_mpc_predicts_the_recipe_batch_from_its_observed_history():
    model = load_pretrained("fno-pensim-v1")
    for seed in (5, 111):
        preds, rewards = _recipe_run_with_learned_mpc_history(model, seed, (500,))
        truth = rewards[500:].sum()               # the penicillin still to come after 100 h, about 2100-2400 kg
        assert abs(preds[500] / truth - 1) < 0.15


def test_the_learned_mpc_plans_from_observations_alone_and_beats_the_recipe_here():
    """It needs no simulator: an env stand-in with only the schedule and the recipe gives the same actions."""
    from types import SimpleNamespace

    model = load_pretrained("mlp-pensim-v1")
    cfg = MPCConfig(population=8, iterations=2, every_h=60.0, block_h=60.0)
    seeds = [111]
    learned = run_policy(LearnedMPCPolicy(model, cfg, name="mpc:mlp"), seeds, obs="oracle")
    rec = run_policy(RecipePolicy(), seeds)
    gain = learned["summary"]["yield_kg"]["mean"] - rec["summary"]["yield_kg"]["mean"]
    assert gain > 50.0                           # +165 kg when written: the MLP model favours more sugar late on
    assert learned["policy"] == "mpc:mlp" and learned["model_steps_per_batch"] > 0

    env = PenSimVectorEnv(1, obs="oracle")
    o, _ = env.reset(seed=seeds)
    stand_in = SimpleNamespace(dt_h=env.dt_h, n_steps=env.n_steps, seeds=env.seeds, recipe=env.recipe,
                               obs_names=env.obs_names, num_batches=1)
    real, blind = LearnedMPCPolicy(model, cfg), LearnedMPCPolicy(model, cfg)
    real.reset(env)
    blind.reset(stand_in)
    for _ in range(350):                          # replans at 8.2 h and 68.2 h
        a = real.act(o, env)
        assert np.array_equal(a, blind.act(o, stand_in))
        o, *_ = env.step(a)
    assert real.replans == blind.replans == 2 and np.abs(real.plan).sum() > 0


def test_the_learned_mpc_refuses_observations_without_its_states():
    pol = LearnedMPCPolicy(load_pretrained("mlp-pensim-v1"))
    with pytest.raises(ValueError, match="estimated"):
        pol.check_observations(OBS_SETS["online"])
    pol.check_observations(OBS_SETS["estimated"])
    pol.check_observations(OBS_SETS["oracle"])


def test_the_estimated_observations_track_the_hidden_states():
    env = PenSimVectorEnv(1, obs="estimated")
    o, _ = env.reset(seed=[101])
    names = env.obs_names
    for _ in range(400):                                          # 80 h, past several assays
        o, *_ = env.step(np.zeros((1, len(ENV_ACTIONS)), np.float32))
    row = env.rows[0]
    for c, rel in (("X", 0.05), ("P", 0.15), ("PAA", 0.15), ("NH3", 0.15), ("viscosity", 0.3), ("CO2_d", 0.05)):
        truth = row[RECORD.index(c)]
        assert abs(o[0, names.index(f"{c}_hat")] - truth) < rel * truth, c
        assert 0 < o[0, names.index(f"{c}_std")] < 0.5 * truth, c
    assert abs(o[0, names.index("S_hat")] - row[RECORD.index("S")]) < 0.5     # g/L; S sits near zero when fed


def test_a_policy_that_names_its_channels_reads_them_by_name_from_a_set_that_grew():
    """hybrid-fno-pensim-v4 was trained before the estimated set held the dissolved CO2: it finds its channels
    by name in today's set and acts as on its own; an actor that reads a whole set refuses another one."""
    from dataclasses import replace

    from policies import load_pretrained
    from policies.networks import ActorPolicy, PolicyError

    pol = load_pretrained("hybrid-fno-pensim-v4")
    env = PenSimVectorEnv(1, obs="estimated")
    assert "CO2_d_hat" in env.obs_names and "CO2_d_hat" not in pol.config.obs_names
    o, _ = env.reset(seed=[201])
    pol.reset(env)
    mine = [pol.config.obs_names.index(c if c in pol.config.obs_names else f"{c}_hat") for c in pol.config.inputs]
    theirs = [env.obs_names.index(c if c in env.obs_names else f"{c}_hat") for c in pol.config.inputs]
    old = np.zeros((1, len(pol.config.obs_names)), np.float32)
    old[:, mine] = o[:, theirs]
    assert np.array_equal(pol.act(o, env), ActorPolicy(pol.config, pol.actor).act(old))
    whole = ActorPolicy(replace(pol.config, inputs=(), obs_mean=(0.0,) * len(pol.config.obs_names),
                                obs_std=(1.0,) * len(pol.config.obs_names)), pol.actor)
    with pytest.raises(PolicyError, match="gives another"):
        whole.reset(env)


def test_the_estimated_plant_is_the_filters_state_and_parameters_and_replays_offline():
    """PlantView.estimated_plant: the UKF's state and four parameters, nominal otherwise, no disturbances;
    filter_rows replays the same filter over recorded rows; the estimated MPC plans on it."""
    from pendata.env import filter_rows
    from pendata.sim import model as m
    from pendata.sim.disturbances import NOMINAL_BASE

    env = PenSimVectorEnv(2, obs="estimated")
    env.reset(seed=[121, 122])
    rows = [env.rows]
    for _ in range(300):                                          # 60 h: several assays reported
        env.step(np.zeros((2, len(ENV_ACTIONS)), np.float32))
        rows.append(env.rows)
    rows = np.stack(rows, axis=1)
    truth = env.clone_plant(1, batch=1)
    est = env.estimated_plant(3, batch=1)
    y, base = env.filter_state(1)
    np.testing.assert_array_equal(est.Y, np.tile(y, (3, 1)))
    np.testing.assert_array_equal(est.BASE, np.tile(base, (3, 1)))
    assert not est.DIST.any() and base[3] == NOMINAL_BASE[3]
    from pendata.sim import control as ctl

    loops = [i for i in range(ctl.N_CTRL) if i != ctl.C_MUX]
    np.testing.assert_array_equal(est.C[:, loops], np.repeat(truth.C[:, loops], 3, axis=0))  # the plant's loops
    assert truth.C[0, ctl.C_MUX] == truth.BASE[0, 1] and (est.C[:, ctl.C_MUX] == base[1]).all()  # growth uncapped
    # measured states exact; the filtered ones and the identified parameters near the batch's, not the truth
    assert est.Y[0, m.V] == truth.Y[0, m.V] and est.Y[0, m.P] != truth.Y[0, m.P]
    assert abs(est.Y[0, m.P] / truth.Y[0, m.P] - 1) < 0.1
    # mu_p, mu_x,max, kLa, PAA_c identified to within 5 % by 60 h (IndPenSim seeds them with 6-12 % spreads)
    np.testing.assert_allclose(base[[0, 1, 2, 4]], truth.BASE[0, [0, 1, 2, 4]], rtol=0.05)
    state_only = env.estimated_plant(2, batch=1, parameters=False)
    np.testing.assert_array_equal(state_only.Y, np.tile(y, (2, 1)))
    np.testing.assert_array_equal(state_only.BASE, np.tile(NOMINAL_BASE, (2, 1)))
    (y2, base2), (y0, _) = filter_rows(rows[1], env.dt_h, [300, 0])
    np.testing.assert_allclose(y2, y, rtol=1e-12)                 # the same filter, offline
    np.testing.assert_allclose(base2, base, rtol=1e-12)
    assert y0[m.P] == 0.0 or y0[m.P] < y[m.P]
    with pytest.raises(ValueError, match="rows to estimate"):
        filter_rows(rows[1], env.dt_h, [301])

    assert MPCPolicy(knowledge="estimated-state")._clone(env, 2, 1, 300).BASE[0, 0] == NOMINAL_BASE[0]
    pol = MPCPolicy(knowledge="estimated")
    assert pol.name == "mpc-estimated"
    pol.reset(env)
    plans = np.zeros((2, 2, pol.n_blocks, 1))
    plans[:, 1] = 1.0
    y_est = pol.evaluate(env, 300, plans)
    assert np.isfinite(y_est).all() and (y_est[:, 1] > y_est[:, 0]).all()      # more sugar pays here, as the plant says
    oracle = PenSimVectorEnv(1, obs="oracle")
    oracle.reset(seed=[121])
    with pytest.raises(ValueError, match="obs='estimated'"):
        pol.reset(oracle)
    with pytest.raises(ValueError, match="obs='estimated'"):
        oracle.estimated_plant(1)


def test_the_learned_mpc_at_a_coarser_interval_averages_inputs_and_keeps_the_window():
    pol = LearnedMPCPolicy(load_pretrained("mlp-pensim-v1"), stride=2)
    env = PenSimVectorEnv(1, obs="oracle")
    o, _ = env.reset(seed=[3])
    pol.reset(env)
    assert pol.n_hist == 21 and pol.first_plan_h() == pytest.approx(8.2)     # 8 h at 24 min, after row 0
    for k in range(45):
        pol.observe(o, env, k)
        o, *_ = env.step(np.zeros((1, len(ENV_ACTIONS)), np.float32))
    states, past, t = pol._history(44)
    assert states.shape == (1, 21, len(pol.model.config.states)) and past.shape == (1, 20, 7)
    assert np.allclose(t, np.arange(4, 45, 2) * 0.2)
    assert np.allclose(past[0, 0], (pol.actions[5][0] + pol.actions[6][0]) / 2)   # inputs over (t4, t6]
    u = np.arange(10.0).reshape(1, 5, 2)
    fut, dts = pol._coarse(u)
    assert np.allclose(fut[0], [[1, 2], [5, 6], [8, 9]]) and np.allclose(dts, [0.4, 0.4, 0.2])
    with pytest.raises(ValueError, match="whole number"):
        LearnedMPCPolicy(pol.model, stride=0)


def test_what_the_mechanistic_mpc_knows_sets_its_clones():
    from pendata.sim.disturbances import NOMINAL_BASE

    env = PenSimVectorEnv(2, obs="oracle")
    env.reset(seed=[121, 122])
    for _ in range(100):
        env.step(np.zeros((2, len(ENV_ACTIONS)), dtype=np.float32))
    k = 100
    perfect, floor, nominal = (MPCPolicy(knowledge=kn, draws=3) for kn in ("perfect", "floor", "nominal"))
    assert (perfect.name, floor.name, nominal.name) == ("mpc", "mpc-floor", "mpc-nominal")
    truth = env.clone_plant(1, batch=1)
    f = floor._clone(env, 2, 1, k)
    assert f.DIST.shape[0] == 6
    np.testing.assert_array_equal(f.DIST[:, :k], np.repeat(truth.DIST[:, :k], 6, axis=0))   # the past as it was
    assert not np.allclose(f.DIST[0, k:], truth.DIST[0, k:])                                # the future redrawn
    assert not np.allclose(f.DIST[0, k:], f.DIST[1, k:])                                    # draws differ
    np.testing.assert_array_equal(f.DIST[:3], f.DIST[3:])             # every candidate meets the same futures
    np.testing.assert_array_equal(f.BASE, np.repeat(truth.BASE, 6, axis=0))
    n = nominal._clone(env, 2, 1, k)
    np.testing.assert_array_equal(n.BASE, np.tile(NOMINAL_BASE, (2, 1)))
    assert not n.DIST.any()
    np.testing.assert_array_equal(n.Y, np.repeat(truth.Y, 2, axis=0))      # from the plant's exact state
    for p in (perfect, floor, nominal):
        p.reset(env)
    plans = np.zeros((2, 2, perfect.n_blocks, 1))
    plans[:, 1] = 1.0
    y = {p.name: p.evaluate(env, k, plans) for p in (perfect, floor, nominal)}
    assert all(np.isfinite(v).all() for v in y.values())
    assert not np.allclose(y["mpc"], y["mpc-nominal"]) and not np.allclose(y["mpc"], y["mpc-floor"])
    assert (y["mpc"][:, 1] > y["mpc"][:, 0]).all()       # more sugar pays here, as the plant says
    with pytest.raises(ValueError, match="knowledge"):
        MPCPolicy(knowledge="psychic")
    with pytest.raises(ValueError, match="draws"):
        MPCPolicy(knowledge="floor", draws=0)


@pytest.mark.parametrize("args, msg", [(["--mpc", "psychic"], "--mpc"), (["--mpc", "floor"], "perfect in it"),
                                       (["--draws", "0"], "--draws"), (["--mpc-start-h", "300"], "--mpc-start-h")])
def test_the_control_comparison_refuses_bad_mpc_flags(tmp_path, args, msg):
    from pathlib import Path

    script = str(Path(__file__).resolve().parent.parent / "scripts" / "experiment.py")
    r = run_main(script, "--models", "none", "--td3-steps", "0", "--out", str(tmp_path / "o"), *args)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_the_estimated_mpc_probe_mixes_what_its_clones_know_and_refuses_the_held_out_seeds():
    """scripts/probe_estimated_mpc.py: each variant's clones hold the state, parameters and disturbances it names;
    the held-out seeds 101-120 are refused before anything runs."""
    from pathlib import Path

    from pendata.sim.disturbances import NOMINAL_BASE

    script = Path(__file__).resolve().parent.parent / "scripts" / "probe_estimated_mpc.py"
    for args, msg in ((["--seeds", "100-102"], "held-out seeds 101-120"), (["--variants", "psychic"], "unknown psychic"),
                      (["--seeds", "x"], "malformed seed list")):
        r = run_main(str(script), *args)
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    import importlib.util

    spec = importlib.util.spec_from_file_location("probe_estimated_mpc", script)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    env = PenSimVectorEnv(1, obs="estimated")
    env.reset(seed=[201])
    for _ in range(60):
        env.step(np.zeros((1, len(ENV_ACTIONS)), np.float32))
    truth = env.clone_plant(1)
    y, base = env.filter_state(0)
    c = probe._clone(env, 2, 0, 60, "ukf", "true", "decaying")
    np.testing.assert_array_equal(c.Y[0], y)
    np.testing.assert_array_equal(c.BASE[1], truth.BASE[0])
    np.testing.assert_array_equal(c.DIST[:, :59], np.repeat(truth.DIST[:, :59], 2, axis=0))     # the past as it was
    np.testing.assert_allclose(c.DIST[0, 70], truth.DIST[0, 59] * probe.DIST_POLE ** 11)        # the mean future
    c = probe._clone(env, 2, 0, 60, "exact", "ukf", "futures")
    assert c.Y.shape[0] == 2 * probe.FUTURES and (c.Y == truth.Y[0]).all() and (c.BASE == base).all()
    np.testing.assert_array_equal(c.DIST[:probe.FUTURES], c.DIST[probe.FUTURES:])   # every candidate, the same futures
    assert not np.allclose(c.DIST[0, 100:], c.DIST[1, 100:]) and not c.DIST[:, :59].any()
    c = probe._clone(env, 1, 0, 60, "ukf", "mean", "none")
    assert (c.BASE == NOMINAL_BASE).all() and not c.DIST.any()


def test_the_paired_interval_is_the_mean_difference_with_its_t_interval():
    from policies.metrics import paired_interval

    m, lo, hi = paired_interval([1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0])
    half = 3.182446305284263 * np.std([1, 2, 3, 4], ddof=1) / 2.0     # t(0.975, 3) * sd / sqrt(4)
    assert m == 2.5 and lo == pytest.approx(2.5 - half) and hi == pytest.approx(2.5 + half)
    m, lo, hi = paired_interval([3.0], [1.0])
    assert m == 2.0 and np.isnan(lo) and np.isnan(hi)                 # one pair: no interval
    with pytest.raises(ValueError, match="equal-length"):
        paired_interval([1.0, 2.0], [1.0])
