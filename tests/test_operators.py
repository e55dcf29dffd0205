"""World models: one contract for every family, the CLI, the zoo loader, the surrogate env."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from operators import History, ModelConfig, ModelError, load, load_pretrained
from operators.data import all_starts, load_trajectories, windows
from operators.evaluate import benchmark, mechanistic_reference, mechanistic_replay
from operators.registry import FAMILIES
from operators.surrogate import SurrogateEnv
from operators.train import TrainConfig, _loss, train
from pendata.generate import GenerateConfig, generate
from pendata.store import source_fingerprint

from .inprocess import run_main

FAMS = sorted(FAMILIES)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm")
    out = generate(GenerateConfig(batches=10, split=(0.6, 0.2, 0.2)), root)
    return out.path


def _small(family, **kw):
    return TrainConfig(family=family, epochs=2, samples_per_epoch=512, val_samples=256, rollout_steps=2,
                       batch_size=128, **kw)


@pytest.fixture(scope="module")
def trained(data):
    return {f: train(data, _small(f), log=lambda s: None) for f in FAMS}


def _history(model, batch=3, n=None):
    n = n or model.config.n_history
    g = torch.Generator().manual_seed(1)
    return History(torch.randn(batch, n, model.n_states, generator=g) * model.state_std + model.state_mean,
                   torch.randn(batch, n, len(model.config.actions), generator=g) * model.action_std
                   + model.action_mean,
                   torch.arange(n, dtype=torch.float32).repeat(batch, 1) * 0.2 + 10.0)


@pytest.mark.parametrize("family", FAMS)
def test_shapes_and_other_sampling_rates(trained, family):
    model, _ = trained[family]
    h = _history(model)
    assert model(h, torch.full((3,), 0.2)).shape == (3, model.n_states)
    # the same 4 h window at 6 and 24 min: every family reads it (FNO and LSTM natively, MLP resampled)
    for n in (41, 11):
        assert model(_history(model, n=n), torch.full((3,), 0.2)).shape == (3, model.n_states)
    out = model.rollout(h, torch.zeros(3, 5, len(model.config.actions)) + model.action_mean, torch.full((3, 5), 0.2))
    assert out.shape == (3, 5, model.n_states)


@pytest.mark.parametrize("family", FAMS)
def test_save_and_load_give_bit_identical_outputs(trained, family, tmp_path):
    model, _ = trained[family]
    model.save(tmp_path / family)
    again = load(tmp_path / family)
    h = _history(model)
    assert torch.equal(model(h, torch.full((3,), 0.2)), again(h, torch.full((3,), 0.2)))
    assert again.config == model.config
    cfg = json.loads((tmp_path / family / "config.json").read_text())
    assert cfg["dataset"]["fingerprint"] and cfg["stats"]["state_std"]
    frozen = load_pretrained(tmp_path / family)
    assert not frozen.training and not any(p.requires_grad for p in frozen.parameters())


@pytest.mark.parametrize("family", FAMS)
def test_training_is_deterministic_under_a_seed(data, trained, family):
    again, _ = train(data, _small(family), log=lambda s: None)
    first, rec = trained[family]
    assert rec["code"] == source_fingerprint("pendata", "operators")     # the code that trained it, recorded
    for (k, a), b in zip(first.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), k
    other, _ = train(data, _small(family, seed=1), log=lambda s: None)
    assert not all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), other.state_dict().values()))


@pytest.mark.parametrize("family", FAMS)
def test_a_few_steps_of_training_lower_the_loss(data, family):
    torch.manual_seed(0)
    tr = load_trajectories(data, "train")
    cfg = ModelConfig(family=family, hyper={}, train_dt_h=tr.dt_h, stats=trained_stats(tr))
    model = FAMILIES[family](cfg)
    b, k = all_starts(tr, cfg.n_history, 2)
    sel = np.random.default_rng(0).choice(b.size, 256, replace=False)
    batch = windows(tr, cfg.n_history, k[sel], b[sel], 2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    before = _loss(model, batch).item()
    for _ in range(30):
        loss = _loss(model, batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert _loss(model, batch).item() < 0.8 * before


def test_mechanistic_reference_replays_the_plant(data):
    te = load_trajectories(data, "test")
    from operators.base import STATES
    exact = mechanistic_reference(data, te, list(STATES), hidden="true")
    assert exact["yield_error_pct_median"] < 1e-4          # float32 storage
    assert max(exact["rollout_nrmse"]["full"][c] for c in ("X", "P", "V")) < 1e-5
    mean = mechanistic_reference(data, te, list(STATES))
    # not knowing each batch's random parameters costs real accuracy
    assert mean["yield_error_pct_median"] > 0.5
    # the floor knows the parameters and the disturbances of the window; knowing them all replays the data
    whole = mechanistic_reference(data, te, list(STATES), hidden="floor", known_h=229.8, draws=2)
    assert whole["yield_error_pct_median"] < 0.01
    assert max(whole["rollout_nrmse"]["full"][c] for c in ("X", "P", "V")) < 1e-4
    late = mechanistic_reference(data, te, list(STATES), hidden="floor", known_h=200.0, draws=2)
    floor = mechanistic_reference(data, te, list(STATES), hidden="floor", draws=4)
    assert floor["known_h"] == 8.0 and floor["draws"] == 4
    # the less of the batch's disturbances it knows, the worse even the right model predicts
    assert whole["yield_error_pct_median"] < late["yield_error_pct_median"] < floor["yield_error_pct_median"]
    assert floor["yield_error_pct_median"] > 0.5
    assert floor == mechanistic_reference(data, te, list(STATES), hidden="floor", draws=4)   # seeded
    other = mechanistic_reference(data, te, list(STATES), hidden="floor", draws=4, seed=1)
    assert other["yield_error_pct"] != floor["yield_error_pct"]
    with pytest.raises(ModelError, match="unknown reference"):
        mechanistic_reference(data, te, list(STATES), hidden="oracle")
    # the replay itself: whole batches from the true initial state, what the reference scores
    pred = mechanistic_replay(data, te, list(STATES), hidden="floor", draws=4)
    assert pred.shape == te.states.shape and pred.dtype == np.float64
    assert np.array_equal(pred[:, 0], te.states[:, 0])
    exact_pred = mechanistic_replay(data, te, list(STATES), hidden="true")
    assert np.allclose(exact_pred, te.states, rtol=1e-5, atol=1e-4)
    # identified in context: the batch's own run to the window's end, then the filter's state and parameters
    from pendata.schema import window_points

    n = window_points(24.0, te.dt_h)
    est_pred = mechanistic_replay(data, te, list(STATES), hidden="estimated", known_h=24.0)
    assert est_pred.shape == te.states.shape and np.isfinite(est_pred).all()
    assert np.allclose(est_pred[:, :n], te.states[:, :n], rtol=1e-5, atol=1e-4)
    assert not np.allclose(est_pred[:, n:], te.states[:, n:], rtol=1e-3)
    p_end = STATES.index("P")
    np.testing.assert_allclose(est_pred[:, -1, p_end], te.states[:, -1, p_end], rtol=0.3)
    ref = mechanistic_reference(data, te, list(STATES), hidden="estimated", known_h=24.0)
    assert ref["reference"] == "estimated" and "UKF" in ref["model"]


def test_the_identification_script_scores_against_the_floor_and_refuses_bad_flags(tmp_path, monkeypatch):
    """scripts/identify.py (issue 17, item 4): the share of the mean-parameter -> floor gap a model closes,
    and one-line refusals before anything is generated or trained."""
    from pathlib import Path

    scripts = Path(__file__).resolve().parent.parent / "scripts"
    monkeypatch.syspath_prepend(str(scripts))          # it imports compare_families, as `python scripts/...` does
    script = str(scripts / "identify.py")
    for args, msg in ((["--windows", "8,x"], "comma-separated hours"),
                      (["--windows", "8,230"], "between 0 and 230"),
                      (["--windows", "8,8"], "distinct"),
                      (["--families", "fno:history_hours=24"], "set by --windows"),
                      (["--families", "gru"], "unknown model family"),
                      (["--seeds", "0,a"], "comma-separated integers"),
                      (["--external-batches", "1"], "at least 2")):
        r = run_main(script, *args, "--root", str(tmp_path / "r"), "--out", str(tmp_path / "o"))
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "r").exists() and not (tmp_path / "o").exists()

    import identify

    assert identify.gap_closed(0.10, mean=0.10, floor=0.05) == 0.0
    assert identify.gap_closed(0.05, mean=0.10, floor=0.05) == 1.0
    assert identify.gap_closed(0.075, mean=0.10, floor=0.05) == pytest.approx(0.5)
    assert identify.gap_closed(0.2, mean=0.10, floor=0.05) < 0           # worse than knowing nothing
    assert identify.gap_closed(0.1, mean=0.05, floor=0.05) is None        # no gap to close
    d = identify.paired(np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 1.0]))
    assert d["mean_diff"] == pytest.approx(4 / 3) and d["ci95"][0] < 4 / 3 < d["ci95"][1]
    assert identify.window_spec("fno", 8.0) == "fno" and identify.window_spec("mlp", 24.0) == "mlp:history_hours=24"
    cell = lambda p, y: {"own": {"P": {"mean": p, "gap_closed": (0.10 - p) / 0.05}, "yield": {"mean": y}}}  # noqa: E731
    summary = {"fno@8": cell(0.10, 9.0), "fno:known_parameters=1@8": cell(0.06, 5.0), "mlp@8": cell(0.12, 9.5)}
    text = "\n".join(identify.known_parameters_section(["fno", "mlp", "fno:known_parameters=1"], [8.0], summary))
    assert "| fno | 8 h | 0.1000 | 0.0600 | 0.00 | 0.80 | 9.00 | 5.00 |" in text
    assert "| mlp |" not in text                                          # no twin, no row
    assert identify.known_parameters_section(["fno", "mlp"], [8.0], summary) == []


def trained_stats(tr):
    from operators.base import compute_stats

    rates = np.diff(tr.states, axis=1) / np.diff(tr.t, axis=1)[:, :, None]
    return compute_stats(tr.states.reshape(-1, tr.states.shape[2]),
                         tr.actions[:, :-1].reshape(-1, tr.actions.shape[2]), rates.reshape(-1, rates.shape[2]))


@pytest.mark.parametrize("pad", ["zero", "even"])
def test_fno_inference_path_equals_its_autograd_path(trained, pad):
    # without autograd the FNO sums its inner layers in reused buffers: the same numbers, bit for bit
    fno, _ = trained["fno"]
    model = FAMILIES["fno"](dataclasses.replace(fno.config, hyper={**fno.config.hyper, "pad": pad}))
    model.load_state_dict(fno.state_dict())
    model.eval().requires_grad_(False)
    h = _history(model, batch=5)
    acts = torch.randn(5, 7, len(model.config.actions)) * model.action_std + model.action_mean
    dts = torch.full((5, 7), 0.2)
    with torch.no_grad():
        fast = model.rollout(h, acts, dts)
    with torch.enable_grad():
        slow = model.rollout(h, acts, dts)
    assert torch.equal(fast, slow) and torch.isfinite(fast).all()


@pytest.mark.parametrize("family", FAMS)
def test_rollouts_are_differentiable_in_the_actions(trained, family):
    model, _ = trained[family]
    acts = (torch.zeros(2, 6, len(model.config.actions)) + model.action_mean).requires_grad_(True)
    out = model.rollout(_history(model, batch=2), acts, torch.full((2, 6), 0.2))
    out[:, -1, model.config.states.index("P")].sum().backward()
    assert acts.grad is not None and torch.isfinite(acts.grad).all() and acts.grad.abs().sum() > 0


def test_benchmark_record_and_rollout_metrics(data, trained):
    model, _ = trained["fno"]
    te = load_trajectories(data, "test")
    rec = benchmark(model, te, "fno", timing=True)
    for key in ("model", "params", "one_step_nrmse", "rollout_nrmse", "yield_error_pct_median",
                "steps_per_s_batch1", "steps_per_s_batch1024", "pensimpy_speedup"):
        assert key in rec
    assert set(rec["rollout_nrmse"]) == {"1h", "10h", "full"}
    assert rec["rollout_nrmse"]["1h"]["X"] <= rec["rollout_nrmse"]["full"]["X"] + 1e-9
    assert rec["steps_per_s_batch1024"] > rec["steps_per_s_batch1"]


def test_the_surrogate_env_steps_like_the_engine(trained):
    model, _ = trained["lstm"]
    env = SurrogateEnv(model)
    s = env.reset([1, 2])
    assert s.shape == (2, model.n_states)
    u = np.tile(np.array([80.0, 30, 60, 0.9, 0, 100, 8]), (2, 1))
    nxt, reward = env.step(u)
    assert nxt.shape == (2, model.n_states) and reward.shape == (2,) and np.all(np.isfinite(reward))
    with pytest.raises(ModelError, match="shape"):
        env.step(np.zeros((3, 7)))


@pytest.mark.parametrize("stateful", [0, 1])
def test_a_stateful_lstm_reads_every_point_since_the_rollouts_start_and_a_windowed_one_the_last_n(data, stateful):
    # a short window (1 h, 6 points), so the points before it still count
    model, _ = train(data, _small("lstm", history_hours=1.0, hyper=(("stateful", stateful),)), log=lambda s: None)
    assert model.stateful == stateful and model.config.hyper["stateful"] == stateful
    h = _history(model, n=4)             # any window length reads
    n, steps = h.states.shape[1], 6
    g = torch.Generator().manual_seed(2)
    fut = torch.randn(3, steps, len(model.config.actions), generator=g) * model.action_std + model.action_mean
    dts = torch.full((3, steps), 0.2)
    with torch.no_grad():
        pred = model.rollout(h, fut, dts)
        for j in range(steps):
            # the path so far as one history: the window, the predictions, the actions that acted
            path = History(torch.cat([h.states, pred[:, :j]], 1),
                           torch.cat([h.actions[:, :-1], fut[:, :j + 1]], 1),
                           torch.cat([h.t, h.t[:, -1:] + 0.2 * torch.arange(1, j + 1)], 1))
            seen = path if stateful else History(path.states[:, -n:], path.actions[:, -n:], path.t[:, -n:])
            torch.testing.assert_close(pred[:, j], model(seen, dts[:, j]), rtol=1e-5, atol=1e-4)
        if stateful:       # from the second step on the network reads more than the window model's n points
            dt = torch.full((3, 1), 1.0)
            whole = model.core(model.encode(path), dt)
            last_n = model.core(model.encode(History(path.states[:, -n:], path.actions[:, -n:], path.t[:, -n:])), dt)
            assert (whole - last_n).abs().max() > 1e-4
        # the surrogate env steps the same model: its states are the rollout's under the same inputs
        env = SurrogateEnv(model, paa_control=False)
        env.reset([1, 2])
        start = env.history
        u = start.actions[:, -1:].repeat(1, steps, 1) * torch.linspace(0.9, 1.1, steps)[None, :, None]
        rolled = model.rollout(start, u, torch.full((2, steps), 0.2))
        for j in range(steps):
            nxt, _ = env.step(u[:, j].numpy())
            np.testing.assert_allclose(nxt, rolled[:, j].numpy(), rtol=1e-5, atol=1e-4)
    if stateful:
        # the window's points before its last are read once, at the start, from the history alone: a gradient
        # through the steps' actions (the hybrid's, through a frozen model) leaves that read out, and is the
        # gradient of the model reading the whole window at the first step
        model.requires_grad_(False)
        roll = model.start(h)
        assert all(not m.requires_grad for m in roll.memory)
        a = fut[:, 0].clone().requires_grad_(True)
        nxt, _ = model.step(roll, a, dts[:, 0])
        (ga,) = torch.autograd.grad(nxt.sum(), a)
        b = fut[:, 0].clone().requires_grad_(True)
        whole = model(History(h.states, torch.cat([h.actions[:, :-1], b[:, None]], 1), h.t), dts[:, 0])
        (gb,) = torch.autograd.grad(whole.sum(), b)
        torch.testing.assert_close(nxt, whole.detach(), rtol=1e-5, atol=1e-4)  # one read or two: rounding
        torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-6)
    for bad in (2, -1, 0.5):
        with pytest.raises(ModelError, match="stateful"):
            _small("lstm", hyper=(("stateful", bad),))


def test_the_paa_loop_on_the_plants_own_paa_gives_the_feed_the_plant_applied():
    """``PaaLoop`` is the engine's loop: fed the plant's PAA it reproduces the feed the plant recorded."""
    from operators.surrogate import PaaLoop
    from pendata import Engine, Recipe
    from pendata.sim.engine import RECORD

    eng = Engine()
    eng.reset([3, 4])
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    rows = np.stack([eng.step(np.tile(tab[k], (2, 1))) for k in range(200)], 1)      # rows 1..200
    paa = torch.tensor(rows[:, :, RECORD.index("PAA")], dtype=torch.float64)     # paa[:, i]: row i + 1
    fed = torch.tensor(rows[:, :, RECORD.index("Fpaa")], dtype=torch.float64)    # fed[:, i]: over (row i, row i + 1]
    k0 = 30                                                                        # 6 h, before the loop starts
    loop = PaaLoop(eng.dt_h, paa[:, k0 - 2], fed[:, k0 - 1])
    out = []
    for k in range(k0, 200):
        commanded = torch.full((2,), float(tab[k, 6]), dtype=torch.float64)
        out.append(loop(torch.full((2,), k * eng.dt_h, dtype=torch.float64), paa[:, k - 1], commanded))
    out = torch.stack(out, 1)
    np.testing.assert_allclose(out.numpy(), fed[:, k0:].numpy(), rtol=1e-9, atol=1e-9)
    assert not np.allclose(fed[:, 60:].numpy(), tab[61:201, 6])        # the loop did move the feed off the recipe
    np.testing.assert_array_equal(out[:, :20].numpy(), np.tile(tab[k0:k0 + 20, 6], (2, 1)))   # before 10 h: recipe


def test_the_surrogate_and_the_rollouts_feed_the_model_through_the_paa_loop(trained):
    from operators.surrogate import PaaLoop

    model, _ = trained["fno"]
    cfg = model.config
    j = cfg.actions.index("Fpaa")
    u = np.tile(np.array([80.0, 30, 60, 0.9, 0, 100, 8], np.float32), (2, 1))
    free, looped = SurrogateEnv(model, paa_control=False), SurrogateEnv(model)
    free.reset([1, 2])
    looped.reset([1, 2])
    while looped.k * looped.dt_h < 10.0:                              # before 10 h the commanded feed acts
        free.step(u)
        looped.step(u)
        assert np.array_equal(looped.applied, u)
    fed = []
    for _ in range(20):
        free.step(u)
        looped.step(u)
        fed.append(looped.applied[:, j])
        assert np.array_equal(free.applied, u)
    assert not np.allclose(fed, u[0, j])                               # after, the loop's
    assert not np.allclose(looped.history.states.numpy(), free.history.states.numpy())
    # a rollout's feedback: the loop decides the feed, the commanded one is ignored
    h = looped.history
    fut = torch.tensor(np.tile(u, (1, 5, 1)).reshape(2, 5, 7), dtype=torch.float32)
    other = fut.clone()
    other[..., j] = 0.0
    dts = torch.full((2, 5), looped.dt_h)
    with torch.no_grad():
        a = model.rollout(h, fut, dts, PaaLoop.for_model(cfg, h, looped.dt_h).actions)
        b = model.rollout(h, other, dts, PaaLoop.for_model(cfg, h, looped.dt_h).actions)
        assert torch.equal(a, b) and not torch.equal(a, model.rollout(h, fut, dts))
    from types import SimpleNamespace

    no_paa = SimpleNamespace(states=tuple(c for c in cfg.states if c != "PAA"), actions=cfg.actions)
    assert PaaLoop.for_model(no_paa, h, 0.2) is None                  # no PAA state: the commanded feed acts


def test_windows_at_a_stride_sample_the_states_and_average_the_actions_over_each_coarse_interval(data):
    tr = load_trajectories(data, "train")
    starts, batches = np.array([30, 57, 100]), np.array([0, 1, 2])
    w = windows(tr, 4, starts, batches, 3, stride=2)
    for i, (k, b) in enumerate(zip(starts, batches)):
        hist = k + 2 * np.arange(-3, 1)
        np.testing.assert_array_equal(w["states"][i].numpy(), tr.states[b, hist])
        np.testing.assert_array_equal(w["targets"][i].numpy(), tr.states[b, k + 2 * np.arange(1, 4)])
        # the action after a coarse point is the mean of the two fine actions it spans (the flows' volume kept)
        np.testing.assert_allclose(w["actions"][i].numpy(), (tr.actions[b, hist] + tr.actions[b, hist + 1]) / 2,
                                   rtol=1e-6)
        fut = k + 2 * np.arange(0, 3)
        np.testing.assert_allclose(w["future_actions"][i].numpy(), (tr.actions[b, fut] + tr.actions[b, fut + 1]) / 2,
                                   rtol=1e-6)
        np.testing.assert_allclose(w["dts"][i].numpy(), 2 * tr.dt_h, rtol=1e-6)
    # the coarse actions are computed once per stride and follow a new actions array
    assert tr.coarse_actions(2) is tr.coarse_actions(2) and tr.coarse_actions(1) is tr.actions
    tr.actions = tr.actions * 2.0
    np.testing.assert_allclose(windows(tr, 4, starts, batches, 3, stride=2)["actions"].numpy(),
                               2 * w["actions"].numpy(), rtol=1e-6)
    last = tr.coarse_actions(2)[:, -1]                                # the last point: its own action alone
    np.testing.assert_array_equal(last, tr.actions[:, -1])


def test_whole_batch_rollouts_can_close_the_paa_loop_on_the_models_own_paa(data, trained):
    """``full_rollouts(loop=True)``: after 10 h the feed is the loop's on the model's PAA, whatever was logged."""
    from operators.base import MODEL_INPUTS, STATES
    from operators.data import in_model_channels
    from operators.evaluate import full_rollouts, metrics_of_rollouts, n_history, rollout_metrics
    from operators.registry import MODELS
    from operators.surrogate import reads_paa_feed

    model, _ = trained["fno"]
    tr = load_trajectories(data, "test")
    j = model.config.actions.index("Fpaa")
    other = load_trajectories(data, "test")
    late = tr.t >= 10.5                                   # the loop acts from 10 h (the commanded feed before)
    other.actions[..., j][late] = 0.0
    assert reads_paa_feed(model.config)
    looped, logged = full_rollouts(model, tr, loop=True), full_rollouts(model, tr)
    np.testing.assert_array_equal(full_rollouts(model, other, loop=True), looped)   # the logged feed is not read
    assert not np.allclose(full_rollouts(model, other), logged)                   # open loop it is
    assert not np.allclose(looped, logged)
    assert rollout_metrics(model, tr, loop=True) == metrics_of_rollouts(looped, tr, n_history(model, tr),
                                                                        model.config.states)
    # a model that predicts the feed (no PAA feed input) reads the same rollout either way
    cfg = ModelConfig(family="fno", hyper={"width": 8, "modes": 2, "layers": 1}, states=(*STATES, "Fpaa"),
                      actions=MODEL_INPUTS[:-1])
    torch.manual_seed(0)
    nofeed = MODELS["fno"](cfg).eval()
    t2 = in_model_channels(tr, data, "test", cfg)
    assert not reads_paa_feed(nofeed.config)
    np.testing.assert_array_equal(full_rollouts(nofeed, t2, loop=True), full_rollouts(nofeed, t2))


def test_a_model_without_the_paa_feed_reads_the_six_inputs_an_agent_moves(data):
    from operators.surrogate import PaaLoop

    model, _ = train(data, _small("mlp", paa_feed=False), log=lambda s: None)
    assert model.config.actions == ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw")
    assert model.config.states[-1] == "Fpaa"                             # predicted, as the pH loop's flows are
    assert model.config.training["paa_feed"] is False
    env = SurrogateEnv(model)
    env.reset([1])
    assert env.loop is None                                              # no feed to set: the model learnt the loop
    nxt, reward = env.step(np.array([[80.0, 30, 60, 0.9, 0, 100]], np.float32))
    assert np.all(np.isfinite(nxt)) and np.isfinite(reward).all()
    assert PaaLoop.for_model(model.config, env.history, 0.2) is None
    with pytest.raises(ModelError, match="paa_feed"):
        TrainConfig(paa_feed="no")


def test_a_model_can_carry_more_of_the_datasets_channels_in_its_state(data):
    """``extra_states``: the dissolved CO2 (a state channel of every dataset) joins the model's state after
    ``STATES``; the model reads it from the window, predicts it, and the surrogate rolls it; a channel that is
    not a state or measured channel of the schema, or is one already, is a one-line ModelError."""
    from operators.base import STATES

    model, _ = train(data, _small("fno", paa_feed=False, extra_states=("CO2_d",)), log=lambda s: None)
    assert model.config.states == (*STATES, "CO2_d", "Fpaa")
    assert model.config.training["extra_states"] == ["CO2_d"]
    tr = load_trajectories(data, "test", states=model.config.states, actions=model.config.actions)
    assert tr.states.shape[2] == len(STATES) + 2 and (tr.states[:, 1:, len(STATES)] > 0).all()
    env = SurrogateEnv(model)
    env.reset([1])
    nxt, reward = env.step(np.array([[80.0, 30, 60, 0.9, 0, 100]], np.float32))
    assert nxt.shape[-1] == len(STATES) + 2 and np.all(np.isfinite(nxt)) and np.isfinite(reward).all()
    assert TrainConfig(extra_states=["CO2_d"]).extra_states == ("CO2_d",)
    for bad, msg in ((("Fs",), "not a state or measured"), (("nope",), "not a state or measured"),
                     (("X",), "already a state"), (("CO2_d", "CO2_d"), "already a state")):
        with pytest.raises(ModelError, match=msg):
            TrainConfig(extra_states=bad)


def run(*args):
    return subprocess.run([sys.executable, "-m", "operators.cli", *args], capture_output=True, text=True)


def test_cli_trains_and_benchmarks_a_model_without_the_paa_feed(data, tmp_path):
    out = tmp_path / "nofeed"
    r = run("train", "mlp", "--dataset", str(data), "--epochs", "1", "--rollout-steps", "1", "--out", str(out),
            "--quiet", "--hyper", "hidden=8", "--no-paa-feed")
    assert r.returncode == 0, r.stderr
    written = json.loads((out / "config.json").read_text())
    assert "Fpaa" not in written["actions"] and written["states"][-1] == "Fpaa"
    # benchmarked beside a model with the feed, each on the test batches in its own channels
    r = run("benchmark", "--dataset", str(data), "--models", f"{out},fno-pensim-v1", "--no-timing",
            "--json", str(tmp_path / "b.json"))
    assert r.returncode == 0, r.stderr
    recs = json.loads((tmp_path / "b.json").read_text())
    assert "Fpaa" in recs[0]["one_step_nrmse"] and "Fpaa" not in recs[1]["one_step_nrmse"]


def test_cli_train_writes_a_checkpoint_with_a_card(data, tmp_path):
    out = tmp_path / "mlp"
    r = run("train", "mlp", "--dataset", str(data), "--epochs", "1", "--rollout-steps", "1", "--out", str(out),
            "--quiet", "--hyper", "hidden=8", "--weight-decay", "0.05")
    assert r.returncode == 0, r.stderr
    written = json.loads((out / "config.json").read_text())
    assert written["hyper"] == {"action_rates": 0, "balances": 0, "clock": 1, "hidden": 8, "layers": 2,
                                "sugar_scale": 0.0}
    assert written["training"]["weight_decay"] == 0.05
    assert {p.name for p in out.iterdir()} >= {"model.safetensors", "config.json", "README.md", "metrics.json"}
    card = (out / "README.md").read_text()
    assert "model-index" in card and "full-rollout nRMSE X" in card
    r = run("benchmark", "--dataset", str(data), "--models", str(out), "--json", str(tmp_path / "b.json"))
    assert r.returncode == 0, r.stderr
    recs = json.loads((tmp_path / "b.json").read_text())
    assert recs[0]["simulator_steps_per_s"] > 0 and "| model |" in r.stdout
    # the mechanistic replays are benchmarked beside the models: mean parameters, and the floor
    assert [x["reference"] for x in recs if x["family"] == "reference"] == ["mean", "floor"]
    assert all(x["yield_error_pct_median"] > 0 for x in recs[-2:])
    assert "mechanistic (mean parameters)" in r.stdout
    assert "mechanistic (true parameters, disturbances known to 8 h)" in r.stdout


BAD_TRAIN = [(["gru"], "invalid choice"), (["fno", "--dataset", "{tmp}/nothing"], "neither a dataset folder")]
BAD_TRAIN += [([family, "--hyper", hyper], msg) for family, hyper, msg in (
    ("fno", "pad", "KEY=VALUE"), ("fno", "widht=8", "unknown fno hyper-parameter(s) widht"),
    ("fno", "pad=reflect", "pad must be 'zero' or 'even'"), ("fno", "balances=2", "balances must be 0 or 1"),
    ("fno", "width=0", "fno width must be an integer in 1 .. 1024"), ("fno", "modes=10000", "fno modes must be"),
    ("fno", "layers=nan", "fno layers must be"), ("fno", "width=1.5", "fno width must be"),
    ("mlp", "hidden=abc", "mlp hidden must be"), ("mlp", "hidden=-4", "mlp hidden must be"),
    ("mlp", "layers=0", "mlp layers must be"), ("lstm", "hidden=99999999", "lstm hidden must be"))]
BAD_TRAIN += [(["fno", flag, value], msg) for flag, value, msg in (
    ("--weight-decay", "-0.1", "weight_decay must be"), ("--weight-decay", "nan", "weight_decay must be"),
    ("--input-noise", "inf", "input_noise must be"), ("--input-noise", "-1", "input_noise"),
    ("--history-hours", "1e9", "history_hours must be at most 230"),
    ("--response-pairs", "-2", "response_pairs must be"), ("--pair-moves", "0", "pair_moves must be"),
    ("--pair-weight", "nan", "pair_weight must be"), ("--pair-yield-weight", "-1", "pair_yield_weight must be"),
    ("--pair-event-limit", "-1", "pair_event_limit must be"), ("--pair-event-limit", "inf", "pair_event_limit must be"))]
BAD_TRAIN += [(["mlp", "--out", "{tmp}/afile/m"], "is not a folder")]    # refused before any work


@pytest.mark.parametrize("args,msg", BAD_TRAIN)
def test_cli_train_refuses_bad_input(data, tmp_path, args, msg):
    (tmp_path / "afile").write_text("")
    args = [a.format(tmp=tmp_path) for a in args]
    extra = [] if "--dataset" in args else ["--dataset", str(data)]
    extra += [] if "--out" in args else ["--out", str(tmp_path / "h")]
    r = run_main("operators.cli", "train", *args, "--epochs", "1", *extra)
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "h").exists()


@pytest.mark.parametrize("cmd", ["benchmark", "transfer"])
@pytest.mark.parametrize("where,msg", [("no/b.json", "does not exist"), ("", "is a folder")])
def test_cli_json_outputs_that_cannot_be_written_are_refused(data, tmp_path, cmd, where, msg):
    args = (["benchmark", "--dataset", str(data), "--models", "mlp-pensim-v1"] if cmd == "benchmark" else
            ["transfer", "--model", "mlp-pensim-v1", "--datasets", str(data)])
    r = run_main("operators.cli", *args, "--json", str(tmp_path / where))
    assert r.returncode == 2 and msg in r.stderr and "|" not in r.stdout, r.stderr


@pytest.fixture()
def checkpoint(trained, tmp_path):
    model, _ = trained["fno"]
    ck = tmp_path / "ck"
    model.save(ck)
    return ck


@pytest.mark.parametrize("key,value,msg", [("schema_version", 99, "schema version"),
                                           ("history_hours", -3, "history_hours must be"),
                                           ("history_hours", 1e9, "history_hours"),
                                           ("hyper", "x", "hyper must be a mapping"),
                                           ("hyper", {"width": -1}, "fno width must")])
def test_cli_refuses_a_checkpoint_with_a_bad_config(data, checkpoint, key, value, msg):
    cfg = json.loads((checkpoint / "config.json").read_text())
    (checkpoint / "config.json").write_text(json.dumps({**cfg, key: value}))
    r = run_main("operators.cli", "benchmark", "--dataset", str(data), "--models", str(checkpoint))
    assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_cli_refuses_truncated_weights(data, checkpoint):
    blob = (checkpoint / "model.safetensors").read_bytes()
    (checkpoint / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    r = run_main("operators.cli", "benchmark", "--dataset", str(data), "--models", str(checkpoint))
    assert r.returncode == 2 and "corrupt" in r.stderr and "Traceback" not in r.stderr


def test_cli_transfer_evaluates_other_sampling_rates(data, trained, tmp_path):
    from pendata.variants import make_variant

    v24 = make_variant(data, "resample", data.parent, dt_minutes=24.0).path
    model, _ = trained["fno"]
    model.save(tmp_path / "fno")
    r = run("transfer", "--model", str(tmp_path / "fno"), "--datasets", f"{data},{v24}",
            "--json", str(tmp_path / "t.json"))
    assert r.returncode == 0, r.stderr
    recs = json.loads((tmp_path / "t.json").read_text())
    assert [round(x["dt_h"], 6) for x in recs] == [0.2, 0.4]
    assert recs[0]["ratio_to_training_rate"]["P"] == 1.0
    assert recs[1]["ratio_to_training_rate"]["P"] == pytest.approx(
        recs[1]["rollout_nrmse"]["full"]["P"] / recs[0]["rollout_nrmse"]["full"]["P"])
    assert "| dataset |" in r.stdout


ZOO = ("fno-pensim-v1", "mlp-pensim-v1", "lstm-pensim-v1")
DEFAULT_FINGERPRINT = "899c88759a79fe60de60f4a0159bf826ffefbe564772014809a1fc6f172a5f35"


@pytest.mark.parametrize("name", ZOO)
def test_the_published_zoo_loads_and_predicts(name, data):
    from operators.evaluate import one_step
    from operators.zoo import zoo_root

    folder = zoo_root() / name
    assert sum(p.stat().st_size for p in folder.iterdir()) < 10e6
    model = load_pretrained(name)
    assert model.config.dataset["fingerprint"] == DEFAULT_FINGERPRINT
    card = (folder / "README.md").read_text()
    metrics = json.loads((folder / "metrics.json").read_text())
    assert f"{metrics['metrics']['yield_error_pct_median']:.2f} %" in card
    assert {round(r["dt_h"] * 60) for r in metrics["transfer"]} == {6, 12, 24}
    # the frozen model still predicts this code's data one step ahead (seeds 1-10 of the default set)
    err = one_step(model, load_trajectories(data, "test"))
    assert max(err[c] for c in ("X", "P", "V")) < 0.01, err


@pytest.mark.parametrize("n,modes", [(51, 5), (82, 5), (10, 6), (11, 9)])
def test_spectral_conv_is_irfft_of_weighted_rfft(n, modes):
    """The DFT-basis products equal the textbook FNO layer, irfft(W * rfft(x)) on the kept modes."""
    from operators.fno import SpectralConv1d

    torch.manual_seed(0)
    conv = SpectralConv1d(6, modes).double()
    with torch.no_grad():
        conv.weight.normal_()
    x = torch.randn(4, n, 6, dtype=torch.float64)
    k = min(modes, n // 2 + 1)
    xf = torch.fft.rfft(x, dim=1, norm="forward")[:, :k]                       # (B, k, C_in)
    w = torch.complex(conv.weight[..., 0], conv.weight[..., 1])[:, :, :k]      # (C_in, C_out, k)
    yf = torch.zeros(4, n // 2 + 1, 6, dtype=torch.complex128)
    yf[:, :k] = torch.einsum("bki,iok->bko", xf, w)
    want = torch.fft.irfft(yf, n=n, dim=1, norm="forward")
    torch.testing.assert_close(conv(x), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("pad", ["zero", "even"])
def test_fno_reads_one_window_alike_at_any_sampling_rate(pad):
    """A smooth history sampled at 6, 12 or 24 min over the same hours gives nearly the same prediction."""
    torch.manual_seed(0)
    model = FAMILIES["fno"](ModelConfig(family="fno", hyper={"pad": pad}, history_hours=8.0)).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.3)

    def hist(dt):
        t = torch.arange(0, 8.0 + 1e-9, dt, dtype=torch.float32)[None].repeat(2, 1) + 20.0
        f = torch.sin(t[..., None] * torch.linspace(0.1, 0.5, 14) + torch.arange(2.0)[:, None, None])
        a = torch.cos(t[..., None] * torch.linspace(0.1, 0.4, 7))
        return History(1 + 0.1 * f, a, t)

    with torch.no_grad():
        out = {dt: model(hist(dt), torch.full((2,), 0.2)) for dt in (0.1, 0.2, 0.4)}
    ref = out[0.2] - hist(0.2).states[:, -1]
    for dt in (0.1, 0.4):
        diff = (out[dt] - hist(dt).states[:, -1] - ref).abs().max() / ref.abs().max()
        assert diff < 0.15, (dt, float(diff))      # 0.02-0.05; 0.6-6 with the transform not normalised by n
    with pytest.raises(ModelError, match="pad"):
        FAMILIES["fno"](ModelConfig(family="fno", hyper={"pad": "reflect"}))


def test_training_writes_every_hyper_parameter_and_the_mirrored_fno_round_trips(data, trained, tmp_path):
    """Checkpoints name every hyper-parameter (a later default change cannot alter them); pad=even trains and loads."""
    DEFAULTS = FAMILIES["fno"].defaults

    model, _ = trained["fno"]
    assert model.config.hyper == DEFAULTS and model.pad == "zero"
    assert trained["mlp"][0].config.hyper == FAMILIES["mlp"].defaults
    even, _ = train(data, _small("fno", hyper=(("pad", "even"),)), log=lambda s: None)
    assert even.pad == "even" and even.config.hyper == {**DEFAULTS, "pad": "even"}
    even.save(tmp_path / "even")
    again = load(tmp_path / "even")
    h = _history(model)
    assert again.pad == "even" and torch.equal(again(h, torch.full((3,), 0.2)), even(h, torch.full((3,), 0.2)))
    zero = FAMILIES["fno"](dataclasses.replace(even.config, hyper={**even.config.hyper, "pad": "zero"}))
    zero.load_state_dict(even.state_dict())             # the same weights read the window another way
    assert not torch.equal(zero.eval()(h, torch.full((3,), 0.2)), again(h, torch.full((3,), 0.2)))


def test_action_response_compares_predicted_and_true_yield_changes(trained):
    """No change gives exactly zero on both sides; the true change is the plant's own yield bookkeeping."""
    from operators.evaluate import action_response
    from pendata.sim import Engine
    from pendata.sim.engine import RECORD
    from pendata.sim.recipes import Recipe

    model, _ = trained["fno"]
    same = action_response(model, [1, 2], "Fs", 1.0)
    assert same["true_delta_kg"] == [0.0, 0.0] and same["pred_delta_kg"] == [0.0, 0.0]
    r = action_response(model, [1, 2], "Fs", 1.1)
    eng = Engine()
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    after = int(round(model.config.history_hours / eng.dt_h))
    yields = []
    for f in (1.0, 1.1):
        t = tab.copy()
        t[after:, 0] *= f
        eng.reset([1, 2])
        yields.append(eng.run(np.broadcast_to(t, (2,) + t.shape))[:, :, RECORD.index("yield_kg")].sum(axis=1))
    np.testing.assert_allclose(r["true_delta_kg"], yields[1] - yields[0], rtol=1e-6, atol=1e-3)
    assert abs(r["true_mean_kg"]) > 1.0 and np.all(np.isfinite(r["pred_delta_kg"]))
    with pytest.raises(ValueError, match="unknown input"):
        action_response(model, [1], "Fq")


