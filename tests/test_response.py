"""The response to every input and the action gradient: the plant as its own model is exact."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from operators.base import ModelError
from operators.ensemble import Ensemble
from operators.response import (
    MechanisticModel,
    ModelResponder,
    PlantModel,
    ResponseConfig,
    gradient_check,
    held_out_plans,
    model_gradients,
    moved_table,
    plant_gradients,
    plant_runs,
    response,
)
from operators.train import TrainConfig, train
from pendata.env import deviation_inputs
from pendata.generate import GenerateConfig, generate
from pendata.sim import control as ctl
from pendata.sim import model as mdl
from pendata.sim.engine import RECORD
from pendata.sim.recipes import BOUNDS

CFG = ResponseConfig(inputs=("Fs", "Fg", "discharge"), switch_h=(8.0, 120.0), horizons_h=(10.0, None))


@pytest.fixture(scope="module")
def runs():
    return plant_runs(held_out_plans([301, 302], ("recipe", "operator")), CFG)


SMALL = TrainConfig(family="mlp", epochs=1, samples_per_epoch=256, val_samples=128, rollout_steps=2, batch_size=128,
                    threads=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return generate(GenerateConfig(batches=10, split=(0.6, 0.2, 0.2)), tmp_path_factory.mktemp("resp")).path


@pytest.fixture(scope="module")
def model(data):
    return train(data, SMALL, log=lambda s: None)[0]


def test_the_plant_as_its_own_model_agrees_on_every_sign_with_ratio_one(runs):
    rec = response(PlantModel(runs), runs)
    cells = rec["cells"]
    assert len(cells) == 3 * 2 * 2 * 2                        # inputs x factors x switches x horizons
    moving = [c for c in cells if c["plant_batches_nonzero"] > 0]
    assert len(moving) >= 8                                  # the measure has changes to agree with
    for c in moving:
        assert c["sign_agreement"] == 1.0
        assert c["ratio_q25"] == pytest.approx(1.0, abs=1e-9) and c["ratio_q75"] == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(c["pred_kg"], c["true_kg"], rtol=1e-9, atol=1e-9)
        assert c["pass"]
    # more sugar from 8 h gives more penicillin by the end of the batch, on every batch
    fs = next(c for c in cells if (c["input"], c["factor"], c["switch_h"], c["horizon_h"]) == ("Fs", 1.1, 8.0, None))
    assert min(fs["true_kg"]) > 0 and fs["plant_mean_kg"] > 25


def test_a_moved_table_scales_one_input_from_the_switch_within_its_bounds():
    base = np.tile(np.array([100.0, 30.0, 199.0, 1.0, 0.0, 5.0, 1.0]), (20, 1))
    out = moved_table(base, "Fg", 1.1, 7)
    j = ctl.MANIPULATED.index("Fg")
    assert np.array_equal(out[:7], base[:7]) and np.all(out[7:, j] == BOUNDS["Fg"][1])
    others = [i for i in range(7) if i != j]
    assert np.array_equal(out[:, others], base[:, others])
    assert np.array_equal(moved_table(base, "discharge", 0.9, 0), base)   # zero stays zero


def test_a_model_response_record_is_the_mean_of_its_predictions(runs, model):
    rec = response(ModelResponder(model, runs), runs)
    assert rec["model"] == "mlp" and rec["seeds"] == [301, 302, 301, 302]
    for c in rec["cells"]:
        assert len(c["pred_kg"]) == len(c["true_kg"]) == 4
        assert c["model_mean_kg"] == pytest.approx(np.mean(c["pred_kg"]))
        assert c["plant_mean_kg"] == pytest.approx(np.mean(c["true_kg"]))
        assert c["members"] == 1 and c["member_spread_kg"] == 0.0
    # the plant's changes are the same whichever model is scored
    plant = response(PlantModel(runs), runs)
    assert [c["true_kg"] for c in plant["cells"]] == [c["true_kg"] for c in rec["cells"]]


def test_an_ensembles_response_has_its_members_spread(runs, model, data):
    other = train(data, dataclasses.replace(SMALL, seed=1), log=lambda s: None)[0]
    ens = Ensemble.from_members([model, other])
    rec = response(ModelResponder(ens, runs), runs)
    c = rec["cells"][-1]
    members = np.array(c["member_pred_kg"])
    assert members.shape == (2, 4) and c["members"] == 2
    np.testing.assert_allclose(c["pred_kg"], members.mean(axis=0), rtol=1e-6, atol=1e-6)
    assert c["member_spread_kg"] == pytest.approx(members.mean(axis=1).std(ddof=1), rel=1e-6)


def test_the_plants_finite_differences_are_reproducible_and_zero_where_an_input_is(model):
    plans = held_out_plans([301], ("recipe",))
    g1 = plant_gradients(plans, (120.0,), 3, eps=0.1)
    g2 = plant_gradients(plans, (120.0,), 3, eps=0.2)
    a, b = g1["grads"][120.0][0], g2["grads"][120.0][0]
    assert a.shape == (3, 6)
    assert np.dot(a.ravel(), b.ravel()) / np.linalg.norm(a) / np.linalg.norm(b) > 0.99
    # the recipe's discharge is zero from 120 to 130 h: a relative change of it changes nothing
    assert np.all(a[:, ctl.MANIPULATED.index("discharge")] == 0)
    assert a[:, ctl.MANIPULATED.index("Fs")].sum() > 0          # more sugar, more penicillin in the broth


def test_the_models_gradient_is_its_rollouts_derivative(model):
    plans = held_out_plans([301], ("recipe",))
    plant = plant_gradients(plans, (120.0,), 3, eps=0.1)
    g = model_gradients(model, plant, 120.0, 3)
    assert g.shape == (1, 3, 6) and np.isfinite(g).all()
    # central finite differences of the model's own predicted gain, in double precision
    from operators.base import History
    from operators.response import _window
    from operators.surrogate import step_yield_kg

    m = model.double()
    cfg, dt = m.config, plant["dt_h"]
    k0 = int(round(120.0 / dt))
    s, a, t = _window(plant["rows"], k0, cfg.n_history, cfg.states, cfg.actions)
    h = History(torch.tensor(s), torch.tensor(a), torch.tensor(t * dt))
    base = torch.tensor(plant["tables"][:, k0:k0 + 3])
    iv, ip, idis = cfg.states.index("V"), cfg.states.index("P"), cfg.actions.index("discharge")

    def gain(act):
        u = deviation_inputs(base, act)
        pred = m.rollout(h, u, torch.full(u.shape[:2], dt, dtype=torch.float64))
        prev = torch.cat([h.states[:, -1:], pred[:, :-1]], dim=1)
        return float(step_yield_kg(prev[..., iv], prev[..., ip], pred[..., iv], pred[..., ip], u[..., idis], dt).sum())

    with torch.no_grad():
        for k, j in ((0, 0), (2, 1), (1, 2)):
            e = torch.zeros(1, 3, 6, dtype=torch.float64)
            e[0, k, j] = 1e-3
            fd = (gain(e) - gain(-e)) / 2e-3
            assert fd == pytest.approx(g[0, k, j], rel=2e-2, abs=1e-4)
    model.float()


def test_gradient_check_records_cosines_and_ratios(model):
    plans = held_out_plans([301, 302], ("recipe",))
    out = gradient_check({"mlp": model}, plans, switch_h=(120.0,), horizons=(2,), eps=0.1)
    (cell,) = out["cells"]
    m = cell["models"]["mlp"]
    assert len(m["cosine"]) == 2 and all(-1 <= c <= 1 for c in m["cosine"])
    assert all(r > 0 for r in m["magnitude_ratio"]) and cell["plant_repro_cosine_median"] > 0.99


def test_excite_batches_step_every_agent_input_within_ten_percent_of_the_recipe():
    from pendata.sim.recipes import Recipe
    from pendata.strategies import EXCITE_INPUTS, MIXES, assign, plan_batches

    plans = plan_batches([11, 12], ["excite", "excite"], 0)
    base = Recipe().table(0.2, 1150)
    tabs = [p.inputs(0.2, 1150) for p in plans]
    assert not np.array_equal(tabs[0], tabs[1])                              # seeded per batch
    assert np.array_equal(tabs[0], plan_batches([11], ["excite"], 0)[0].inputs(0.2, 1150))
    for tab in tabs:
        for name in EXCITE_INPUTS:
            j = ctl.MANIPULATED.index(name)
            on = base[:, j] > 0
            ratio = tab[on, j] / base[on, j]
            assert ratio.min() >= 0.9 - 1e-12 and ratio.max() <= 1.1 + 1e-12
            assert len(np.unique(np.round(ratio, 9))) >= 5                   # several steps over the batch
            assert np.all(tab[~on, j] == 0)
        assert np.array_equal(tab[:, ctl.MANIPULATED.index("Fpaa")], base[:, ctl.MANIPULATED.index("Fpaa")])
    counts = {s: assign(100, "mix-excite").count(s) for s in MIXES["mix-excite"]}
    assert counts == {"recipe": 15, "operator": 15, "apc": 15, "fault": 5, "excite": 50}
    assert assign(10, "mix") == ["recipe"] * 3 + ["operator"] * 3 + ["apc"] * 3 + ["fault"]


def test_the_acceptance_table_sets_the_mpc_target_against_what_a_model_can_know(tmp_path, monkeypatch):
    """scripts/response.py quotes the mechanistic MPC at each level of knowledge (results/control-bounds-v1)."""
    import json
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    seeds = list(range(101, 111))
    path = tmp_path / "results.json"
    monkeypatch.setattr(script, "BOUNDS_RESULTS", (path,))
    assert script.bounds_text() == ""                                    # not run: nothing said
    rows = [{"policy": "recipe", "seeds": seeds},
            *({"policy": p, "seeds": seeds, "versus_recipe": {"gain_kg": g}}
              for p, g in (("mpc", 200.0), ("mpc-floor", 180.0), ("mpc-nominal", 150.0)))]
    path.write_text(json.dumps(rows))
    monkeypatch.setattr(script, "REPO", tmp_path.parent)
    text = script.bounds_text()
    assert "+200.0 kg" in text and "+180.0 kg" in text and "+150.0 kg" in text
    assert "(+150.0 kg) is within" in text
    rows[2]["versus_recipe"]["gain_kg"] = 140.0                            # below 75 % of the perfect model's
    path.write_text(json.dumps(rows))
    assert "(+150.0 kg) is above" in script.bounds_text()
    assert "measurements alone" not in script.bounds_text()
    rows.append({"policy": "mpc-estimated", "seeds": seeds, "versus_recipe": {"gain_kg": 139.0}})
    path.write_text(json.dumps(rows))
    assert "the same equations gain +139.0 kg: the target is above" in script.bounds_text()
    rows.append({"policy": "mpc-estimated-state", "seeds": seeds, "versus_recipe": {"gain_kg": 160.0}})
    path.write_text(json.dumps(rows))
    assert "(`mpc-estimated-state`) they gain +160.0 kg, which meets the target." in script.bounds_text()
    rows.append({"policy": "mpc-estimated-state-from-8h", "seeds": seeds, "versus_recipe": {"gain_kg": 149.0}})
    path.write_text(json.dumps(rows))
    assert "waits for its window, +149.0 kg, which falls short of it." in script.bounds_text()
    path.write_text(json.dumps([{**r, "seeds": [1]} for r in rows]))        # other seeds: not this target
    assert script.bounds_text() == ""


def test_the_equations_knowing_less_of_the_batch_start_from_the_plants_state(runs):
    """MechanisticModel: the plant's own run up to the switch, then nominal parameters or fresh futures."""
    k0 = runs.switch_step(8.0)
    tables = np.stack([runs.base_tables, runs.table(0)])
    plant = PlantModel(runs).gains(tables, k0, 50)
    nominal = MechanisticModel(runs, "nominal").gains(tables, k0, 50)
    floor = MechanisticModel(runs, "floor", draws=3).gains(tables, k0, 50)
    assert plant.shape == nominal.shape == floor.shape == (1, 2, len(runs.plans), 50)
    # the first step after the switch starts from the same state: the floor, with the batch's parameters and
    # disturbances that change slowly, is close to the plant there, closer than the nominal equations
    np.testing.assert_allclose(floor[..., 0], plant[..., 0], rtol=0.05)
    assert np.abs(nominal[..., 0] - plant[..., 0]).mean() > np.abs(floor[..., 0] - plant[..., 0]).mean()
    again = MechanisticModel(runs, "floor", draws=3).gains(tables, k0, 50)
    np.testing.assert_array_equal(floor, again)                 # seeded futures
    rec = response(MechanisticModel(runs, "nominal"), runs)
    fs = next(c for c in rec["cells"] if (c["input"], c["factor"], c["switch_h"], c["horizon_h"]) == ("Fs", 1.1, 8.0, None))
    # more sugar pays on average as the plant says, though not on every batch: its sign depends on the batch
    assert rec["model"] == "equations (nominal)" and fs["model_mean_kg"] > 0 and fs["sign_agreement"] >= 0.5
    # from the measurements alone: the filter's state at the switch (120 h, where penicillin is made), near the
    # plant's but not on it; the 10 h that follow under the batch's own inputs within 20 % of the plant's gain
    k1 = runs.switch_step(120.0)
    est_model = MechanisticModel(runs, "estimated")
    est = est_model.gains(tables, k1, 50)
    assert est.shape == plant.shape and np.isfinite(est).all()
    y, base = est_model.estimates(k1)
    true_p = runs.base_rows[:, k1, RECORD.index("P")]
    assert y.shape[0] == base.shape[0] == len(runs.plans) and not np.array_equal(y[:, mdl.P], true_p)
    np.testing.assert_allclose(y[:, mdl.P], true_p, rtol=0.15)
    np.testing.assert_allclose(est[0, 0].sum(-1), PlantModel(runs).gains(tables, k1, 50)[0, 0].sum(-1), rtol=0.2)
    with pytest.raises(ValueError, match="knowledge"):
        MechanisticModel(runs, "oracle")


