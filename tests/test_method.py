"""The method's agents: CQL, COMBO, TD3 runs and their checkpoints and CLI (the hybrid agent: test_hybrid)."""
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

import pendata
from policies.buffer import EpisodeBuffer
from policies.cql import CQL, CQLConfig
from policies.hybrid import HybridConfig, HybridTD3, ModelView
from policies.td3 import TD3, TD3Config

from .helpers import flat_params
from .inprocess import run_main


def _synthetic(n_obs=5, n_act=6, n=512, seed=0):
    from policies.buffer import ReplayBuffer

    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n_obs, n_act, n)
    obs = rng.standard_normal((n, n_obs)).astype(np.float32)
    act = np.clip(0.1 * rng.standard_normal((n, n_act)), -1, 1).astype(np.float32)      # the data stays near 0
    buf.add_arrays(obs, act, (obs[:, 0] - (act ** 2).sum(1)).astype(np.float32), rng.standard_normal((n, n_obs)),
                   (rng.random(n) < 0.05).astype(np.float32))
    return buf, rng


def test_cql_with_alpha_0_is_td3_and_its_penalty_pushes_unseen_actions_down():
    buf, rng = _synthetic()
    batches = [buf.sample(128, np.random.default_rng(i)) for i in range(20)]
    td3 = TD3(5, 6, TD3Config(hidden=32), seed=3)
    # alpha 0 and TD3's target smoothing: TD3 exactly
    cql0 = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=0.0, target_noise=TD3Config().policy_noise), seed=3)
    for b in batches:
        td3.update(b)
        cql0.update(b)
    assert torch.equal(flat_params(td3.critic1), flat_params(cql0.critic1)) and torch.equal(flat_params(td3.actor),
                                                                                      flat_params(cql0.actor))
    cql = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=5.0), seed=3)
    plain = TD3(5, 6, TD3Config(hidden=32), seed=3)
    for _ in range(300):
        b = buf.sample(128, rng)
        cql.update(b)
        plain.update(b)
    obs = torch.from_numpy(buf.obs[:256])
    far = torch.rand((256, 6), generator=torch.Generator().manual_seed(0)) * 2 - 1
    gap = lambda agent: float((agent.critic1(obs, torch.zeros(256, 6)) - agent.critic1(obs, far)).mean().detach())
    # the data's actions are near 0: the penalty lifts them above the unseen ones (1.2 when written); plain
    # TD3 leaves them level (-0.004)
    assert gap(cql) > 0.5 and abs(gap(plain)) < 0.1
    assert np.isfinite(cql.last_penalty)


def test_combos_penalty_takes_the_logsumexp_at_the_mixed_states_and_pushes_up_the_datas_actions():
    """With ``split`` the mini-batch's first rows are the data's: their (s, a) alone are pushed up, the
    logsumexp is over the whole mixed batch (COMBO's rho "mix"); it is CQL's penalty on all rows plus the mean Q
    there minus the mean Q at the data's, and the rollouts' own actions do not enter it."""
    buf, _ = _synthetic()
    obs, act, _, nxt, _ = buf.sample(16, np.random.default_rng(1))
    agent = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=1.0), seed=2)

    def pen(o, a, n, split):
        agent.split = split
        agent.gen.manual_seed(5)
        with torch.no_grad():
            return float(agent.penalty(o, a, n))

    combo = pen(obs, act, nxt, 6)
    plain = pen(obs, act, nxt, 0)
    with torch.no_grad():
        q = lambda o, a: float(agent.critic1(o, a).mean() + agent.critic2(o, a).mean())
        expect = plain + q(obs, act) - q(obs[:6], act[:6])
    assert combo == pytest.approx(expect, abs=1e-5) and abs(combo - plain) > 1e-3
    other = act.clone()
    other[6:] = -other[6:]
    assert pen(obs, other, nxt, 6) == combo                 # the rollouts' actions: not in the penalty
    other = act.clone()
    other[:6] = 0.5
    assert pen(obs, other, nxt, 6) != combo                 # the data's: pushed up
    # a penalty mini-batch takes the data's and the rollouts' states in their shares (4 of 16 rows: 2 and 2)
    agent.cql = replace(agent.cql, penalty_batch=4)
    sub = pen(obs, act, nxt, 8)
    pick = torch.tensor([0, 1, 8, 9])
    agent.cql = replace(agent.cql, penalty_batch=0)
    lse_only = pen(obs[pick], act[pick], nxt[pick], 0)
    with torch.no_grad():
        assert sub == pytest.approx(lse_only + q(obs[pick], act[pick]) - q(obs[:8], act[:8]), abs=1e-5)