@pytest.mark.parametrize("family", FAMS)
def test_balances_add_the_volume_and_dilution_terms_to_the_network_rate(data, trained, family):
    """balances=1: the same weights predict V changed by the flows in minus the discharge, and X, P, ... diluted."""
    from operators.base import BALANCES

    model = trained[family][0]
    assert model.balances == (family == "fno")                                  # the FNO's default

    def variant(on):
        m = FAMILIES[family](dataclasses.replace(model.config, hyper={**model.config.hyper, "balances": on}))
        m.load_state_dict(model.state_dict())
        return m.eval()

    free, bal = variant(0), variant(1)
    tr = load_trajectories(data, "test")
    n = free.config.n_history
    w = windows(tr, n, np.array([n + 10, 300, 900]), np.array([0, 1, 0]), 1)
    h = History(w["states"].double(), w["actions"].double(), w["t"].double())
    free, bal = free.double(), bal.double()
    dt = torch.full((3,), 0.2, dtype=torch.float64)
    with torch.no_grad():
        base, got = free(h, dt), bal(h, dt)
    names, acts = list(free.config.states), list(free.config.actions)
    a, last = h.actions[:, -1], h.states[:, -1]
    inflow = sum(a[:, acts.index(c)] for c in ("Fs", "Fw", "Fpaa")) + base[:, names.index("Fa")] + base[:, names.index("Fb")]
    want = base.clone()
    want[:, names.index("V")] += 0.2 * (inflow - a[:, acts.index("discharge")])
    for c in BALANCES["diluted"]:
        want[:, names.index(c)] -= 0.2 * last[:, names.index(c)] * inflow / last[:, names.index("V")]
    want = torch.maximum(want, bal.lower.double())
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-9)
    assert (got[:, names.index("V")] - base[:, names.index("V")]).abs().min() > 1.0       # litres: not a no-op
    # the sugar feed enters the volume one for one (beside the loops' predicted acid and base flows)
    def grad(m, channels):
        fs = h.actions.clone().requires_grad_(True)
        out = m(History(h.states, fs, h.t), dt)[:, [names.index(c) for c in channels]].sum()
        return torch.autograd.grad(out, fs)[0][:, -1, acts.index("Fs")]

    loops = grad(free, ["Fa", "Fb"])
    assert torch.allclose(grad(bal, ["V"]) - grad(free, ["V"]), 0.2 * (1.0 + loops), atol=1e-9)
    with pytest.raises(ModelError, match="balances must be 0 or 1"):
        variant(2)
    with pytest.raises(ModelError, match="needs the channels V"):
        FAMILIES[family](ModelConfig(family=family, hyper={"balances": 1},
                                     states=tuple(c for c in model.config.states if c != "V")))


