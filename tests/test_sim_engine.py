"""The batched engine: determinism, stepping vs whole-batch, failures, control intervals."""
import numpy as np
import pytest

from pendata import Engine, Recipe, Settings, simulate
from pendata.sim import control as ctl
from pendata.sim.engine import RECORD, SimulationError

R = {c: i for i, c in enumerate(RECORD)}


def same_rows(a, b) -> bool:
    """Bit-identical tables (NaN equal to NaN)."""
    if a.schema != b.schema or a.num_rows != b.num_rows:
        return False
    return all(np.array_equal(a.column(c).to_numpy(), b.column(c).to_numpy(),
                              equal_nan=a.column(c).type == "double") for c in a.column_names)


def _recipe_inputs(engine, n):
    tab = Recipe().table(engine.dt_h, engine.n_steps)
    return np.broadcast_to(tab, (n,) + tab.shape)


def test_rows_are_bit_identical_run_after_run():
    a = simulate([3, 7]).table
    b = simulate([3, 7]).table
    assert same_rows(a, b)


def test_a_seed_gives_the_same_rows_alone_as_inside_a_group_of_100():
    group = simulate(range(1, 101)).table
    alone = simulate([57]).table
    batch = np.asarray(group.column("batch"))
    inside = group.filter(batch == 57)
    assert inside.num_rows == alone.num_rows == 1151
    assert same_rows(inside, alone)


def test_stepping_api_reproduces_the_whole_batch_run_exactly():
    seeds = [1, 4]
    run = Engine()
    run.reset(seeds)
    rec_run = run.run(_recipe_inputs(run, 2))
    eng = Engine()
    eng.reset(seeds)
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    rows = np.stack([eng.step(np.tile(tab[k], (2, 1))) for k in range(eng.n_steps)], axis=1)
    assert np.array_equal(rows, rec_run)
    with pytest.raises(SimulationError, match="over"):
        eng.step(np.tile(tab[0], (2, 1)))


def test_stepping_can_hand_over_to_a_whole_batch_run():
    eng = Engine()
    eng.reset([2])
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    first = np.stack([eng.step(tab[k][None]) for k in range(300)], axis=1)
    rest = eng.run(tab[300:][None])
    ref = Engine()
    ref.reset([2])
    full = ref.run(tab[None])
    assert np.array_equal(np.concatenate([first, rest], axis=1), full)


def test_a_clone_of_more_copies_steps_like_its_batch():
    """clone() makes a perfect model of one batch; its copies step exactly as that batch does.

    Past 10 h, where the PAA loop reads its measurement (NaN: the truth) for every copy.
    """
    eng = Engine()
    eng.reset([2, 9])
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    for k in range(60):
        eng.step(np.tile(tab[k], (2, 1)))
    c = eng.clone(5, batch=1)
    rows = np.stack([c.step(np.tile(tab[k], (5, 1))) for k in range(60, 90)], axis=1)
    want = np.stack([eng.step(np.tile(tab[k], (2, 1)))[1] for k in range(60, 90)])
    assert rows.shape[0] == 5 and all(np.array_equal(r, want) for r in rows)
    with pytest.raises(SimulationError, match="paa_measurement has shape"):
        c.step(np.tile(tab[90], (5, 1)), paa_measurement=np.full(2, 500.0))


def test_a_failed_batch_is_reported_and_flagged_and_the_others_finish():
    eng = Engine()
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    inputs = np.stack([tab, tab, tab])
    inputs[1, :, ctl.U_DISCHARGE] = 10000.0  # drains the vessel in about 6 h
    res = simulate([1, 2, 3], inputs=inputs)
    assert list(res.failed) == [2]
    assert 5.0 < res.failed_at_h[1] < 7.0
    assert np.isnan(res.yields[1]) and np.all(np.isfinite(res.yields[[0, 2]]))
    cols = res.table.to_pydict()
    batch = np.array(cols["batch"])
    failed = np.array(cols["failed"])[batch == 2]
    t_h = np.array(cols["t_h"])[batch == 2]
    assert np.all(failed[t_h >= res.failed_at_h[1]] == 1) and np.all(failed[t_h < res.failed_at_h[1]] == 0)
    assert np.all(np.isnan(np.array(cols["P"])[batch == 2][t_h >= res.failed_at_h[1]]))
    # the neighbours are untouched by the failure
    solo = simulate([1, 3])
    assert np.array_equal(solo.yields, res.yields[[0, 2]])


def test_inputs_are_validated():
    eng = Engine()
    eng.reset([1])
    u = Recipe().table(eng.dt_h, 1)
    bad = u.copy()
    bad[0, ctl.U_FS] = np.nan
    with pytest.raises(SimulationError, match="NaN"):
        eng.step(bad)
    bad = u.copy()
    bad[0, ctl.U_FG] = -1.0
    with pytest.raises(SimulationError, match="Fg"):
        eng.step(bad)
    with pytest.raises(SimulationError, match="shape"):
        eng.step(np.zeros((2, 5)))
    for dt in (7, 0, -12, float("nan")):
        with pytest.raises(SimulationError):
            Engine(dt)
    with pytest.raises(SimulationError, match="fault"):
        Engine().reset([1], Settings(fault=9))
    with pytest.raises(SimulationError, match="12-min"):
        Engine(6, timing="pensimpy")