def test_combo_trains_on_the_dataset_and_its_own_models_rollouts_from_the_datas_states(world, tmp_path):
    """cql --model: the rollouts start at the dataset's states in the actor's view (the first step of each
    is a dataset row), the record names the model and its rounds, and the folder acts as it trained."""
    from pendata.env import PenSimVectorEnv
    from policies import load_pretrained
    from policies.combo import ModelRollouts
    from policies.train import AgentConfig, offline_transitions, train_agent

    cql = CQLConfig(dataset=str(world["dataset"]), model=str(world["model_dir"]), updates=30, rollout_every=10,
                    rollout_starts=20, rollout_length=3)
    cfg = AgentConfig(algo="cql", obs="oracle", eval_seeds=(201,), td3=TD3Config(batch_size=32, hidden=32), cql=cql)
    data = offline_transitions(cfg)
    assert data.obs == "oracle"
    env = PenSimVectorEnv(1, obs="oracle")
    ro = ModelRollouts(replace(cql, rollout_length=1), "oracle", env.recipe, env.dt_h, 0.99, 0.1, data.source)
    real, _ = ro.real(data)
    zero = lambda z: torch.zeros((z.shape[0], 6))
    out = ro.rollout(zero, 0.0, np.random.default_rng(0))
    assert out["transitions"] == 20 == ro.buffer.size
    first = ro.buffer.obs[:20]
    gap = np.abs(first[:, None, :] - real[None]).max(-1).min(1)          # each to its nearest dataset row
    assert gap.max() < 1e-4
    assert np.all(ro.buffer.act[:20] == 0) and np.isfinite(ro.buffer.rew[:20]).all()
    folder, rec = train_agent(cfg, tmp_path / "combo", log=lambda s: None)
    m = rec["offline_model"]
    assert m["name"] == str(world["model_dir"]) and m["rounds"] == 3 and 0 < m["imagined_transitions"] <= 3 * 20 * 3
    assert m["dataset"]["fingerprint"] == data.source["fingerprint"]
    pol = load_pretrained(folder)
    assert pol.config.inputs == ModelView(world["model"]).names
    o = np.random.default_rng(0).standard_normal((3, len(env.obs_names))).astype(np.float32)
    v = ModelView(world["model"])                 # the actor reads the view's channels of the plant's observation
    assert torch.allclose(pol.normalise(o), torch.from_numpy((o[:, v.columns(env.obs_names)] - v.mean) / v.std))
    assert np.isfinite(rec["eval_yield_kg"]) and rec["plant_steps"] == 0
    # scripts/offline_promise.py reads the same folder: the plant's gain is the run's own, the actions in the box
    import importlib.util
    from pathlib import Path

    from policies.evaluate import recipe_run

    spec = importlib.util.spec_from_file_location("offline_promise_script",
                                                  Path(__file__).parents[1] / "scripts" / "offline_promise.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.assess("combo", folder, world["model"], [201], recipe_run([201]))
    assert out["plant_gain_kg"] == pytest.approx(rec["versus_recipe"]["gain_kg"], abs=1e-9)
    acts = np.array(out["mean_action_by_phase"])
    assert acts.shape == (4, 6) and np.abs(acts).max() <= 1 and np.abs(acts).max() > 0
    assert np.isfinite(out["imagined_gain_kg"])
    r = subprocess.run([sys.executable, spec.origin, "--policies", f"c={folder}", "--dev-seeds", "110-111",
                        "--out", str(tmp_path / "p")], capture_output=True, text=True)
    assert r.returncode == 2 and "held-out" in r.stderr and not (tmp_path / "p").exists()


def test_cql_config_refuses_bad_values():
    for kw, msg in (({"alpha": -1.0}, "alpha"), ({"samples": 0}, "samples"), ({"offline_ratio": 1.5}, "offline"),
                    ({"temperature": 0.0}, "temperature"), ({"target_noise": -0.1}, "target_noise"),
                    ({"model_ratio": 1.0}, "model_ratio"), ({"rollout_length": 0}, "rollout_length"),
                    ({"model": " "}, "model must be")):
        with pytest.raises(ValueError, match=msg):
            CQLConfig(**kw)
    for kw, msg in (({"lam": 1.5}, "lam"), ({"lam": -0.1}, "lam"), ({"lam_online": 1.5}, "lam_online"),
                    ({"horizon": 0}, "horizon"),
                    ({"penalty": float("nan")}, "penalty")):
        with pytest.raises(ValueError, match=msg):
            HybridConfig(**kw)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "policies.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_cql_trains_on_a_dataset_alone(world, tmp_path):
    r = _cli("train", "cql", "--dataset", str(world["dataset"]), "--updates", "40", "--batch-size", "64",
             "--eval-seeds", "101", "--out", str(tmp_path / "c"), "--quiet")
    assert r.returncode == 0, r.stderr
    rec = json.loads((tmp_path / "c" / "config.json").read_text())["training"]["record"]
    assert rec["plant_steps"] == 0 and rec["offline_updates"] == 40 and rec["updates"] == 40
    ev = json.loads((tmp_path / "c" / "evaluation.json").read_text())       # the final evaluation, kept
    assert ev["seeds"] == [101] and ev["summary"]["yield_kg"]["mean"] == rec["eval_yield_kg"]
    assert rec["offline_transitions"] == 3 * 1150 and rec["offline_dataset"]["fingerprint"]
    assert rec["offline_dropped_clipped"] == 0 and rec["clipped_actions"]["Fs"] > 0
    # --drop-clipped: the transitions whose logged inputs the env's actions cannot make are left out
    r = _cli("train", "cql", "--dataset", str(world["dataset"]), "--updates", "4", "--batch-size", "64",
             "--eval-seeds", "101", "--drop-clipped", "--out", str(tmp_path / "d"), "--quiet")
    assert r.returncode == 0, r.stderr
    drop = json.loads((tmp_path / "d" / "config.json").read_text())["training"]["record"]
    steps = pendata.transitions(world["dataset"], split="train").clipped_steps
    assert steps > 0 and drop["offline_dropped_clipped"] == steps
    assert drop["offline_transitions"] == 3 * 1150 - steps and drop["clipped_actions"] == rec["clipped_actions"]
    assert f"the {steps:,} transitions with one left out (`--drop-clipped`)" in (tmp_path / "d" / "README.md").read_text()


def test_the_offline_hook_sees_every_update_of_the_live_actor_and_changes_nothing(world, tmp_path):
    """``on_offline_update`` (scripts/ablate_cql.py's snapshots) is called after each offline update
    with the actor being trained, and a run with it writes the weights of a run without it."""
    from policies.train import AgentConfig, train_agent

    cfg = AgentConfig(algo="cql", eval_seeds=(101,), td3=TD3Config(batch_size=64, hidden=32),
                      cql=CQLConfig(dataset=str(world["dataset"]), updates=12))
    obs = np.full((1, 21), 1.0, np.float32)
    seen = []
    train_agent(cfg, tmp_path / "hooked", log=lambda s: None,
                on_offline_update=lambda n, pol: seen.append((n, pol.act(obs, None).copy())))
    train_agent(cfg, tmp_path / "plain", log=lambda s: None)
    assert [n for n, _ in seen] == list(range(1, 13))
    assert not np.array_equal(seen[0][1], seen[-1][1])                  # the live actor, not a frozen copy
    assert (tmp_path / "hooked" / "model.safetensors").read_bytes() == \
        (tmp_path / "plain" / "model.safetensors").read_bytes()
    assert np.array_equal(load_pretrained_actions(tmp_path / "hooked", obs), seen[-1][1])


def load_pretrained_actions(folder, obs):
    from policies import load_pretrained

    return load_pretrained(folder).act(obs, None)


@pytest.mark.parametrize("args,msg", [
    (["hybrid", "--lam", "1.5"], "lam must be in [0, 1]"),
    (["hybrid", "--horizon", "0"], "horizon must be a positive integer"),
    (["hybrid", "--obs", "online", "--model", "mlp-pensim-v1"], "is not observed: use obs 'estimated'"),
    (["hybrid", "--model", "td3-nope"], "neither a checkpoint folder nor a zoo world-model"),
    (["hybrid", "--model", "pensim-equations", "--refit-every", "2"], "no weights to refit"),
    (["hybrid", "--model", "pensim-equations", "--warmup-batches", "0", "--obs", "online"], "use --obs estimated"),
    (["cql", "--obs", "estimated", "--dataset", "{dataset}"], "_hat"),
    (["cql", "--dataset", "{tmp}/nothing"], "neither a dataset folder"),
    (["cql", "--dataset", "{dataset}", "--model", "{model}"], "--obs online: the world model's state"),
    (["cql", "--dataset", "{dataset}", "--model", "fno-pensim-v1", "--obs", "oracle"],
     "COMBO's model learns from the offline data itself"),
    (["cql", "--dataset", "{dataset}", "--moves", "Fs,Fq"], "moves must be distinct inputs of Fs, Foil"),
    (["ppo"], "invalid choice"),
])
def test_the_method_cli_refuses_bad_input(world, tmp_path, args, msg):
    args = [a.format(dataset=world["dataset"], tmp=tmp_path, model=world["model_dir"]) for a in args]
    r = run_main("policies.cli", "train", *args, "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "x").exists()


def test_cql_td3_from_a_cql_run_is_the_run_without_it(world, tmp_path):
    from policies.train import AgentConfig, train_agent

    quiet = lambda s: None
    cql = CQLConfig(dataset=str(world["dataset"]), updates=30, penalty_batch=32)
    base = dict(obs="online", steps=240, envs=1, start_steps=0, eval_seeds=(101,), buffer=2000,
                td3=TD3Config(batch_size=64))
    train_agent(AgentConfig(algo="cql", cql=cql, **base), tmp_path / "cql", log=quiet)
    _, a = train_agent(AgentConfig(algo="cql-td3", cql=cql, **base), tmp_path / "full", log=quiet)
    from dataclasses import replace

    _, b = train_agent(AgentConfig(algo="cql-td3", cql=replace(cql, init=str(tmp_path / "cql")), **base),
                       tmp_path / "from", log=quiet)
    assert (tmp_path / "full" / "model.safetensors").read_bytes() == (tmp_path / "from" / "model.safetensors").read_bytes()
    assert a["updates"] == b["updates"] == 30 + 240 and b["offline_updates"] == 30
    with pytest.raises(ValueError, match="not the offline stage of this run"):
        train_agent(AgentConfig(algo="cql-td3", cql=replace(cql, init=str(tmp_path / "cql"), updates=31), **base),
                    tmp_path / "bad", log=quiet)


def test_cql_lagrange_moves_alpha_toward_the_target_gap_and_resumes_it():
    buf, rng = _synthetic()
    low = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=1.0, target_gap=50.0), seed=0)    # gap far above
    high = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=1.0, target_gap=0.01), seed=0)  # far below
    for _ in range(20):
        b = buf.sample(64, rng)
        low.update(b)
        high.update(b)
    assert low.last_alpha < 1.0 < high.last_alpha             # the penalty (about 6.6 for a flat Q) sits between
    tensors, meta = high.training_state()
    again = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=1.0, target_gap=0.01), seed=9)
    again.load_training_state(tensors, meta)
    b = buf.sample(64, rng)
    high.update(b)
    again.update(b)
    assert torch.equal(high.log_alpha, again.log_alpha) and torch.equal(flat_params(high.critic1), flat_params(again.critic1))