def test_known_parameters_are_constant_inputs_read_from_the_batch_table(data):
    import pendata
    from operators.base import MODEL_INPUTS
    from operators.data import PARAMETERS
    from operators.evaluate import full_rollouts

    acts = (*MODEL_INPUTS, *PARAMETERS)
    tr = load_trajectories(data, "test", actions=acts)
    plain = load_trajectories(data, "test")
    meta = pendata.arrays(data, split="test", channels=["Fs"]).batches
    np.testing.assert_array_equal(tr.actions[:, :, :len(MODEL_INPUTS)], plain.actions)
    for j, c in enumerate(PARAMETERS):
        col = tr.actions[:, :, len(MODEL_INPUTS) + j]
        np.testing.assert_allclose(col, np.asarray(meta[c], dtype=np.float32)[:, None].repeat(col.shape[1], 1))
    assert np.ptp(np.asarray(meta["ic_mup"])) > 0          # they differ between batches
    cfg = _small("mlp", known_parameters=1)                  # KEY=1 from a command line reads as true
    assert cfg.known_parameters is True
    model, _ = train(data, cfg, log=lambda s: None)
    assert tuple(model.config.actions) == acts
    with torch.no_grad():
        pred = full_rollouts(model, tr)
    assert pred.shape == tr.states.shape and np.isfinite(pred).all()
    with pytest.raises(ModelError, match="known_parameters"):
        TrainConfig(known_parameters="yes")