def test_a_response_pair_is_one_batch_run_twice_with_one_input_moved_from_its_switch():
    """operators.pairs: each moved run is its base batch (same seed, same disturbances) up to the switch, its
    moved input factor x the base's from the switch on, and the pair windows start together at or after it."""
    from operators.base import MODEL_INPUTS, STATES
    from operators.pairs import MOVE_RANGE, pair_scale, pair_windows, simulate_pairs

    n_hist, steps = 40, 4
    p = simulate_pairs(3, 4, n_hist, steps, seed=0, plant="env")
    again = simulate_pairs(3, 4, n_hist, steps, seed=0, plant="env")
    assert np.array_equal(p.moved.states, again.moved.states) and p.inputs == again.inputs
    other = simulate_pairs(3, 4, n_hist, steps, seed=0, plant="env", part=1)
    assert not set(other.base.batch_ids.tolist()) & set(p.base.batch_ids.tolist())
    assert p.moved.n_batches == 12 and np.array_equal(p.of, np.repeat(np.arange(3), 4))
    assert np.all((np.abs(p.factors - 1) >= MOVE_RANGE[0] - 1e-12) & (np.abs(p.factors - 1) <= MOVE_RANGE[1]))
    for m in range(12):
        b, k0, j = p.of[m], p.switch[m], MODEL_INPUTS.index(p.inputs[m])
        base, moved = p.base, p.moved
        assert moved.batch_ids[m] == base.batch_ids[b]
        # states identical through the switch (the same seed's disturbances), the move's inputs after it
        assert np.array_equal(moved.states[m, :k0 + 1], base.states[b, :k0 + 1])
        # the other agent inputs as the base's (Fpaa, last, is the PAA loop's: it reacts to the move)
        others = [i for i in range(6) if i != j]
        assert np.array_equal(moved.actions[m, k0:-1, others], base.actions[b, k0:-1, others])
        lo, hi = BOUNDS[p.inputs[m]]
        want = np.clip(base.actions[b, k0:-1, j].astype(np.float64) * p.factors[m], lo, hi)
        assert np.allclose(moved.actions[m, k0:-1, j], want, rtol=1e-6, atol=1e-6)
        assert np.array_equal(moved.actions[m, :k0], base.actions[b, :k0])
    v = STATES.index("V")
    fs = [m for m in range(12) if p.inputs[m] == "Fs"]
    assert all(abs(p.moved.states[m, -1, v] - p.base.states[p.of[m], -1, v]) > 1.0 for m in fs)
    rng = np.random.default_rng(0)
    wb, wm = pair_windows(p, n_hist, steps, np.arange(12), rng)
    assert torch.equal(wb["t"], wm["t"])
    assert bool((wb["t"][:, -1] >= torch.from_numpy(p.switch * p.base.dt_h).float() - 1e-4).all())
    # at the switch itself: one history, two futures
    wb, wm = pair_windows(p, n_hist, steps, np.arange(12), rng, start_after=0)
    assert torch.equal(wb["states"], wm["states"]) and torch.allclose(wb["t"][:, -1],
                                                                      torch.from_numpy(p.switch * p.base.dt_h).float())
    moved_at = [m for m in range(12) if p.factors[m] * p.base.actions[p.of[m], p.switch[m],
                                                                     MODEL_INPUTS.index(p.inputs[m])] != 0]
    assert all(not torch.equal(wb["future_actions"][m], wm["future_actions"][m]) for m in moved_at)
    scale, yscale = pair_scale(p, n_hist, steps, torch.full((len(STATES),), 1e-3), samples=64)
    assert scale.shape == (steps, len(STATES)) and bool((scale >= 1e-3 - 1e-9).all())
    assert yscale.shape == (steps,) and bool((yscale >= 1e-3 - 1e-9).all())
    # per switch-time bin: each bin's spread is the one over its own pairs; a window takes its bin's
    from operators.pairs import scales_at, switch_bins

    n_rows = p.base.t.shape[1]
    bs, bys = pair_scale(p, n_hist, steps, torch.full((len(STATES),), 1e-3), samples=64, bins=3)
    assert bs.shape == (3, steps, len(STATES)) and bys.shape == (3, steps)
    which = switch_bins(p.switch, n_rows, 3)
    assert set(which.tolist()) <= {0, 1, 2} and switch_bins(np.array([0, n_rows - 1]), n_rows, 3).tolist() == [0, 2]
    ws, wys = scales_at(bs, bys, p.switch, n_rows)
    assert ws.shape == (12, steps, len(STATES)) and all(torch.equal(ws[m], bs[which[m]]) for m in range(12))
    assert all(torch.equal(wys[m], bys[which[m]]) for m in range(12))
    assert scales_at(scale, yscale, p.switch, n_rows) == (scale, yscale)        # one spread: as it is
    one = pair_scale(p, n_hist, steps, torch.full((len(STATES),), 1e-3), samples=64, bins=1)
    assert torch.allclose(one[0][0], scale) and torch.allclose(one[1][0], yscale)
    with pytest.raises(ModelError, match="pair_time_bins must be"):
        TrainConfig(family="mlp", pair_time_bins=-1)
    # the penicillin gained along the plant's own states is the engine's yield bookkeeping
    from operators.pairs import gained_kg
    from operators.surrogate import step_yield_kg

    w = wb
    g = gained_kg(w["targets"], w)
    st, fa, dts = w["targets"], w["future_actions"], w["dts"]
    v, pp = STATES.index("V"), STATES.index("P")
    first = step_yield_kg(w["states"][:, -1, v], w["states"][:, -1, pp], st[:, 0, v], st[:, 0, pp],
                          fa[:, 0, MODEL_INPUTS.index("discharge")], dts[:, 0])
    assert torch.allclose(g[:, 0], first) and g.shape == (12, steps)