def test_the_gaussian_actor_samples_with_the_tanh_gaussian_density_and_acts_by_its_mean():
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    from policies.networks import Actor, GaussianActor

    actor = GaussianActor(5, 6, 16)
    obs = torch.randn(8, 5)
    a, logp = actor.sample(obs, 4, torch.Generator().manual_seed(0))
    assert a.shape == (8, 4, 6) and logp.shape == (8, 4) and bool((a.abs() < 1).all())
    h = actor.net[:-1](obs)
    mu, std = actor.net[-1](h), actor.log_std(h).exp()
    ref = TransformedDistribution(Normal(mu[:, None], std[:, None]), [TanhTransform()]).log_prob(a).sum(-1)
    assert torch.allclose(logp, ref, atol=1e-3)
    # the deterministic action is tanh(mean), the same network an Actor has: the mean's weights load into one
    plain = Actor(5, 6, 16)
    plain.load_state_dict({k: v for k, v in actor.state_dict().items() if k.startswith("net.")})
    assert torch.equal(actor(obs), plain(obs)) and torch.allclose(actor(obs), torch.tanh(mu))


def test_cql_with_the_gaussian_actor_trains_sac_and_keeps_its_state():
    buf, rng = _synthetic()
    cfg = CQLConfig(actor="gaussian", alpha=5.0, entropy_temperature=0.5)
    cql = CQL(5, 6, TD3Config(hidden=32, policy_delay=1), cfg, seed=3)
    assert cql.soft and hasattr(cql.actor, "sample")
    a, logp = cql._proposal(torch.randn(4, 5), 3)                     # the actor's own samples and densities
    assert a.shape == (4, 3, 6) and torch.isfinite(logp).all()
    std0 = float(cql.actor.log_std.bias.detach().exp().mean())
    for _ in range(300):
        cql.update(buf.sample(128, rng))
    # the entropy of a 6-dimensional policy that starts near std 1 is far above the target -6: the
    # temperature falls; the conservative penalty still lifts the data's actions (near 0) over unseen ones
    assert cql.last_temp < 0.5 and np.isfinite(cql.last_penalty)
    obs = torch.from_numpy(buf.obs[:256])
    far = torch.rand((256, 6), generator=torch.Generator().manual_seed(0)) * 2 - 1
    assert float((cql.critic1(obs, torch.zeros(256, 6)) - cql.critic1(obs, far)).mean().detach()) > 0.5   # 1.3
    assert float(cql.actor.log_std.bias.detach().exp().mean()) != std0
    tensors, meta = cql.training_state()
    again = CQL(5, 6, TD3Config(hidden=32, policy_delay=1), cfg, seed=9)
    again.load_training_state(tensors, meta)
    b = buf.sample(64, rng)
    cql.update(b)
    again.update(b)
    assert torch.equal(cql.log_temp, again.log_temp) and torch.equal(flat_params(cql.actor), flat_params(again.actor))
    with pytest.raises(ValueError, match="actor must be one of"):
        CQLConfig(actor="stochastic")
    with pytest.raises(ValueError, match="entropy_temperature"):
        CQLConfig(entropy_temperature=0.0)


