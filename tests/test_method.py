"""The method's agents: CQL, the hybrid world-model TD3 (its loss, its stages), their checkpoints and CLI."""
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
from policies.hybrid import HybridConfig, HybridTD3, Imagination, ModelView
from policies.td3 import TD3, TD3Config

from .inprocess import run_main


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A tiny dataset and a small MLP world model trained on it (1 epoch): a model with the real contract."""
    from operators.train import TrainConfig, train
    from pendata.generate import GenerateConfig, generate

    root = tmp_path_factory.mktemp("method")
    ds = generate(GenerateConfig(batches=6, split=(0.5, 0.25, 0.25)), root / "datasets").path
    model, _ = train(ds, TrainConfig(family="mlp", epochs=1, samples_per_epoch=256, val_samples=128, rollout_steps=2,
                                     batch_size=64, hyper=(("hidden", 16),)), log=lambda s: None)
    model.save(root / "wm")
    return {"root": root, "dataset": ds, "model_dir": root / "wm", "model": model}


def _synthetic(n_obs=5, n_act=6, n=512, seed=0):
    from policies.buffer import ReplayBuffer

    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n_obs, n_act, n)
    obs = rng.standard_normal((n, n_obs)).astype(np.float32)
    act = np.clip(0.1 * rng.standard_normal((n, n_act)), -1, 1).astype(np.float32)      # the data stays near 0
    buf.add_arrays(obs, act, (obs[:, 0] - (act ** 2).sum(1)).astype(np.float32), rng.standard_normal((n, n_obs)),
                   (rng.random(n) < 0.05).astype(np.float32))
    return buf, rng


def _params(m):
    return torch.cat([p.detach().flatten() for p in m.parameters()])


def test_cql_with_alpha_0_is_td3_and_its_penalty_pushes_unseen_actions_down():
    buf, rng = _synthetic()
    batches = [buf.sample(128, np.random.default_rng(i)) for i in range(20)]
    td3 = TD3(5, 6, TD3Config(hidden=32), seed=3)
    # alpha 0 and TD3's target smoothing: TD3 exactly
    cql0 = CQL(5, 6, TD3Config(hidden=32), CQLConfig(alpha=0.0, target_noise=TD3Config().policy_noise), seed=3)
    for b in batches:
        td3.update(b)
        cql0.update(b)
    assert torch.equal(_params(td3.critic1), _params(cql0.critic1)) and torch.equal(_params(td3.actor),
                                                                                      _params(cql0.actor))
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


def _imagination(world, lam=0.5, horizon=3, batch=16, zero_init=False, seed=0, actor_start=0, lam_online=None):
    """A hybrid agent with a buffer of two logged batches (the dataset's), ready for L_WM."""
    from operators.data import load_trajectories
    from pendata.env import INPUTS
    from pendata.sim.recipes import Recipe
    from policies.hybrid import plant_inputs

    model = world["model"]
    view = ModelView(model)
    tr = load_trajectories(world["dataset"], "train", states=model.config.states, actions=model.config.actions)
    T = tr.t.shape[1] - 1
    buf = EpisodeBuffer(len(view.names), 6, len(view.states), len(INPUTS), T, capacity=4)
    st, t = torch.from_numpy(tr.states[:2]), torch.from_numpy(tr.t[:2].astype(np.float32))
    z = torch.stack([view.encode(st[:, i], t[:, i]) for i in range(T + 1)], 1).numpy()
    slots = buf.begin(2, {"z": z[:, :1], "states": tr.states[:2, :1], "t": tr.t[:2, :1],
                          "inputs": plant_inputs(tr.actions[:2, :1], model)}, first=0)
    u = plant_inputs(tr.actions[:2], model)
    for k in range(T):
        buf.write(slots, k, np.ones(2, bool), z[:, k + 1], np.zeros((2, 6), np.float32), np.ones(2, np.float32),
                  np.zeros(2, np.float32), tr.states[:2, k + 1], u[:, k], tr.t[:2, k + 1])
    imag = Imagination(model, view, Recipe().table(0.2, T), 0.2, 0.995, 0.1, horizon, batch)
    agent = HybridTD3(len(view.names), 6, TD3Config(hidden=32), HybridConfig(lam=lam, horizon=horizon,
                                                                              zero_init=zero_init,
                                                                              actor_start=actor_start,
                                                                              lam_online=lam_online), seed=seed)
    agent.attach(imag, buf, np.random.default_rng(seed))
    return agent, imag, buf


def test_lam_1_is_td3_update_for_update(world):
    agent, _, buf = _imagination(world, lam=1.0)
    td3 = TD3(agent.actor.net[0].in_features, 6, TD3Config(hidden=32), seed=0)
    rng = np.random.default_rng(5)
    for _ in range(12):
        b = buf.sample(64, rng)
        agent.update(b)
        td3.update(b)
    for m1, m2 in ((agent.actor, td3.actor), (agent.critic1, td3.critic1), (agent.critic2_t, td3.critic2_t)):
        assert torch.equal(_params(m1), _params(m2))
    assert agent.imagination.model_steps == 0          # L_WM was not computed


def test_lam_online_takes_over_when_the_plant_batches_begin(world):
    agent, imag, buf = _imagination(world, lam=0.5, lam_online=1.0)
    rng = np.random.default_rng(5)
    for _ in range(2):                                   # TD3's delayed actor update
        agent.update(buf.sample(64, rng))
    steps = imag.model_steps
    assert steps > 0 and agent.lam == 0.5                # the warm-up's loss: L_WM through the model
    agent.online()
    td3 = TD3(agent.actor.net[0].in_features, 6, TD3Config(hidden=32), seed=1)
    td3.load_training_state(*agent.training_state())     # the same networks, optimisers, noise and count
    for _ in range(4):                                   # from here on TD3's updates exactly, no model step
        b = buf.sample(64, rng)
        agent.update(b)
        td3.update(b)
    assert agent.lam == 1.0 and imag.model_steps == steps
    for m1, m2 in ((agent.actor, td3.actor), (agent.critic1, td3.critic1), (agent.critic2_t, td3.critic2_t)):
        assert torch.equal(_params(m1), _params(m2))
    same, _, _ = _imagination(world, lam=0.5)
    same.online()
    assert same.lam == 0.5                               # unset: lam throughout


def test_the_actor_waits_for_actor_start_critic_updates(world):
    agent, _, buf = _imagination(world, lam=0.5, actor_start=6)
    actor0, critic0, actor_t0 = _params(agent.actor), _params(agent.critic1), _params(agent.actor_t)
    rng = np.random.default_rng(5)
    for _ in range(6):
        assert "actor_loss" not in agent.update(buf.sample(64, rng))
    assert torch.equal(_params(agent.actor), actor0) and torch.allclose(_params(agent.actor_t), actor_t0, atol=1e-6)
    assert not torch.equal(_params(agent.critic1), critic0) and agent.imagination.model_steps == 0
    infos = [agent.update(buf.sample(64, rng)) for _ in range(2)]
    assert "actor_loss" in infos[1] and not torch.equal(_params(agent.actor), actor0)
    assert agent.imagination.model_steps > 0
    with pytest.raises(ValueError, match="actor_start"):
        HybridConfig(actor_start=-1)


def test_the_model_based_loss_reaches_the_actor_through_the_world_model_only(world):
    agent, imag, buf = _imagination(world, lam=0.5, horizon=3, batch=8)
    for p in world["model"].parameters():
        p.grad = None                                   # training left its last gradients
    loss, g = imag.loss(buf, np.random.default_rng(1), agent.actor, (agent.critic1, agent.critic2))
    loss.backward()
    assert all(p.grad is None for p in agent.critic1.parameters())          # the critics take no gradient
    assert all(p.grad is None for p in world["model"].parameters())         # nor the frozen world model
    bias = agent.actor.net[-1].bias
    grad = bias.grad.clone()
    assert grad.abs().sum() > 0 and float(g) > 0
    # the analytic gradient matches central finite differences of the same rollouts (same start points)
    eps = 1e-2
    for j in (0, 2):                            # Fs, Fg: an input the model reads in its rollouts
        vals = []
        for sgn in (1, -1):
            with torch.no_grad():
                bias[j] += sgn * eps
            loss_j, _ = imag.loss(buf, np.random.default_rng(1), agent.actor, (agent.critic1, agent.critic2))
            vals.append(float(loss_j.detach()))
            with torch.no_grad():
                bias[j] -= sgn * eps
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert fd == pytest.approx(float(grad[j]), rel=0.05, abs=1e-4), (j, fd, float(grad[j]))


@pytest.fixture(scope="module")
def no_feed_world(world):
    """The same data and model family without the PAA feed input: the model predicts the feed as a state."""
    from operators.train import TrainConfig, train

    model, _ = train(world["dataset"], TrainConfig(family="mlp", epochs=1, samples_per_epoch=256, val_samples=128,
                                                   rollout_steps=2, batch_size=64, hyper=(("hidden", 16),),
                                                   paa_feed=False), log=lambda s: None)
    model.save(world["root"] / "wm-no-feed")
    return {**world, "model_dir": world["root"] / "wm-no-feed", "model": model}


def test_a_model_without_the_feed_input_imagines_without_the_loop_and_its_hybrid_trains(no_feed_world, tmp_path):
    from pendata.env import INPUTS, OBS_SETS
    from policies.train import AgentConfig, train_agent

    model = no_feed_world["model"]
    assert "Fpaa" in model.config.states and "Fpaa" not in model.config.actions
    view = ModelView(model)
    # the actor reads the feed the plant's loop applied, an online channel, as one of the model's states
    assert "Fpaa" in view.states and view.columns(OBS_SETS["online"] + ("S", "X", "P", "PAA", "NH3", "viscosity"))
    assert INPUTS.index("Fpaa") not in view.model_inputs
    agent, imag, buf = _imagination(no_feed_world, lam=0.5, horizon=3, batch=8)
    from operators.base import History

    h = History(torch.from_numpy(buf.states[:1, :imag.n_hist]),
                torch.from_numpy(buf.inputs[:1, :imag.n_hist][..., view.model_inputs]),
                torch.from_numpy(buf.t[:1, :imag.n_hist]))
    assert imag.loop(h) is None                 # nothing to close: the model predicts the feed itself
    loss, g = imag.loss(buf, np.random.default_rng(1), agent.actor, (agent.critic1, agent.critic2))
    loss.backward()
    grad = agent.actor.net[-1].bias.grad
    assert torch.isfinite(loss) and grad.abs().sum() > 0 and float(g) > 0
    cfg = AgentConfig(algo="hybrid", obs="estimated", steps=300, envs=1, start_steps=0, updates_per_step=0.1,
                      eval_seeds=(101,), buffer=5000,
                      hybrid=HybridConfig(model=str(no_feed_world["model_dir"]),
                                          root=str(no_feed_world["root"] / "datasets"), warmup_batches=2,
                                          warmup_envs=2, warmup_updates_per_step=0.02, horizon=2, wm_batch=8,
                                          actor_start=4))
    folder, rec = train_agent(cfg, tmp_path / "h", log=lambda s: None)
    assert rec["warmup"]["imagined_steps"] > 0 and rec["model_steps"] > 0 and rec["plant_steps"] == 300
    assert np.isfinite(rec["eval_yield_kg"])


def test_the_hybrid_trains_warms_up_and_its_folder_loads_to_the_same_actions(world, tmp_path):
    from pendata.env import OBS_SETS
    from policies import load_pretrained
    from policies.networks import PolicyError
    from policies.train import AgentConfig, train_agent

    cfg = AgentConfig(algo="hybrid", obs="estimated", steps=300, envs=1, start_steps=0, updates_per_step=0.1,
                      eval_seeds=(101,), buffer=5000,
                      hybrid=HybridConfig(model=str(world["model_dir"]), root=str(world["root"] / "datasets"),
                                          warmup_batches=2, warmup_envs=2, warmup_updates_per_step=0.02, horizon=2,
                                          wm_batch=8, actor_start=4))
    folder, rec = train_agent(cfg, tmp_path / "h", log=lambda s: None)
    assert rec["warmup"]["batches"] == 2 and rec["warmup"]["imagined_steps"] > 0 and rec["model_steps"] > 0
    assert rec["plant_steps"] == 300 and rec["updates"] > 0
    card = (folder / "README.md").read_text()
    assert 'kind: "policy"' in card and "world_model:" in card and world["model"].config.dataset["fingerprint"] in card
    pol = load_pretrained(folder)
    obs = np.random.default_rng(0).uniform(0, 1, (5, len(OBS_SETS["estimated"]))).astype(np.float32) * 100
    again = load_pretrained(folder)
    assert np.array_equal(pol.act(obs), again.act(obs)) and pol.act(obs).shape == (5, 6)
    # the evaluation training wrote is the loaded policy's under the same protocol (the comparison reuses it)
    from policies.evaluate import run_policy, saved_evaluation

    saved = saved_evaluation(folder, [101], "estimated")
    fresh = run_policy(again, [101], obs="estimated")
    fresh.pop("traces")
    same = ("seeds", "obs", "per_batch", "summary", "model_steps_per_batch")          # not its name or wall time
    assert saved is not None and json.dumps({k: saved[k] for k in same}) == json.dumps({k: fresh[k] for k in same})
    assert saved["summary"]["yield_kg"]["mean"] == rec["eval_yield_kg"]
    # the recipe's reference runs on the online set (no estimator): its batches are the estimated set's
    from policies.baselines import RecipePolicy
    from policies.evaluate import recipe_run

    ref = recipe_run([101])
    assert ref["obs"] == "online" and ref["summary"]["yield_kg"]["mean"] == rec["recipe_yield_kg"]
    assert json.dumps(run_policy(RecipePolicy(), [101], obs="estimated")["per_batch"]) == json.dumps(ref["per_batch"])
    assert saved_evaluation(folder, [102], "estimated") is None and saved_evaluation(folder, [101], "oracle") is None
    assert saved_evaluation(tmp_path, [101], "estimated") is None
    with pytest.raises(PolicyError, match="reads 'S'"):
        pol.config.__class__(**{**pol.config.__dict__, "obs_names": OBS_SETS["online"]}).input_columns()


def test_the_world_model_picks_the_snapshot_it_rates_best_and_training_is_unchanged(world, tmp_path):
    """select = k scores the actor's snapshots on k logged windows and keeps the best-rated; everything
    else (critics, plant batches) is the select = 0 run's, whose final policy is the last actor."""
    from dataclasses import replace

    from safetensors.torch import load_file

    from pendata.env import PenSimVectorEnv
    from policies import load_pretrained
    from policies.hybrid import _select
    from policies.train import AgentConfig, train_agent

    hyb = HybridConfig(model=str(world["model_dir"]), root=str(world["root"] / "datasets"), warmup_batches=2,
                       warmup_envs=2, warmup_updates_per_step=0.05, horizon=2, wm_batch=8, actor_start=4)
    base = dict(algo="hybrid", obs="estimated", steps=600, envs=1, start_steps=0, updates_per_step=0.1,
                eval_seeds=(101,), buffer=5000)
    f0, r0 = train_agent(AgentConfig(**base, hybrid=replace(hyb, select=0)), tmp_path / "last", log=lambda s: None)
    f2, r2 = train_agent(AgentConfig(**base, hybrid=replace(hyb, select=3)), tmp_path / "sel", log=lambda s: None)
    assert "selection" not in r0
    sel = r2["selection"]
    eps = [f"episode {i}" for i in range(r2["episodes"])]
    assert sel["snapshots"] == ["start", "warm-up", *eps] and sel["windows"]["n"] == 3
    assert sel["gain_kg"][0] == 0.0                   # the zero-initialised actor is the recipe
    assert sel["chosen"] == sel["snapshots"][int(np.argmax(sel["gain_kg"]))]
    w0, w2 = load_file(str(f0 / "model.safetensors")), load_file(str(f2 / "model.safetensors"))
    assert all(torch.equal(w0[k], w2[k]) for k in w0 if k.startswith("critic"))
    assert r2["batch_yields_kg"] == r0["batch_yields_kg"]
    assert sel["last_eval_yield_kg"] == r0["eval_yield_kg"]
    assert f"snapshot `{sel['chosen']}`" in (f2 / "README.md").read_text()
    assert "snapshot" not in (f0 / "README.md").read_text()
    # the saved actor is the chosen snapshot: the world model rates it as the selection did
    pol = load_pretrained(f2)
    imag = Imagination(world["model"], ModelView(world["model"]), PenSimVectorEnv(1).recipe, 0.2, 0.99, 1.0, 2, 8)
    again = _select(pol.actor, [("saved", pol.actor.state_dict())], imag, replace(hyb, select=3), 0, lambda s: None)
    assert again["gain_kg"][0] == pytest.approx(sel["gain_kg"][sel["snapshots"].index(sel["chosen"])], abs=1e-6)
    same = all(torch.equal(w0[k], w2[k]) for k in w0 if k.startswith("actor"))
    assert same == (sel["chosen"] == eps[-1])



def test_judges_rate_the_snapshots_through_the_actors_view_and_the_lowest_rating_picks(world, no_feed_world,
                                                                                       tmp_path):
    """HybridConfig.judges: each judge rates every snapshot on its own training data's windows, reading its
    predictions through the actor's view (the own model as a judge rates exactly as the own model); the kept
    snapshot maximises the lowest rating; a judge that cannot feed the actor, or judges without selection,
    are refused before any training."""
    from dataclasses import replace

    from pendata.env import PenSimVectorEnv
    from policies.hybrid import _load_judges, _select
    from policies.networks import PolicyError

    model, judge = world["model"], no_feed_world["model"]
    view = ModelView(model)
    assert set(view.names) < set(ModelView(judge).names)            # the judge also predicts the PAA feed
    imag = Imagination(model, view, PenSimVectorEnv(1).recipe, 0.2, 0.99, 1.0, 2, 8)
    actor = HybridTD3(len(view.names), 6, TD3Config(hidden=32), HybridConfig(zero_init=True), seed=0).actor
    g = torch.Generator().manual_seed(3)
    snaps = [("start", {k: v.clone() for k, v in actor.state_dict().items()})]
    for i in range(3):                                               # actors away from the recipe
        snaps.append((f"episode {i}", {k: v + 0.3 * torch.randn(v.shape, generator=g)
                                       for k, v in actor.state_dict().items()}))
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    hyb = HybridConfig(root=str(world["root"] / "datasets"), select=3)
    alone = _select(actor, snaps, imag, hyb, 0, lambda s: None)
    assert "judges" not in alone
    both = _select(actor, snaps, imag, hyb, 0, lambda s: None, [("own", model), ("no-feed", judge)])
    assert all(torch.equal(before[k], v) for k, v in actor.state_dict().items())        # left as found
    assert both["gain_kg"] == alone["gain_kg"]
    assert both["judges"]["own"] == pytest.approx(alone["gain_kg"], abs=1e-4)            # the view map is exact
    j = both["judges"]["no-feed"]
    assert j[0] == 0.0 and len(j) == 4 and max(abs(a - b) for a, b in zip(j, alone["gain_kg"])) > 1.0
    score = np.minimum(alone["gain_kg"], j)
    assert both["score_kg"] == pytest.approx(score.tolist(), abs=1e-4)
    assert both["chosen"] == both["snapshots"][int(np.argmax(score))] and both["own_choice"] == alone["chosen"]
    # a training run with a judge: what the judge changed is in the record, the own pick's held-out yield with it
    from policies.train import AgentConfig, train_agent

    hyb_run = HybridConfig(model=str(world["model_dir"]), root=str(world["root"] / "datasets"), warmup_batches=2,
                           warmup_envs=2, warmup_updates_per_step=0.05, horizon=2, wm_batch=8, actor_start=4,
                           select=3, judges=str(no_feed_world["model_dir"]))
    _, rec = train_agent(AgentConfig(algo="hybrid", obs="estimated", steps=600, envs=1, start_steps=0,
                                     updates_per_step=0.1, eval_seeds=(101,), buffer=5000, hybrid=hyb_run),
                         tmp_path / "judged", log=lambda s: None)
    sel = rec["selection"]
    assert list(sel["judges"]) == [str(no_feed_world["model_dir"])]
    assert sel["own_choice"] == sel["snapshots"][int(np.argmax(sel["gain_kg"]))]
    assert sel["chosen"] == sel["snapshots"][int(np.argmax(sel["score_kg"]))]
    assert ("own_eval_yield_kg" in sel) == (sel["own_choice"] != sel["chosen"])
    # refused before training
    with pytest.raises(PolicyError, match="need --select > 0"):
        _load_judges(replace(hyb, judges=str(no_feed_world["model_dir"]), select=0), view, False)
    with pytest.raises(PolicyError, match="does not predict Fpaa"):
        _load_judges(replace(hyb, judges=str(world["model_dir"])), ModelView(judge), False)
    with pytest.raises(PolicyError, match="--judges"):
        _load_judges(replace(hyb, judges=str(tmp_path / "nowhere")), view, False)
    with pytest.raises(ValueError, match="judges must be"):
        HybridConfig(judges="a,,b")
    assert HybridConfig(judges="a, b,a").judge_names() == ["a", "b"]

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


def test_the_refit_continues_from_the_current_weights_and_names_its_data(world):
    from pendata.sim import Engine, Recipe
    from policies.hybrid import _refit

    model = world["model"]
    eng = Engine()
    rows0 = eng.reset([501])
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    rows = np.concatenate([rows0[:, None], eng.run(tab[None])], axis=1)
    hyb = HybridConfig(root=str(world["root"] / "datasets"), refit_epochs=1)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    new = _refit(model, [(rows, [501])], hyb, seed=0, log=lambda s: None)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())      # the original is untouched
    assert new is not model and not any(p.requires_grad for p in new.parameters())
    refit = new.config.dataset["refit"]
    assert refit["plant_batches"] == [501] and refit["base"]["id"] == model.config.dataset["id"]
    assert new.config.dataset["fingerprint"] == model.config.dataset["fingerprint"]
    assert torch.equal(new.state_mean, model.state_mean)                              # the normaliser is kept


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
    assert torch.equal(high.log_alpha, again.log_alpha) and torch.equal(_params(high.critic1), _params(again.critic1))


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
    assert torch.equal(cql.log_temp, again.log_temp) and torch.equal(_params(cql.actor), _params(again.actor))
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
        assert torch.equal(_params(plain.actor), _params(every.actor))
        assert torch.equal(_params(plain.critic1), _params(every.critic1))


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