def test_a_pulse_pair_moves_its_input_for_its_steps_only_and_its_windows_start_at_the_move():
    """simulate_pairs(pulse=n): the moved input is factor x the base's on the n steps from the switch and the
    base's before and after; the windows read one history and two futures that differ from the first step."""
    from operators.base import MODEL_INPUTS
    from operators.pairs import pair_windows, simulate_pairs

    n_hist, steps, pulse = 40, 4, 2
    p = simulate_pairs(3, 4, n_hist, steps, seed=0, plant="env", pulse=pulse)
    assert p.pulse == pulse
    for m in range(12):
        b, k0, j = p.of[m], p.switch[m], MODEL_INPUTS.index(p.inputs[m])
        base, moved = p.base.actions[p.of[m]], p.moved.actions[m]
        lo, hi = BOUNDS[p.inputs[m]]
        want = np.clip(base[k0:k0 + pulse, j].astype(np.float64) * p.factors[m], lo, hi)
        assert np.allclose(moved[k0:k0 + pulse, j], want, rtol=1e-6, atol=1e-6)
        assert np.array_equal(moved[k0 + pulse:-1, j], base[k0 + pulse:-1, j])
        assert np.array_equal(moved[:k0, j], base[:k0, j])
        assert np.array_equal(p.moved.states[m, :k0 + 1], p.base.states[b, :k0 + 1])
    wb, wm = pair_windows(p, n_hist, steps, np.arange(12), np.random.default_rng(0))    # no start_after
    assert torch.equal(wb["states"], wm["states"])
    assert torch.allclose(wb["t"][:, -1], torch.from_numpy(p.switch * p.base.dt_h).float())
    for bad in (-1, 1.5, True):
        with pytest.raises(ModelError, match="pulse must be"):
            simulate_pairs(1, 1, n_hist, steps, pulse=bad)
        with pytest.raises(ModelError, match="pair_pulse must be"):
            TrainConfig(family="mlp", pair_pulse=bad)


