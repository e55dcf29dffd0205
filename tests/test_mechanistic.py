"""IndPenSim's plant in torch (operators.mechanistic): the engine's step, and autograd's gradient of it."""
import numpy as np
import pytest
import torch

from operators.base import ModelError
from operators.mechanistic import TorchPlant, rhs
from operators.response import (
    TORCH_ESTIMATED,
    _settings,
    cosine,
    equation_gradient_check,
    held_out_plans,
    plant_gradients,
)
from pendata.sim import control as ctl
from pendata.sim import model as mdl
from pendata.sim.engine import RECORD, Engine, Settings
from pendata.sim.recipes import BOUNDS

_YIELD = RECORD.index("yield_kg")


def _engine_at(seeds, k0, plant="env"):
    plans = held_out_plans(seeds)
    eng = Engine(12.0)
    tables = np.stack([p.inputs(eng.dt_h, eng.n_steps) for p in plans])
    eng.reset([p.seed for p in plans], _settings(plans, plant))
    for k in range(k0):
        eng.step(tables[:, k])
    return eng, tables


def test_three_substeps_keep_the_yield_within_a_per_cent_of_the_engine():
    """The hybrid's imagination integrates at 3 sub-steps: over 20 steps from a nominal state at 120 h the
    step yields stay within 1.5 % of the engine's (the first step, the transient, is the worst) and their sum
    within 0.1 %."""
    eng, tables = _engine_at([401], 600, "dataset")
    eng.make_nominal()
    tp = TorchPlant.from_engine(eng, substeps=3)
    got, ref = [], []
    for j in range(20):
        ref.append(eng.step(tables[:, 600 + j])[:, _YIELD])
        got.append(tp.step(torch.tensor(tables[:, 600 + j])).numpy())
    got, ref = np.array(got), np.array(ref)
    np.testing.assert_allclose(got, ref, rtol=1.5e-2)
    np.testing.assert_allclose(got[1:], ref[1:], rtol=1e-3)
    np.testing.assert_allclose(got.sum(0), ref.sum(0), rtol=1e-3)