def test_an_agent_that_moves_some_inputs_leaves_the_others_at_the_recipe_everywhere():
    """``moves``: the actor's output, TD3's target smoothing, the penalty's proposals and SAC's density all keep
    the unmoved inputs at the recipe (0); all six moved is the agent without a mask, bit for bit."""
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    from policies.networks import action_mask

    assert action_mask("Foil, Fs").tolist() == [1, 1, 0, 0, 0, 0] and action_mask("").tolist() == [1] * 6
    for bad in ("Fs,Fq", "Fs,Fs", ("pressure", "PAA"), ("Fs", "")):
        with pytest.raises(ValueError, match="moves must be distinct inputs of Fs, Foil, Fg"):
            action_mask(bad)
    buf, rng = _synthetic()
    mask = action_mask("Fs,Fw")
    free = mask.bool()
    for actor in ("deterministic", "gaussian"):
        td3 = TD3Config(hidden=32, policy_delay=1 if actor == "gaussian" else 2)
        cfg = CQLConfig(alpha=2.0, actor=actor)
        cql = CQL(5, 6, td3, cfg, seed=3, mask=mask)
        for _ in range(40):
            cql.update(buf.sample(64, rng))
        obs = torch.randn(16, 5)
        a = cql.actor(obs)
        assert torch.equal(a[:, ~free], torch.zeros(16, 4)) and bool((a[:, free] != 0).all())
        props, logp = cql._proposal(obs, 5)
        assert torch.equal(props[..., ~free], torch.zeros(16, 5, 4)) and torch.isfinite(logp).all()
        if actor == "gaussian":       # the density of the moved inputs alone; the entropy target -|moved|
            h = cql.actor.net[:-1](obs)
            mu, std = cql.actor.net[-1](h), cql.actor.log_std(h).clamp(-20, 2).exp()
            ref = TransformedDistribution(Normal(mu[:, None, free], std[:, None, free]), [TanhTransform()])
            assert torch.allclose(logp, ref.log_prob(props[..., free]).sum(-1), atol=1e-3)
            assert cql.target_entropy == -2.0
        plain = CQL(5, 6, td3, cfg, seed=3)
        every = CQL(5, 6, td3, cfg, seed=3, mask=action_mask("Fs,Foil,Fg,pressure,discharge,Fw"))
        for i in range(10):
            b = buf.sample(64, np.random.default_rng(i))
            plain.update(b)
            every.update(b)
        assert torch.equal(flat_params(plain.actor), flat_params(every.actor))
        assert torch.equal(flat_params(plain.critic1), flat_params(every.critic1))