def test_pair_events_are_the_moved_runs_whose_plant_difference_passes_the_limit():
    """pair_events: a moved run is an event where its plant difference over the window at the switch passes
    ``limit`` spreads in some state or in the penicillin gained; a run made to jump in one channel becomes one."""
    from operators.base import STATES
    from operators.pairs import pair_events, pair_scale, pair_windows, simulate_pairs

    n_hist, steps = 40, 4
    p = simulate_pairs(3, 4, n_hist, steps, seed=0, plant="env", pulse=1)
    scale, yscale = pair_scale(p, n_hist, steps, torch.full((len(STATES),), 1e-3), samples=64)
    wb, wm = pair_windows(p, n_hist, steps, np.arange(12), np.random.default_rng(0))
    d = ((wm["targets"] - wb["targets"]) / scale).abs().amax((1, 2))
    assert not pair_events(p, n_hist, steps, scale, yscale, float(d.max()) + 1).any()
    ev = pair_events(p, n_hist, steps, scale, yscale, float(d.median()))
    assert ev[(d > d.median()).numpy()].all() and 0 < ev.sum() < 12
    quiet = int(np.argmin(d.numpy()))
    j, k = STATES.index("Fa"), p.switch[quiet] + 2                  # the acid flow jumps 2 steps after the move
    p.moved.states[quiet, k, j] += 30 * float(scale[1, j])
    assert pair_events(p, n_hist, steps, scale, yscale, 25.0)[quiet]
    p.moved.states[quiet, k, j] -= 30 * float(scale[1, j])
    assert not pair_events(p, n_hist, steps, scale, yscale, 25.0)[quiet]