def test_imagined_gain_is_zero_for_the_recipe_and_moves_with_the_actions(world):
    from pendata.env import OBS_SETS
    from policies.hybrid import imagined_gain
    from policies.networks import ActorPolicy, PolicyConfig

    model = world["model"]
    view = ModelView(model)
    agent = HybridTD3(len(view.names), 6, TD3Config(hidden=16), HybridConfig(zero_init=True), seed=0)
    pcfg = PolicyConfig(algo="hybrid", obs="estimated", obs_names=tuple(OBS_SETS["estimated"]), n_act=6, hidden=16,
                        obs_mean=tuple(map(float, view.mean)), obs_std=tuple(map(float, view.std)),
                        inputs=view.names)
    pol = ActorPolicy(pcfg, agent.actor)
    r = imagined_gain(pol, model, [201, 202])
    assert r["gain_kg"] == 0.0 and r["from_h"] == model.config.history_hours and len(r["policy_kg"]) == 2
    with torch.no_grad():
        agent.actor.net[-1].bias[0] = 3.0               # the sugar feed held near +10 %
    moved = imagined_gain(pol, model, [201, 202])
    assert moved["recipe_kg"] == r["recipe_kg"] and moved["gain_kg"] != 0.0 and np.isfinite(moved["gain_kg"])
    # the same actor reading its channels in another order and normalised otherwise (another model's view):
    # read by name and normalised as the policy was, it acts and is rated as before
    import copy
    from dataclasses import replace

    perm = list(range(len(view.names)))[::-1]
    d = np.linspace(-1.0, 1.0, len(perm))
    other = copy.deepcopy(agent.actor)
    first = agent.actor.net[0]
    with torch.no_grad():
        other.net[0].weight.copy_(2.0 * first.weight[:, perm])
        other.net[0].bias.copy_(first.bias + first.weight[:, perm] @ torch.tensor(d / view.std[perm], dtype=torch.float32))
    cfg2 = replace(pcfg, inputs=tuple(view.names[i] for i in perm), obs_mean=tuple(map(float, view.mean[perm] + d)),
                   obs_std=tuple(map(float, 2.0 * view.std[perm])))
    again = imagined_gain(ActorPolicy(cfg2, other), model, [201, 202])
    assert again["gain_kg"] == pytest.approx(moved["gain_kg"], abs=0.05)
    with pytest.raises(ValueError, match="does not predict CO2_d"):
        imagined_gain(ActorPolicy(replace(pcfg, inputs=(*view.names[:-1], "CO2_d")), agent.actor), model, [201])
    # a policy that names no channels reads its whole observation: the plant's measurements, not the model's
    online = PolicyConfig(algo="cql", obs="online", obs_names=tuple(OBS_SETS["online"]), n_act=6, hidden=16,
                          obs_mean=(0.0,) * 21, obs_std=(1.0,) * 21)
    from policies.networks import Actor

    with pytest.raises(ValueError, match="does not predict Wt"):
        imagined_gain(ActorPolicy(online, Actor(21, 6, 16)), model, [201])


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