def test_a_run_that_moves_the_sugar_feed_alone_explores_trains_and_loads_with_the_others_at_the_recipe(
        world, tmp_path):
    from policies import load_pretrained
    from policies.checkpoint import read_state
    from policies.networks import PolicyConfig, PolicyError

    r = _cli("train", "cql", "--dataset", str(world["dataset"]), "--updates", "20", "--batch-size", "64",
             "--eval-seeds", "101", "--moves", "Fs", "--out", str(tmp_path / "c"), "--quiet")
    assert r.returncode == 0, r.stderr
    config = json.loads((tmp_path / "c" / "config.json").read_text())
    assert config["moves"] == ["Fs"] and config["training"]["moves"] == "Fs"
    card = (tmp_path / "c" / "README.md").read_text()
    assert "deviations in [-1, 1] of Fs (±10 % of the recipe); Foil, Fg, pressure, discharge, Fw held at the " \
        "recipe" in card
    assert "- No plant batch: 20 gradient updates" in card and "per episode" not in card
    policy = load_pretrained(tmp_path / "c")
    a = policy.act(np.random.default_rng(0).standard_normal((8, 21)).astype(np.float32), None)
    assert np.all(a[:, 1:] == 0) and np.all(a[:, 0] != 0)
    # online: the random first steps and the exploration noise move the sugar feed alone
    r = _cli("train", "td3", "--steps", "60", "--envs", "2", "--start-steps", "30", "--batch-size", "16",
             "--hidden", "16", "--eval-seeds", "101", "--moves", "Fs", "--out", str(tmp_path / "t"), "--quiet")
    assert r.returncode == 0, r.stderr
    acts = read_state(tmp_path / "t", PolicyError)[0]["buffer.act"].numpy()
    assert len(acts) == 60 and np.all(acts[:, 1:] == 0) and np.unique(acts[:, 0]).size == 60
    # the published one: the default dataset's CQL moving the sugar feed alone
    zoo = load_pretrained("cql-pensim-v3")
    assert zoo.config.moves == ("Fs",) and zoo.obs == "online"
    za = zoo.act(np.random.default_rng(1).standard_normal((4, 21)).astype(np.float32), None)
    assert np.all(za[:, 1:] == 0) and np.all(np.abs(za[:, 0]) <= 1)
    # a config.json naming an input the env has not is refused with one line
    with pytest.raises(PolicyError, match="config moves must be a list of distinct action names"):
        PolicyConfig.from_json(json.dumps({k: v for k, v in config.items() if k != "weights_sha256"}
                                          | {"moves": ["Fs", "PAA"]}))