def test_a_checkpoint_from_before_a_training_field_existed_still_matches_its_config():
    from operators.train import same_training

    cfg = TrainConfig(seed=3)
    old = json.loads(json.dumps(dataclasses.asdict(cfg)))
    del old["known_parameters"]                              # written before the field existed
    assert same_training(old, cfg)
    assert not same_training(old, dataclasses.replace(cfg, known_parameters=True))
    assert not same_training({**old, "seed": 4}, cfg)


@pytest.mark.parametrize("family", FAMS)
def test_a_model_without_the_clock_reads_no_culture_time(data, trained, family):
    from operators.ensemble import Ensemble

    model, _ = train(data, _small(family, hyper=(("clock", 0),)), log=lambda s: None)
    assert model.hyper["clock"] == 0 and trained[family][0].hyper["clock"] == 1
    h = _history(model)
    later = History(h.states, h.actions, h.t + 50.0)
    dt = torch.full((3,), 0.2)
    with torch.no_grad():
        assert not model.encode(later)[..., -2].any()                         # the culture-time channel
        torch.testing.assert_close(trained[family][0].encode(later)[..., -2], later.t / 230.0)
        torch.testing.assert_close(model(h, dt), model(later, dt), rtol=5e-3, atol=1e-3)  # float32 dt only
        ens = Ensemble.from_members([model, model])              # the members' batched path reads it too
        torch.testing.assert_close(ens(later, dt), model(later, dt), rtol=1e-4, atol=1e-4)
    with pytest.raises(ModelError, match="clock"):
        train(data, _small(family, hyper=(("clock", 2),)), log=lambda s: None)