def test_training_on_response_pairs_learns_the_pairs_differences(tmp_path):
    """TrainConfig(response_pairs=N): the pairs come from the dataset's plant, their loss is recorded on
    training and validation pairs, weighting it in makes the model's predicted differences closer to the
    plant's on the validation pairs (same seed, same pairs), and bad values are refused."""
    from operators.base import ModelError

    ds = generate(GenerateConfig(batches=10, split=(0.6, 0.2, 0.2), plant="env"), tmp_path).path
    recs = {}
    for w in (0.0, 20.0):
        cfg = TrainConfig(family="mlp", epochs=3, samples_per_epoch=512, val_samples=256, rollout_steps=4,
                          batch_size=128, threads=1, response_pairs=8, pair_moves=2, pair_weight=w,
                          pair_yield_weight=1.0)
        lines = []
        model, recs[w] = train(ds, cfg, log=lines.append)
        assert any("16 + 4 response pairs on 8 + 2 base batches" in s for s in lines)
        assert all("pair_loss" in e and "val_pair_loss" in e for e in recs[w]["history"])
        assert model.config.training["response_pairs"] == 8
    assert recs[20.0]["history"][-1]["val_pair_loss"] < 0.97 * recs[0.0]["history"][-1]["val_pair_loss"]
    assert "pair_events" not in recs[20.0] and recs[20.0]["best_epoch"] in (1, 2, 3)
    # an event limit no pair passes trains the same model; a tight one leaves some pairs out and says how many
    base = dict(family="mlp", epochs=1, samples_per_epoch=256, val_samples=256, rollout_steps=4, batch_size=128,
                threads=1, response_pairs=8, pair_moves=2, pair_weight=20.0, pair_yield_weight=1.0, pair_pulse=1)
    runs = {lim: train(ds, TrainConfig(**base, pair_event_limit=lim), log=lambda s: None) for lim in (0.0, 1e9, 2.0)}
    same = [torch.equal(a, b) for a, b in zip(runs[0.0][0].state_dict().values(), runs[1e9][0].state_dict().values())]
    assert all(same) and runs[1e9][1]["pair_events"] == [0, 0]
    n_train, n_val = runs[2.0][1]["pair_events"]
    assert 0 < n_train < 16 and 0 <= n_val < 4
    assert runs[2.0][1]["history"][0]["val_pair_loss"] != runs[0.0][1]["history"][0]["val_pair_loss"]
    # switch-time bins change the pairs' units, and so the model; one bin is the one spread within rounding
    binned = {n: train(ds, TrainConfig(**base, pair_time_bins=n), log=lambda s: None) for n in (1, 4)}
    assert binned[1][1]["history"][0]["val_pair_loss"] == pytest.approx(runs[0.0][1]["history"][0]["val_pair_loss"],
                                                                          rel=1e-4)
    assert binned[4][1]["history"][0]["val_pair_loss"] != runs[0.0][1]["history"][0]["val_pair_loss"]
    assert binned[4][0].config.training["pair_time_bins"] == 4
    for bad, msg in (({"response_pairs": -1}, "response_pairs"), ({"pair_moves": 0}, "pair_moves"),
                     ({"pair_weight": float("nan")}, "pair_weight"), ({"pair_yield_weight": -1}, "pair_yield"),
                     ({"pair_event_limit": -1.0}, "pair_event_limit"),
                     ({"response_pairs": 4, "known_parameters": True}, "known_parameters")):
        with pytest.raises(ModelError, match=msg):
            TrainConfig(family="mlp", **bad)


