"""The hybrid world-model TD3: its model-based loss, imagination, warm-up and online stages, snapshot selection and
judges, the refit (the method's other agents: test_method)."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from policies.buffer import EpisodeBuffer
from policies.hybrid import HybridConfig, HybridTD3, Imagination, ModelView
from policies.td3 import TD3, TD3Config

from .helpers import flat_params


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
        assert torch.equal(flat_params(m1), flat_params(m2))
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
        assert torch.equal(flat_params(m1), flat_params(m2))
    same, _, _ = _imagination(world, lam=0.5)
    same.online()
    assert same.lam == 0.5                               # unset: lam throughout


def test_the_actor_waits_for_actor_start_critic_updates(world):
    agent, _, buf = _imagination(world, lam=0.5, actor_start=6)
    actor0, critic0, actor_t0 = flat_params(agent.actor), flat_params(agent.critic1), flat_params(agent.actor_t)
    rng = np.random.default_rng(5)
    for _ in range(6):
        assert "actor_loss" not in agent.update(buf.sample(64, rng))
    assert torch.equal(flat_params(agent.actor), actor0) and torch.allclose(flat_params(agent.actor_t), actor_t0, atol=1e-6)
    assert not torch.equal(flat_params(agent.critic1), critic0) and agent.imagination.model_steps == 0
    infos = [agent.update(buf.sample(64, rng)) for _ in range(2)]
    assert "actor_loss" in infos[1] and not torch.equal(flat_params(agent.actor), actor0)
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
    assert again["gain_kg"][0] == pytest.approx(sel["gain_kg"][sel["snapshots"].index(sel["chosen"])], abs=1e-3)
    same = all(torch.equal(w0[k], w2[k]) for k in w0 if k.startswith("actor"))
    assert same == (sel["chosen"] == eps[-1])


def test_judges_rate_the_snapshots_through_the_actors_view_and_the_lowest_rating_picks(world, no_feed_world,
                                                                                       tmp_path):
    """HybridConfig.judges: each judge rates every snapshot on its own training data's windows, reading its
    predictions through the actor's view (the own model as a judge rates exactly as the own model); the kept
    snapshot maximises the lowest rating; a judge that cannot feed the actor, or judges without selection,
    are refused before any training."""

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