@pytest.mark.parametrize("family", FAMS)
def test_action_rates_add_each_points_action_change_as_inputs(data, trained, family):
    """``action_rates``: after the actions, their change from the point before in units of their spread (zero at
    the first point); a model without it reads the levels only (its inputs as before); the members' batched path
    of an ensemble reads them alike; a bad value is one ModelError."""
    from operators.base import n_inputs
    from operators.ensemble import Ensemble

    model, _ = train(data, _small(family, hyper=(("action_rates", 1),)), log=lambda s: None)
    plain = trained[family][0]
    assert model.hyper["action_rates"] == 1 and plain.hyper["action_rates"] == 0
    s, a = model.n_states, len(model.config.actions)
    assert n_inputs(model.config) == n_inputs(plain.config) + a == 2 * s + 2 * a + 2
    h = _history(model)
    with torch.no_grad():
        z, zp = model.encode(h), plain.encode(h)
        za = (h.actions - model.action_mean) / model.action_std
        torch.testing.assert_close(z[..., 2 * s + a:2 * s + 2 * a], torch.diff(za, dim=1, prepend=za[:, :1]))
        assert not z[:, 0, 2 * s + a:2 * s + 2 * a].any()
        torch.testing.assert_close(z[..., -2:], zp[..., -2:])                      # the time features follow
        moved = History(h.states, h.actions.clone(), h.t)
        moved.actions[:, -1] *= 1.1                                                # a step at the last point
        dz = model.encode(moved) - z
        assert dz[:, -1, 2 * s + a:2 * s + 2 * a].abs().sum() > 0 and not dz[:, :-1].any()
        dt = torch.full((3,), 0.2)
        ens = Ensemble.from_members([model, model])
        torch.testing.assert_close(ens(h, dt), model(h, dt), rtol=1e-4, atol=1e-4)
    for bad in (2, True):
        with pytest.raises(ModelError, match="action_rates"):
            train(data, _small(family, hyper=(("action_rates", bad),)), log=lambda s: None)