def test_held_move_pairs_and_a_start_from_a_checkpoints_weights(tmp_path):
    """TrainConfig.hold_steps: a second pair set whose moves are held, over hold_steps-step windows, its loss
    recorded beside the pulses'; TrainConfig.init: the weights start from the checkpoint (of an ensemble, the
    member of the same seed), its normalisation kept and its fingerprint recorded; a checkpoint that is not this
    model, or an ensemble without the seed, is refused."""
    from operators.base import ModelError, load
    from operators.ensemble import Ensemble
    from operators.train import weights_fingerprint

    ds = generate(GenerateConfig(batches=10, split=(0.6, 0.2, 0.2), plant="env"), tmp_path).path
    base = dict(family="mlp", epochs=1, samples_per_epoch=256, val_samples=256, rollout_steps=4, batch_size=64,
                threads=1, response_pairs=6, pair_moves=2, pair_weight=5.0, pair_yield_weight=1.0, pair_pulse=1)
    plain, rec = train(ds, TrainConfig(**base), log=lambda s: None)
    assert "hold_loss" not in rec["history"][0] and "init_weights" not in rec
    lines = []
    held, hrec = train(ds, TrainConfig(**base, hold_steps=20), log=lines.append)
    assert any("12 + 4 response pairs on 6 + 2 base batches, 12 + 4 held moves over 20 steps" in s for s in lines)
    e = hrec["history"][0]
    assert e["hold_loss"] > 0 and e["val_hold_loss"] > 0 and e["val_pair_loss"] > 0
    assert not all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), held.state_dict().values()))
    assert "hold_events" not in hrec                # every held move kept by default
    _, trec = train(ds, TrainConfig(**base, hold_steps=20, hold_event_limit=2.0), log=lambda s: None)
    n_train, n_val = trec["hold_events"]
    assert 0 < n_train < 12 and 0 <= n_val <= 4 and "pair_events" not in trec
    # seeds 0 and 1 as an ensemble; a start from it at a vanishing learning rate keeps the same seed's member
    other, _ = train(ds, TrainConfig(**{**base, "seed": 1}), log=lambda s: None)
    Ensemble.from_members([plain, other]).save(tmp_path / "ens")
    plain.save(tmp_path / "single")
    for init, seed, want in ((tmp_path / "single", 0, plain), (tmp_path / "ens", 1, other)):
        m, r = train(ds, TrainConfig(**{**base, "seed": seed}, init=str(init), lr=1e-12, hold_steps=20),
                     log=lambda s: None)
        assert r["init_weights"] == weights_fingerprint(want) and m.config.stats == want.config.stats
        for a, b in zip(m.state_dict().values(), want.state_dict().values()):
            assert torch.allclose(a, b, atol=1e-6)
        assert m.config.training["init"] == str(init) and m.config.training["hold_steps"] == 20
    assert load(tmp_path / "ens").members[1].config.training["seed"] == 1
    with pytest.raises(ModelError, match="no member was trained with seed 7"):
        train(ds, TrainConfig(**{**base, "seed": 7}, init=str(tmp_path / "ens")), log=lambda s: None)
    with pytest.raises(ModelError, match="its hyper is"):
        train(ds, TrainConfig(**base, init=str(tmp_path / "single"), hyper=(("hidden", 16),)), log=lambda s: None)
    with pytest.raises(ModelError, match="init 'no-such-model'"):
        train(ds, TrainConfig(**base, init="no-such-model"), log=lambda s: None)
    for bad, msg in (({"hold_steps": -1}, "hold_steps must be"), ({"hold_steps": 10}, "need response_pairs"),
                     ({"init": 3}, "init must be"), ({"hold_event_limit": -1.0}, "hold_event_limit")):
        with pytest.raises(ModelError, match=msg):
            TrainConfig(family="mlp", **bad)


@pytest.mark.parametrize("argv,msg", [(["--ablation-out", "x"], "--ablation-out goes with --ablation-only"),
                                      (["--ablation", "excite1000env-pairz"], "unknown variant(s) excite1000env-pairz"),
                                      (["--ablation-ensemble", "--ablation-seeds", "0,0"],
                                       "--ablation-ensemble needs a variant with at least two"),
                                      (["--ablation", "excite1000env@x"], "VARIANT@0-4")])