def test_imagined_batches_and_the_model_based_loss_step_a_stateful_model_as_its_rollout(world):
    """A world model that carries a memory (the stateful LSTM) is the same model in the warm-up's imagined
    batches, in L_WM's rollouts and in ``rollout``: each advances it through start / step."""
    from operators import History
    from operators.data import load_trajectories
    from operators.train import TrainConfig, train

    # a short window (1 h), so what the memory holds from before the window still moves the predictions
    model, _ = train(world["dataset"], TrainConfig(family="lstm", epochs=1, samples_per_epoch=256, val_samples=128,
                                                   rollout_steps=2, batch_size=64, history_hours=1.0,
                                                   hyper=(("hidden", 16), ("stateful", 1))), log=lambda s: None)
    model.requires_grad_(False)
    agent, imag, buf = _imagination({**world, "model": model}, horizon=4, batch=8)
    tr = load_trajectories(world["dataset"], "train", states=model.config.states, actions=model.config.actions)
    n, k0 = imag.n_hist, imag.T - 8                       # the batches' last 8 steps
    h = History(*(torch.from_numpy(np.ascontiguousarray(x[:2, k0 - n + 1:k0 + 1]).astype(np.float32))
                  for x in (tr.states, tr.actions, tr.t)))
    rng = np.random.default_rng(0)
    steps = []
    imag.episodes(h, k0, lambda z, k: rng.uniform(-1, 1, (2, 6)).astype(np.float32), 0.0, 0.0,
                  on_step=lambda k, step: steps.append(step))
    assert len(steps) == 8
    u = torch.from_numpy(np.stack([s["inputs"] for s in steps[:8]], 1))[..., imag.view.model_inputs]
    rolled = model.rollout(h, u, torch.full(u.shape[:2], 0.2))
    np.testing.assert_allclose(np.stack([s["states_next"] for s in steps[:8]], 1), rolled.numpy(),
                               rtol=1e-5, atol=1e-4)
    # L_WM through the same rollouts: its gradient still matches a finite difference
    loss, _ = imag.loss(buf, np.random.default_rng(1), agent.actor, (agent.critic1, agent.critic2))
    loss.backward()
    bias = agent.actor.net[-1].bias
    grad, eps, vals = float(bias.grad[0]), 1e-2, []
    for sgn in (1, -1):
        with torch.no_grad():
            bias[0] += sgn * eps
        vals.append(float(imag.loss(buf, np.random.default_rng(1), agent.actor,
                                    (agent.critic1, agent.critic2))[0].detach()))
        with torch.no_grad():
            bias[0] -= sgn * eps
    assert grad != 0.0 and (vals[0] - vals[1]) / (2 * eps) == pytest.approx(grad, rel=0.05, abs=1e-4)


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