def test_pretrain_steps_train_one_step_predictions_before_the_epochs(data, trained):
    """``TrainConfig.pretrain_steps``: that many one-step optimizer steps before the epochs, recorded with their
    loss at the start and the end (which falls); a model from other weights than without it; refused below 0."""
    model, rec = train(data, _small("fno", pretrain_steps=60), log=lambda s: None)
    pre = rec["pretrain"]
    assert pre["steps"] == 60 and pre["last_loss"] < pre["first_loss"] and pre["seconds"] > 0
    assert model.config.training["pretrain_steps"] == 60 and "pretrain" not in trained["fno"][1]
    plain = trained["fno"][0]
    assert any(not torch.equal(x, y) for x, y in zip(model.state_dict().values(), plain.state_dict().values()))
    with pytest.raises(ModelError, match="pretrain_steps must be"):
        TrainConfig(pretrain_steps=-1)


def test_onestep_windows_add_a_one_step_loss_to_every_epoch_step(data, trained):
    """``TrainConfig.onestep_windows``: every epoch step also fits that many one-step windows; the epochs record
    their loss (falling from the first epoch), the rollout loss stays recorded on its own; other weights than
    without it; refused below 0."""
    model, rec = train(data, dataclasses.replace(_small("fno", onestep_windows=256, patience=5), epochs=3), log=lambda s: None)
    hist = rec["history"]
    assert len(hist) == 3 and all(np.isfinite(h["onestep_loss"]) and h["onestep_loss"] > 0 for h in hist)
    assert hist[-1]["onestep_loss"] < hist[0]["onestep_loss"]
    assert "onestep_loss" not in trained["fno"][1]["history"][0]
    assert model.config.training["onestep_windows"] == 256
    plain = trained["fno"][0]
    assert any(not torch.equal(x, y) for x, y in zip(model.state_dict().values(), plain.state_dict().values()))
    with pytest.raises(ModelError, match="onestep_windows must be"):
        TrainConfig(onestep_windows=-1)