def test_the_response_script_refuses_bad_flags_before_any_work(tmp_path, monkeypatch, capsys, argv, msg):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    monkeypatch.setattr("sys.argv", ["response.py", "--root", str(tmp_path / "root"), *argv])
    with pytest.raises(SystemExit) as exc:
        script.main()
    assert exc.value.code == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "root").exists()


def test_the_ablation_ensemble_is_the_seeds_models_as_one_calibrated_ensemble(tmp_path, monkeypatch):
    """scripts/response.py's ablation_ensemble: the variant's models under the seeds, loaded as one ensemble whose
    prediction is their mean and whose spread is calibrated on the variant's validation batches; cached."""
    from pathlib import Path

    from operators import load
    from operators.base import History

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    small = GenerateConfig(batches=10, split=(0.6, 0.2, 0.2), plant="env")
    monkeypatch.setitem(script.DATA, "tiny", small)
    monkeypatch.setitem(script.NAMES, "tiny", "indpensim-tiny")
    calls = []

    def trained(root, variant, family, seed):
        calls.append(seed)
        folder = root / "models" / f"{variant}-{family}-s{seed}"
        if not (folder / "record.json").exists():
            ds = generate(small, root / "datasets", name="indpensim-tiny").path
            cfg = TrainConfig(family="mlp", epochs=1, samples_per_epoch=256, val_samples=128, rollout_steps=2,
                              batch_size=64, threads=1, seed=seed)
            model, rec = train(ds, cfg, log=lambda s: None)
            model.save(folder)
            (folder / "record.json").write_text('{"train_seconds": 1.5}')
        return folder, 1.5

    monkeypatch.setattr(script, "trained_model", trained)
    folder, secs = script.ablation_ensemble(tmp_path, "tiny", "mlp", [0, 1])
    assert secs == 3.0 and calls == [0, 1]
    ens, members = load(folder), [load(tmp_path / "models" / f"tiny-mlp-s{s}") for s in (0, 1)]
    assert ens.k == 2 and not torch.allclose(ens.spread_scale, torch.ones_like(ens.spread_scale))
    n = members[0].config.n_history
    g = torch.Generator().manual_seed(0)
    hist = History(torch.rand(3, n, members[0].n_states, generator=g) * members[0].state_std + members[0].state_mean,
                   torch.rand(3, n, len(members[0].config.actions), generator=g) * members[0].action_std,
                   torch.arange(n, dtype=torch.float32).repeat(3, 1) * 0.2 + 20.0)
    dt = torch.full((3,), 0.2)
    with torch.no_grad():
        torch.testing.assert_close(ens(hist, dt), (members[0](hist, dt) + members[1](hist, dt)) / 2,
                                   rtol=1e-5, atol=1e-5)
    text = script._model_text(ens)                     # what the held-out README says of a checkpoint
    assert text.startswith("an ensemble of 2 mlp models trained on `pensim/indpensim-tiny-v1`") and "epochs=1" in text
    assert "seed=" not in text and "threads=" not in text and "lr=" not in text
    before = (folder / "model.safetensors").read_bytes()
    assert script.ablation_ensemble(tmp_path, "tiny", "mlp", [0, 1])[0] == folder     # cached: not rebuilt
    assert (folder / "model.safetensors").read_bytes() == before