@pytest.mark.parametrize("k0, plant", [(40, "env"), (600, "dataset")])
def test_torch_plant_steps_as_the_engine(k0, plant):
    """From the same state, without disturbances, 20 steps of both agree: the yield of each step to 0.5 %
    and over the 20 steps to 0.05 %, the states to 1e-3 relative (the engine integrates adaptively, the torch
    plant at fixed sub-steps: the first step after the disturbances stop, a fast sugar transient, is where
    they differ most); the loops' outputs follow the engine's, and the PAA loop acts once it is on."""
    eng, tables = _engine_at([401], k0, plant)
    eng.make_nominal()
    tp = TorchPlant.from_engine(eng)
    fine = TorchPlant.from_engine(eng, substeps=24)
    got, ref, got_fine = [], [], []
    for j in range(20):
        u = torch.tensor(tables[:, k0 + j])
        ref.append(eng.step(tables[:, k0 + j])[:, _YIELD])
        got.append(tp.step(u).numpy())
        got_fine.append(fine.step(u).numpy())
    got, ref, got_fine = np.array(got), np.array(ref), np.array(got_fine)
    np.testing.assert_allclose(got, ref, rtol=5e-3)
    np.testing.assert_allclose(got.sum(0), ref.sum(0), rtol=5e-4)
    # finer sub-steps come closer: the difference is the fixed step's
    assert np.abs(got_fine - ref).max() < np.abs(got - ref).max()
    assert tp.k.tolist() == [eng.k] * 2
    y = tp.Y.detach().numpy()
    keep = [i for i in range(mdl.N_STATES) if i not in (mdl.Q, mdl.MUP_INT, mdl.MUX_INT)]
    np.testing.assert_allclose(y[:, keep], eng.Y[:, keep], rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(tp.C.detach().numpy()[:, [ctl.C_FA, ctl.C_FB, ctl.C_FC, ctl.C_FH]],
                               eng.C[:, [ctl.C_FA, ctl.C_FB, ctl.C_FC, ctl.C_FH]], rtol=1e-2, atol=1e-3)
    fpaa_on = bool(np.isfinite(tp.C.detach().numpy()[0, ctl.C_FPAA_CMD]))
    assert fpaa_on == (plant == "env")


def test_torch_plant_gradient_matches_finite_differences():
    """Autograd through the torch plant gives the equations' central-difference gradient (the same state,
    nominal parameters): cosine > 0.999 and norms within 5 % on every batch (the adaptive engine's differences
    are themselves good to a few per cent), and the yield responds to the
    sugar feed at 120 h (a non-zero gradient)."""
    plans = held_out_plans([402])
    ag = plant_gradients(plans, (120.0,), 5, knowledge="nominal", autograd=True)["grads"][120.0]
    fd = plant_gradients(plans, (120.0,), 5, knowledge="nominal")["grads"][120.0]
    assert ag.shape == fd.shape == (2, 5, 6)
    for b in range(2):
        assert cosine(ag[b].ravel(), fd[b].ravel()) > 0.999
        assert np.linalg.norm(ag[b]) == pytest.approx(np.linalg.norm(fd[b]), rel=0.05)
        assert np.abs(ag[b, :, 0]).min() > 1e-4                # Fs moves the yield


def test_equation_gradient_bounds_score_like_models():
    """The equations' gradient bounds: one cell per horizon and switch, every level of knowledge; with the
    batch's own state the equations are near the plant at 120 h."""
    out = equation_gradient_check(held_out_plans([403]), switch_h=(120.0,), horizons=(3,), draws=2)
    (cell,) = out["cells"]
    assert set(cell["equations"]) == {"nominal", "floor", "estimated", TORCH_ESTIMATED}
    for v in cell["equations"].values():
        assert len(v["cosine"]) == 2 and v["cosine_median"] > 0.9
    # the torch plant's autograd and the equations' differences from the same estimate agree
    assert cell["equations"][TORCH_ESTIMATED]["cosine_median"] == pytest.approx(
        cell["equations"]["estimated"]["cosine_median"], abs=0.01)


def test_torch_plant_refuses_what_it_does_not_model():
    eng, _ = _engine_at([404], 5)
    with pytest.raises(ModelError, match="disturbance"):
        TorchPlant.from_engine(eng)                              # the seeded disturbances still act
    eng.make_nominal()
    TorchPlant.from_engine(eng)
    faulty = Engine(12.0)
    faulty.reset([404], Settings(fault=3))
    faulty.make_nominal()
    with pytest.raises(ModelError, match="fault"):
        TorchPlant.from_engine(faulty)
    with pytest.raises(ModelError, match="12-min"):
        other = Engine(24.0)
        other.reset([404])
        other.make_nominal()
        TorchPlant.from_engine(other)
    with pytest.raises(ModelError, match="shape"):
        TorchPlant.from_engine(eng).step(torch.zeros(3, len(ctl.MANIPULATED)))
    with pytest.raises(ModelError, match="sub-steps"):
        TorchPlant.cat([TorchPlant.from_engine(eng), TorchPlant.from_engine(eng, substeps=3)])


def test_plants_at_different_steps_step_together_as_alone():
    """Batches at different steps of their batch (a replay buffer's start points: before and after the PAA
    loop starts and the growth cap's window fills) step together as each steps alone, and a packed plant
    unpacks to the same plant."""
    plants, inputs = [], []
    for seed, k0 in ((407, 1), (408, 45), (409, 300)):
        eng, tables = _engine_at([seed], k0)
        eng.make_nominal()
        packed = TorchPlant.pack(eng)
        assert packed.shape == (2, TorchPlant.PACKED)
        plants.append(TorchPlant.unpack(packed, eng.k))
        inputs.append(torch.tensor(tables[:, k0:k0 + 8]))
    joint = TorchPlant.cat(plants)
    assert joint.k.tolist() == [1, 1, 45, 45, 300, 300]
    got = torch.stack([joint.step(torch.cat([u[:, j] for u in inputs])) for j in range(8)])
    alone = torch.cat([torch.stack([p.step(u[:, j]) for j in range(8)]) for p, u in zip(plants, inputs)], dim=1)
    torch.testing.assert_close(got, alone, rtol=1e-12, atol=1e-12)
    assert joint.k.tolist() == [9, 9, 53, 53, 308, 308]


def test_torch_plant_clips_inputs_to_their_bounds():
    """Inputs beyond the bounds act as the bounds (as the env clips an agent's action)."""
    eng, tables = _engine_at([405], 300)
    eng.make_nominal()
    hi = torch.tensor([[BOUNDS[n][1] for n in ctl.MANIPULATED]] * 2, dtype=torch.float64)
    a, b = TorchPlant.from_engine(eng), TorchPlant.from_engine(eng)
    ga, gb = a.step(hi), b.step(hi * 3.0)
    assert torch.equal(ga, gb) and torch.equal(a.Y, b.Y)


def test_torch_rhs_is_the_numba_rhs_on_random_states():
    """The two forms are one set of equations: on 200 random states around simulated ones (every state
    scaled by a factor in [0.5, 1.5], the sugar also negative), random inputs within their bounds and random
    parameters, dy/dt and the stiff diagonal agree to 1e-10 relative."""
    from pendata.sim.engine import nominal_params

    rng = np.random.default_rng(0)
    eng, tables = _engine_at([406], 0)
    states = []
    for k in range(0, 1000, 5):
        eng.step(tables[:, k])
        states.append(eng.Y[0].copy())
    y = np.array(states) * rng.uniform(0.5, 1.5, (len(states), mdl.N_STATES))
    y[::7, mdl.S] *= -1.0                                       # starved batches: uptake sees max(S, 0)
    lo = np.array([BOUNDS[n][0] for n in ctl.MANIPULATED])
    hi = np.array([BOUNDS[n][1] for n in ctl.MANIPULATED])
    u = np.concatenate([lo + rng.uniform(0, 1, (len(y), 7)) * (hi - lo),
                        rng.uniform([0, 0, 1, 1], [225, 225, 1500, 1500], (len(y), 4))], axis=1)
    base = rng.uniform([0.03, 0.35, 75, 140000, 450000], [0.05, 0.45, 95, 160000, 550000], (len(y), 5))
    p = nominal_params(base, u)
    p[:, mdl.P_C_S] *= rng.uniform(0.8, 1.2, len(y))
    p[:, mdl.P_W_PAA] = rng.uniform(1, 50, len(y))
    t = rng.uniform(0, 230, len(y))
    dy_ref, dg_ref = np.empty_like(y), np.empty((len(y), mdl.N_STIFF))
    for i in range(len(y)):
        diag = np.full(mdl.N_STIFF, np.nan)
        mdl.rhs(t[i], y[i], p[i], dy_ref[i], diag, True)
        dg_ref[i] = diag
    for i in range(len(y)):                                      # the torch form takes one time per call
        dy, dg = rhs(float(t[i]), torch.tensor(y[i:i + 1]), torch.tensor(p[i:i + 1]))
        np.testing.assert_allclose(dy.numpy()[0], dy_ref[i], rtol=1e-10, atol=1e-300)
        np.testing.assert_allclose(dg.numpy()[0], dg_ref[i], rtol=1e-10, atol=1e-300)