@pytest.mark.parametrize("dt", [6, 24, 60])
def test_other_control_intervals_give_the_same_plant(dt):
    seeds = [1, 2, 3]
    base = simulate(seeds)
    res = simulate(seeds, dt_minutes=dt)
    n_rows = 230 * 60 // dt + 1
    assert res.table.num_rows == 3 * n_rows and len(res.failed) == 0
    t_h = np.asarray(res.table.column("t_h"))[:n_rows]
    assert np.allclose(t_h, np.arange(n_rows) * dt / 60)
    assert np.allclose(np.asarray(res.table.column("dt_h"))[1:n_rows], dt / 60)
    # the loops keep IndPenSim's 12-min clock, so only the control hold and the
    # step-end yield bookkeeping differ: measured 0.01 % (6 min) to 0.08 % (60 min)
    assert np.allclose(res.yields, base.yields, rtol=2e-3)


def test_six_minute_rows_interleave_the_twelve_minute_trajectory():
    fine = simulate([5], dt_minutes=6).table
    coarse = simulate([5]).table
    for c in ("X", "P", "V", "T", "pH", "DO2"):
        a = np.asarray(fine.column(c))[::2]
        b = np.asarray(coarse.column(c))
        assert np.allclose(a, b, rtol=2e-3, atol=1e-3), c


def test_the_adaptive_integrator_agrees_with_indpensim_rk4():
    seeds = [1, 2, 3]
    etd = simulate(seeds).yields
    rk4 = simulate(seeds, method="rk4").yields
    # measured: 5e-6 relative
    assert np.allclose(etd, rk4, rtol=1e-4)


def test_the_yield_column_is_indpensim_bookkeeping():
    res = simulate([8])
    cols = {c: np.asarray(res.table.column(c)) for c in ("V", "P", "discharge", "yield_kg", "dt_h")}
    k = 600
    expect = (cols["V"][k] * cols["P"][k] - cols["V"][k - 1] * cols["P"][k - 1]
              + cols["discharge"][k] * cols["P"][k] * cols["dt_h"][k]) / 1000
    assert cols["yield_kg"][k] == pytest.approx(expect, rel=1e-12)
    assert cols["yield_kg"].sum() == pytest.approx(res.yields[0], rel=1e-12)
    assert cols["yield_kg"][0] == 0.0
    removed = cols["discharge"][1:] * cols["P"][1:] * cols["dt_h"][1:]
    total = cols["V"][-1] * cols["P"][-1] / 1000 + np.sum(removed) / 1000
    assert total == pytest.approx(res.yields[0], rel=1e-9)


def test_the_paa_loop_holds_paa_and_can_act_on_an_estimate():
    on = simulate([1]).table
    off = simulate([1], paa_control=False).table
    t = np.asarray(on.column("t_h"))
    late = t > 50
    assert abs(np.mean(np.asarray(on.column("PAA"))[late]) - 1200) < 30
    assert np.array_equal(np.asarray(off.column("Fpaa"))[1:], Recipe().table(0.2, 1150)[:, ctl.U_FPAA])
    # an estimate that reads 200 mg/L low makes the loop overfeed PAA
    eng = Engine()
    eng.reset([1])
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    paa = eng.initial_rows()[0, RECORD.index("PAA")]
    rows = []
    for k in range(eng.n_steps):
        r = eng.step(tab[k][None], paa_measurement=np.array([paa - 200.0]))
        paa = r[0, RECORD.index("PAA")]
        rows.append(r[0])
    late_paa = np.array(rows)[late[1:], RECORD.index("PAA")]
    assert abs(np.mean(late_paa) - 1400) < 40


def test_disturbances_can_be_switched_off():
    a = Engine()
    a.reset([1, 2], Settings(disturbances=False))
    rec = a.run(_recipe_inputs(a, 2))
    # without disturbances two seeds still differ (initial conditions), and differ from the disturbed run
    assert not np.array_equal(rec[0], rec[1])
    assert not np.array_equal(rec[0], simulate([1], include_initial=False).table.column("P").to_numpy())


def test_redrawn_disturbances_keep_the_past_and_the_process():
    from pendata.sim.disturbances import DIST_GAIN, DIST_POLE, DIST_SCALES, N_DIST, redraw_disturbances, seeded

    d = np.stack([seeded(s).dist for s in (3, 4)])
    assert np.allclose(redraw_disturbances(d, N_DIST - 1, np.random.default_rng(0)), d, rtol=1e-12, atol=0)
    r = redraw_disturbances(np.repeat(d[:1], 400, axis=0), 40, np.random.default_rng(0))
    assert np.array_equal(r[:, :41], np.broadcast_to(d[0, :41], r[:, :41].shape))   # the past exactly
    assert not np.allclose(r[:, 41:], d[0, 41:])
    # every channel is one filtered sequence times its scale, as seeded
    assert np.allclose(r / DIST_SCALES, (r / DIST_SCALES)[:, :, :1])
    z = r[:, :, 0] / DIST_SCALES[0]
    # the future is the same AR(1): regression on the previous row recovers the pole, the innovation
    # variance is the filter gain squared, and the mean future starts from the known row
    x, y = z[:, 41:-1].ravel(), z[:, 42:].ravel()
    assert abs(np.dot(x, y) / np.dot(x, x) - DIST_POLE) < 2e-3
    assert abs(np.std(y - DIST_POLE * x) / DIST_GAIN - 1) < 0.02
    assert abs(z[:, 60].mean() - DIST_POLE ** 20 * z[0, 40]) < 4 * DIST_GAIN * np.sqrt(20 / 400)
    with pytest.raises(ValueError, match="expected"):
        redraw_disturbances(d[:, :10], 5, np.random.default_rng(0))