def test_the_open_loop_criterion_names_what_is_worse_and_the_yield_errors_paired_difference(monkeypatch):
    """scripts/response.py's "no worse than fno-pensim-v1": every channel no worse and the median |yield error| no
    larger; a larger one is quoted with the batches' paired |error| difference."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    def acc(x, p, v, errs):
        return {"rollout_nrmse": {"full": {"X": x, "P": p, "V": v}}, "yield_error_pct": errs,
                "yield_error_pct_median": float(np.median(np.abs(errs)))}

    base = acc(0.06, 0.05, 0.06, [1.0, -2.0, 3.0, -4.0])
    assert script._no_worse(acc(0.05, 0.05, 0.05, [1.0, 2.0, -3.0, 4.0]), base) == "met"    # ties are no worse
    text = script._no_worse(acc(0.05, 0.06, 0.07, [2.0, -3.0, 4.0, -5.0]), base)
    assert text == "not met (worse: P, V, yield; abs. error +1.00 [+1.00, +1.00] pp)"
    text = script._no_worse(acc(0.07, 0.04, 0.05, [1.0, -2.0, 5.0, -6.0]), base)
    assert text.startswith("not met (worse: X, yield; abs. error +1.00 [-0.84, +2.84] pp)")


def test_the_response_scripts_cache_redoes_what_other_code_computed(tmp_path, monkeypatch):
    """scripts/response.py's evaluation cache records the code that computed each result: one computed by other
    code, or cached before the code was recorded, is computed again, unless --keep-stale reads it back."""
    import json
    from pathlib import Path

    from pendata.store import source_fingerprint

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    calls = []

    def compute():
        calls.append(1)
        return {"x": len(calls)}
    ask = lambda: script._cached(tmp_path, "k", {"a": 1}, compute)
    assert ask() == {"x": 1} and ask() == {"x": 1} and len(calls) == 1
    (path,) = (tmp_path / "evals").glob("k-*.json")
    assert json.loads(path.read_text())["code"] == source_fingerprint(*script.EVAL_CODE)
    path.write_text(json.dumps({"code": "older", "value": {"x": 0}}))
    monkeypatch.setattr(script, "KEEP_STALE", True)
    assert ask() == {"x": 0}
    path.write_text(json.dumps({"x": -1}))                  # cached before the code was recorded
    assert ask() == {"x": -1} and len(calls) == 1
    monkeypatch.setattr(script, "KEEP_STALE", False)
    assert ask() == {"x": 2} and json.loads(path.read_text()) == {"code": source_fingerprint(*script.EVAL_CODE),
                                                                 "value": {"x": 2}}


@pytest.mark.parametrize("argv,msg", [(["--ensemble-hold-steps", "250"], "--ensemble-hold-steps goes with --ensemble-pulses"),
                                      (["--ensemble-pulses", "--ensemble-hold-steps", "-1"], "hold_steps must be"),
                                      (["--ensemble-lr", "0"], "lr must be positive")])
def test_the_zoo_build_refuses_bad_fine_tuning_flags_before_any_work(tmp_path, monkeypatch, capsys, argv, msg):
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import build_zoo as script

    monkeypatch.setattr("sys.argv", ["build_zoo.py", "--root", str(tmp_path / "root"), "--out", str(tmp_path / "out"),
                                     *argv])
    assert script.main() == 2 and msg in capsys.readouterr().err
    assert not (tmp_path / "root").exists() and not (tmp_path / "out").exists()


class _Oracle(torch.nn.Module):
    """The data's own next state for each window it was made from (keyed by its last time and state)."""

    def __init__(self, config, tr):
        super().__init__()
        self.config = config
        self.next = {}
        for b in range(tr.n_batches):
            for k in range(tr.t.shape[1] - 1):
                self.next[(round(float(tr.t[b, k]), 4), tr.states[b, k].tobytes())] = tr.states[b, k + 1]

    def forward(self, h, dt):
        return torch.tensor(np.stack([self.next[(round(float(t), 4), s.numpy().tobytes())]
                                      for t, s in zip(h.t[:, -1], h.states[:, -1])]))


def test_step_gains_are_one_for_the_data_itself_and_name_the_plants_jumps(data, model):
    """``step_gains``: the data's own next states as the model give ratio 1 on every pair; on the data a step
    in aeration moves the off-gas CO2 against it and one in back pressure moves the dissolved O2 with it, by
    about the step's size within 12 min; a pair whose channel the model lacks is None."""
    from operators.data import load_for_model
    from operators.response import STEP_PAIRS, step_gains

    tr = load_for_model(data, None, model.config)
    oracle = step_gains(_Oracle(model.config, tr), tr)
    assert set(oracle) == {f"{i}->{s}" for i, s in STEP_PAIRS}
    assert oracle["Fg->CO2_d"] is None and oracle["pressure->CO2_d"] is None      # not in the default states
    fg, pr = oracle["Fg->CO2outgas"], oracle["pressure->DO2"]
    assert fg["n"] >= 5 and pr["n"] >= 5
    assert fg["ratio"] == pytest.approx(1.0) and pr["ratio"] == pytest.approx(1.0)
    assert -0.8 < fg["data"] < -0.3 and 0.2 < pr["data"] < 1.0
    small = step_gains(model, tr)                                     # a one-epoch MLP: the same data slopes
    assert small["Fg->CO2outgas"]["data"] == fg["data"] and small["Fg->CO2outgas"]["n"] == fg["n"]
    assert small["Fg->CO2outgas"]["ratio"] == pytest.approx(small["Fg->CO2outgas"]["model"] / fg["data"])


def test_an_ablation_variant_may_start_from_another_variants_model_of_its_seed(tmp_path, monkeypatch):
    """scripts/response.py's trained_model: a TRAINING variant whose init is "@VARIANT" trains from that variant's
    own cached model of the same seed (trained first if missing), the folder recorded as its init."""
    from pathlib import Path

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    import response as script

    small = GenerateConfig(batches=10, split=(0.6, 0.2, 0.2), plant="env")
    tiny = {"epochs": 1, "samples_per_epoch": 256, "val_samples": 128, "rollout_steps": 2, "batch_size": 64}
    monkeypatch.setitem(script.DATA, "tiny", small)
    monkeypatch.setitem(script.NAMES, "tiny", "indpensim-tiny")
    monkeypatch.setitem(script.TRAINING, "tiny-a", ("tiny", tiny))
    monkeypatch.setitem(script.TRAINING, "tiny-b", ("tiny", {**tiny, "init": "@tiny-a", "lr": 1e-4}))
    folder, _ = script.trained_model(tmp_path, "tiny-b", "mlp", 1)
    start = tmp_path / "models" / "tiny-a-mlp-s1"
    assert (start / "record.json").exists()
    from operators import load
    from operators.train import weights_fingerprint

    model, first = load(folder), load(start)
    assert model.config.training["init"] == str(start) and model.config.training["seed"] == 1
    rec = json.loads((folder / "record.json").read_text())
    assert rec["init_weights"] == weights_fingerprint(first)