def test_a_gaussian_cql_run_saves_loads_and_fine_tunes_as_td3(world, tmp_path):
    from policies import load_pretrained
    from policies.train import AgentConfig, train_agent

    quiet = lambda s: None
    cql = CQLConfig(dataset=str(world["dataset"]), updates=20, penalty_batch=32, actor="gaussian")
    base = dict(obs="online", steps=120, envs=1, start_steps=0, eval_seeds=(101,), buffer=2000,
                td3=TD3Config(batch_size=64, hidden=32))
    folder, rec = train_agent(AgentConfig(algo="cql", cql=cql, **base), tmp_path / "cql", log=quiet)
    obs = np.random.default_rng(0).standard_normal((3, 21)).astype(np.float32)
    pol = load_pretrained(folder)
    from policies.networks import GaussianActor

    assert isinstance(pol.actor, GaussianActor)
    with torch.no_grad():
        again = pol.actor(pol.normalise(obs)).numpy()
    assert np.array_equal(pol.act(obs, None), again) and rec["offline_updates"] == 20
    assert "Actor: SAC's tanh-Gaussian" in (folder / "README.md").read_text()
    # the offline stage resumed into online TD3 fine-tuning: the deterministic actor's loss from there on
    _, rec2 = train_agent(AgentConfig(algo="cql-td3", cql=cql, **base), tmp_path / "ft", log=quiet)
    assert rec2["updates"] == 20 + 120 and np.isfinite(rec2["eval_yield_kg"])


def test_the_cql_ablation_refuses_the_held_out_seeds_and_unknown_variants(tmp_path):
    """scripts/ablate_cql.py chooses on development seeds: the held-out 101-120 are refused before anything runs."""
    from pathlib import Path

    script = str(Path(__file__).resolve().parent.parent / "scripts" / "ablate_cql.py")
    for args, msg in ((["--dev-seeds", "95-105"], "must not include the held-out seeds"),
                      (["--variants", "base,td4"], "unknown td4"),
                      (["--every", "0"], "must be positive"),
                      (["--dev-seeds", "x"], "malformed seed list"),
                      (["--root", str(tmp_path / "none")], "no dataset pensim/indpensim-excite-env"),
                      (["--backend", "dask"], "invalid choice")):
        r = run_main(script, *args, "--work", str(tmp_path / "w"), "--out", str(tmp_path / "o"))
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "w").exists() and not (tmp_path / "o").exists()