@pytest.mark.parametrize("family", FAMS)
def test_a_warped_sugar_is_read_predicted_and_scored_as_asinh_and_its_dilution_follows_the_chain_rule(data, family):
    """``sugar_scale``: S in the model's units is asinh(S / c); the training statistics are of it; with the
    network's rate zero and the balances on, one step dilutes S by the physical balance to first order in dt;
    the members' batched path of an ensemble reads it alike; a bad scale is one ModelError."""
    from operators.base import warp_array
    from operators.ensemble import Ensemble

    c = 5e-4
    model, _ = train(data, _small(family, hyper=(("sugar_scale", c), ("balances", 1))), log=lambda s: None)
    names = list(model.config.states)
    i = names.index("S")
    tr = load_trajectories(data, "train")
    np.testing.assert_allclose(model.config.stats["state_mean"][i], np.arcsinh(tr.states[..., i] / c).mean(),
                               rtol=1e-6)
    x = torch.tensor(tr.states[:2, ::97]).double()
    torch.testing.assert_close(model.unwarp(model.warp(x)), x)
    np.testing.assert_allclose(warp_array(x.numpy(), i, c)[..., i], np.arcsinh(x[..., i].numpy() / c))
    # the network's rate and the skip path zero: what is left is the balances, in the warped units for S
    zero = FAMILIES[family](model.config).double().eval()
    zero.core = lambda z, dt: torch.zeros(z.shape[0], len(names), dtype=z.dtype)
    n = model.config.n_history
    te = load_trajectories(data, "test")
    w = windows(te, n, np.array([300, 600, 900]), np.array([0, 1, 0]), 1)
    h = History(w["states"].double(), w["actions"].double(), w["t"].double())
    acts = list(model.config.actions)
    a, last = h.actions[:, -1], h.states[:, -1]
    for dt_h in (0.2, 0.02):
        dt = torch.full((3,), dt_h, dtype=torch.float64)
        with torch.no_grad():
            got = zero(h, dt)
        inflow = (sum(a[:, acts.index(f)] for f in ("Fs", "Fw", "Fpaa")) + got[:, names.index("Fa")]
                  + got[:, names.index("Fb")])
        want = last[:, i] * (1 - dt_h * inflow / last[:, names.index("V")])
        err = ((got[:, i] - want) / (last[:, i] - want)).abs().max()       # relative to the dilution itself
        assert err < (0.02 if dt_h == 0.2 else 0.002), (dt_h, err)
    h32 = History(h.states.float(), h.actions.float(), h.t.float())
    with torch.no_grad():
        ens = Ensemble.from_members([model, model])
        torch.testing.assert_close(ens(h32, torch.full((3,), 0.2)), model(h32, torch.full((3,), 0.2)),
                                   rtol=1e-4, atol=1e-6)
    for bad, msg in ((-1.0, "sugar_scale must be"), ("x", "sugar_scale must be")):
        with pytest.raises(ModelError, match=msg):
            FAMILIES[family](dataclasses.replace(model.config, hyper={**model.config.hyper, "sugar_scale": bad}))
    with pytest.raises(ModelError, match="needs the state S"):
        FAMILIES[family](ModelConfig(family=family, hyper={"sugar_scale": c},
                                     states=tuple(s for s in names if s != "S")))