def test_the_cql_ablations_variants_change_their_own_fields_and_keep_the_cached_keys():
    """A variant is the baseline with its TD3Config, CQLConfig and run fields changed; a run moving all six
    inputs keeps the cache key it had before ``moves`` existed."""
    import hashlib
    import importlib.util
    from dataclasses import asdict
    from pathlib import Path

    from policies.train import AgentConfig

    path = Path(__file__).resolve().parent.parent / "scripts" / "ablate_cql.py"
    spec = importlib.util.spec_from_file_location("ablate_cql_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    base = AgentConfig(algo="cql", cql=CQLConfig(dataset="pensim/indpensim"))
    fs = mod.variant_config(base, "sac-fixed-fs-alpha0.1")
    fixed = mod.variant_config(base, "sac-fixed-drop-clipped")
    assert fs.moves == "Fs" and fs.cql.alpha == 0.1 and fixed.moves == "" and fixed.cql.alpha == 0.5
    assert replace(fs, moves="", cql=replace(fs.cql, alpha=0.5)) == fixed
    assert mod.variant_config(base, "sac-fixed-fs-foil").moves == "Fs,Foil"
    assert mod.variant_config(base, "combo").obs == "estimated"
    d = asdict(fixed)
    del d["moves"]
    blob = json.dumps({"cfg": d, "every": 10, "seeds": [201]}, sort_keys=True)
    assert mod._key(fixed, 10, [201]) == hashlib.sha256(blob.encode()).hexdigest()[:12]
    assert mod._key(fs, 10, [201]) != mod._key(replace(fs, moves=""), 10, [201])


@pytest.fixture(scope="module")
def equations_buffer():
    """One env batch (observation set ``estimated``) under the recipe for 40 steps, with the UKF's estimate
    packed at every row, as train_hybrid collects it for the equations' imagination; the engines of those
    estimates beside it (to check the imagination against)."""
    from operators.mechanistic import EquationsWorld, TorchPlant
    from pendata.env import INPUTS, PenSimVectorEnv

    env = PenSimVectorEnv(1, obs="estimated")
    o, _ = env.reset(seed=[203])
    view = ModelView(EquationsWorld())
    cols = view.columns(env.obs_names)
    buf = EpisodeBuffer(len(view.names), 6, len(view.states), len(INPUTS), env.n_steps, capacity=1,
                        n_plant=TorchPlant.PACKED)
    x = o[:, cols]
    engines = [env.estimated_plant(1, 0, parameters=False)]
    slots = buf.begin(1, {"z": view.encode(torch.from_numpy(x[:, 1:]), torch.from_numpy(x[:, 0])).numpy()[:, None],
                          "states": x[:, None, 1:], "t": x[:, None, 0], "inputs": np.zeros((1, 1, len(INPUTS))),
                          "plant": TorchPlant.pack(engines[0])[:, None]}, first=0)
    for k in range(40):
        o, r, term, _, _ = env.step(np.zeros((1, 6), np.float32))
        x = o[:, cols]
        engines.append(env.estimated_plant(1, 0, parameters=False))
        buf.write(slots, k, np.ones(1, bool), view.encode(torch.from_numpy(x[:, 1:]), torch.from_numpy(x[:, 0])).numpy(),
                  np.zeros((1, 6), np.float32), r.astype(np.float32), term.astype(np.float32), x[:, 1:],
                  np.zeros((1, len(INPUTS)), np.float32), x[:, 0], TorchPlant.pack(engines[-1]))
    return {"buf": buf, "view": view, "engines": engines, "recipe": env.recipe}


def test_the_equations_imagination_steps_the_plant_from_its_estimate_and_reaches_the_actor(equations_buffer):
    """Through IndPenSim's equations (``pensim-equations``): with zero actions and no critic term the imagined
    return is the yield the engine gives from the same UKF estimates under the recipe (to 0.5 %); the
    gradient reaches the actor, not the critics, and matches central differences of the same rollouts."""
    from pendata.sim.engine import RECORD
    from policies.hybrid import EquationsImagination

    eb = equations_buffer
    H, n = 3, 6
    imag = EquationsImagination(None, eb["view"], eb["recipe"], 0.2, 1.0, 1.0, H, n)
    agent = HybridTD3(len(eb["view"].names), 6, TD3Config(hidden=16), HybridConfig(zero_init=True), seed=0)
    class ZeroQ(torch.nn.Module):
        def forward(self, z, a):
            return torch.zeros(len(z))

    zero_q = (ZeroQ(), ZeroQ())
    loss, _ = imag.loss(eb["buf"], np.random.default_rng(3), agent.actor, zero_q)
    _, k = eb["buf"].sample_steps(n, np.random.default_rng(3))
    want = []
    for kk in np.minimum(k, imag.T - H):
        eng = eb["engines"][kk].clone(1)
        want.append(sum(eng.step(eb["recipe"][kk + j][None])[0, RECORD.index("yield_kg")] for j in range(H)))
    assert float(-loss.detach()) == pytest.approx(float(np.mean(want)), rel=5e-3)

    critics = (agent.critic1, agent.critic2)
    loss, g = imag.loss(eb["buf"], np.random.default_rng(1), agent.actor, critics)
    loss.backward()
    assert all(p.grad is None for p in agent.critic1.parameters())
    bias = agent.actor.net[-1].bias
    grad = bias.grad.clone()
    assert grad[0].abs() > 0 and float(g) > 0                  # Fs moves the imagined yield
    eps = 1e-2
    vals = []
    for sgn in (1, -1):
        with torch.no_grad():
            bias[0] += sgn * eps
        vals.append(float(imag.loss(eb["buf"], np.random.default_rng(1), agent.actor, critics)[0].detach()))
        with torch.no_grad():
            bias[0] -= sgn * eps
    assert (vals[0] - vals[1]) / (2 * eps) == pytest.approx(float(grad[0]), rel=0.05, abs=1e-4)


def test_the_equations_warm_up_is_the_mean_plant_under_the_actor_and_keeps_its_states():
    """The warm-up of ``pensim-equations``: imagined batches of the population's mean plant stepped by the
    engine from t = 0; the buffer's rewards are that plant's yields under the actor's actions, its rows the
    engine's channels, and its packed states are the engine's (a TorchPlant from one steps as the engine)."""
    from operators.mechanistic import EquationsWorld, TorchPlant
    from pendata.env import INPUTS, deviation_inputs
    from pendata.sim import Engine, Recipe
    from pendata.sim.engine import RECORD
    from policies.hybrid import WARMUP_SEED0, _equations_warmup

    view = ModelView(EquationsWorld())
    eng = Engine()
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    T = eng.n_steps
    buf = EpisodeBuffer(len(view.names), 6, len(view.states), len(INPUTS), T, capacity=3,
                        n_plant=TorchPlant.PACKED)
    hyb = HybridConfig(model="pensim-equations", warmup_batches=3, warmup_envs=2)
    a_fix = np.array([0.5, 0.0, -0.3, 0.0, 0.0, 0.2], np.float32)
    new = []
    out = _equations_warmup(None, view, buf, tab, hyb, 4, lambda z: np.repeat(a_fix[None], len(z), 0),
                            new.append, lambda s: None)
    seeds = [WARMUP_SEED0 + 40_000 + i for i in range(3)]
    assert out["batches"] == 3 and out["seeds"] == seeds and sum(new) == 3 * T == buf.transitions
    assert buf.imagined[:3].all() and (buf.length[:3] == T).all()
    # the same plant by hand: the seeds' initial states, mean parameters, no disturbances, the fixed action
    ref = Engine()
    ref.reset(seeds)
    ref.make_nominal()
    u = deviation_inputs(tab, a_fix)
    rows = ref.run(np.repeat(u[None], 3, axis=0))
    got = buf.rew[:3].sum(1)                       # slots in the seeds' order (2 stepped together, then 1)
    assert got == pytest.approx(rows[..., RECORD.index("yield_kg")].sum(1), rel=1e-5)
    assert got.min() > 1000
    s_cols = [RECORD.index(c) for c in view.states]
    assert np.allclose(buf.states[2, 1:], rows[2][:, s_cols], rtol=1e-5, atol=1e-5)
    assert np.allclose(buf.act[0], a_fix) and np.allclose(buf.t[0, -1], T * eng.dt_h)
    # the stored state at step 500 is the plant's: the torch plant from it gives the engine's next yields
    k = 500
    plant = TorchPlant.unpack(buf.plant[:1, k], np.array([k]), 6)
    y = [float(plant.step(torch.as_tensor(u[k + j][None]))[0]) for j in range(3)]
    assert y == pytest.approx(rows[0, k:k + 3, RECORD.index("yield_kg")], rel=5e-3)


def test_data_response_reads_each_inputs_credit_from_the_batches_that_move_it(tmp_path):
    """scripts/data_response.py: within the operator batches, the returns regressed on the batch-mean actions give
    each input's credit (exact on noise-free returns, inside its interval with noise); batches that move no
    input by design (recipe, fault) are not read; held-out seeds are refused before any work."""
    import importlib.util
    import types
    from pathlib import Path

    from pendata.env import ENV_ACTIONS

    spec = importlib.util.spec_from_file_location("data_response_script",
                                                  Path(__file__).parents[1] / "scripts" / "data_response.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(0)
    n_ep, steps = 60, 10
    strategy = np.array(["operator"] * 40 + ["recipe"] * 10 + ["fault"] * 10)
    act = np.where((strategy == "operator")[:, None], rng.uniform(-1, 1, (n_ep, 6)), 0.0)
    act[strategy == "fault", 0] = -0.5                                 # a fault moves an input with its outcome
    true = np.array([100.0, 50.0, 0.0, -30.0, 0.0, 10.0])

    def fake(noise):
        ret = 3000.0 + act @ true + noise * rng.standard_normal(n_ep)
        ret[strategy == "fault"] -= 2000.0
        per_step = np.repeat(act, steps, axis=0).astype(np.float32)
        starts = np.arange(n_ep) * steps
        return types.SimpleNamespace(
            actions=per_step, rewards=np.repeat(ret / steps, steps), episode_ids=np.arange(n_ep),
            episode_lengths=np.full(n_ep, steps), episode_info={"strategy": strategy},
            episode_slice=lambda i: slice(int(starts[i]), int(starts[i]) + steps),
            step=np.tile(np.arange(steps), n_ep), dt_minutes=25 * 60.0,          # steps at 0, 25, ..., 225 h
            clipped_step=np.zeros(n_ep * steps, bool))

    exact = mod.batch_regression(fake(0.0))
    assert list(exact) == ["operator"] and exact["operator"]["batches"] == 40
    got = [exact["operator"]["inputs"][a]["kg"] for a in ENV_ACTIONS]
    np.testing.assert_allclose(got, true, atol=1e-3)
    noisy = mod.batch_regression(fake(200.0))["operator"]["inputs"]
    assert all(noisy[a]["lo"] < t < noisy[a]["hi"] for a, t in zip(ENV_ACTIONS, true))
    assert noisy["Fs"]["hi"] - noisy["Fs"]["lo"] > 50.0                  # noise widens the interval
    # where the data moves: 50 of the 60 batches move an input at every step; without the operator batches'
    # transitions after 150 h (as if clipped), half of what is left there moves
    tr = fake(0.0)
    assert mod.moved_by_phase(tr) == pytest.approx([50 / 60] * 4)
    tr.clipped_step = (np.repeat(strategy == "operator", steps)) & (tr.step * 25.0 >= 150.0)
    assert mod.moved_by_phase(tr) == pytest.approx([50 / 60] * 3 + [0.5])
    out = tmp_path / "out"
    assert mod.main(["--dev-seeds", "110-112", "--out", str(out)]) == 2 and not out.exists()
