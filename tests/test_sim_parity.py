"""Parity with PenSimPy 1.2.5 (its Python right-hand side under LSODA, default recipe).

The reference files integrate each 12-min step over np.arange(t0, t1 + h, h),
which has one point too many on 381 of 1150 steps (PenSimPy's float-arange
defect): those steps last 0.205 h. timing="pensimpy" reproduces exactly that,
so the model itself can be checked tightly; the default (exact 0.2 h steps)
is checked at the issue's tolerances where the defect allows (see below).
"""
import csv

import numpy as np
import pytest

from pendata import simulate
from pendata.sim.disturbances import seeded
from pendata.sim.engine import pensimpy_extra_seconds

from .conftest import DATA

YIELDS = {1: 3650.19, 2: 3222.22}
CHANNELS = ("X", "P", "V", "S", "DO2", "T", "pH")


def _runs(timing):
    t = simulate([1, 2], timing=timing, include_initial=False).table
    cols = t.to_pydict()
    batch = np.array(cols["batch"])
    return {s: {c: np.array(cols[c])[batch == s] for c in (*CHANNELS, "yield_kg", "t_h")} for s in (1, 2)}


@pytest.fixture(scope="module")
def pensimpy_timing():
    return _runs("pensimpy")


@pytest.fixture(scope="module")
def exact_timing():
    return _runs("exact")


def _nrmse(a, ref):
    return np.sqrt(np.mean((a - ref) ** 2)) / np.ptp(ref)


def test_initial_conditions_match_pensimpy_seeding():
    with open(DATA / "initial_conditions.csv") as fh:
        for row in csv.DictReader(fh):
            ic = seeded(int(row["seed"])).initial_conditions()
            for key, value in row.items():
                # PenSimPy's logged X0 draws a separate number that it never integrates
                if key in ("seed", "X0"):
                    continue
                assert ic[key] == pytest.approx(float(value), rel=2e-7), key


def test_pensimpy_float_arange_defect_is_what_the_reference_integrates():
    extra = pensimpy_extra_seconds()
    assert extra.shape == (1150,)
    assert (extra > 0).sum() == 381 and set(np.unique(extra)) == {0, 18}
    assert list(np.nonzero(extra)[0][:4] + 1) == [3, 6, 11, 12]


@pytest.mark.parametrize("seed", [1, 2])
def test_model_matches_pensimpy_tightly_with_its_step_timing(pensimpy_timing, reference, seed):
    run, ref = pensimpy_timing[seed], reference[seed]
    assert np.allclose(run["t_h"], ref["time_h"])
    # our adaptive integrator (rtol 1e-5) against LSODA at its defaults: measured
    # 0.0001 % / 0.0016 % in yield and < 0.01 % of range per channel
    assert run["yield_kg"].sum() == pytest.approx(YIELDS[seed], rel=1e-4)
    for c in CHANNELS:
        assert _nrmse(run[c], ref[c]) < 1e-3, c
    assert np.allclose(np.cumsum(run["yield_kg"]), np.cumsum(ref["yield_step_kg"]), rtol=1e-3, atol=0.5)


@pytest.mark.parametrize("seed", [1, 2])
def test_default_exact_steps_meet_the_issue_tolerances(exact_timing, reference, seed):
    run, ref = exact_timing[seed], reference[seed]
    # yields within 0.5 % (measured -0.32 % and -0.46 %: the reference runs 1.9 h longer)
    assert run["yield_kg"].sum() == pytest.approx(YIELDS[seed], rel=5e-3)
    for c in ("X", "P", "V", "S"):
        assert _nrmse(run[c], ref[c]) <= 0.01, c
    # DO2, T and pH are held by the plant's PID loops, which react to the longer
    # reference steps: measured 0.7-2.1 %, 3.7-4.4 % and 2.0-2.7 % of range. Bound
    # them so a real regression (a wrong loop, a wrong heat balance) still fails.
    for c, bound in (("DO2", 0.03), ("T", 0.06), ("pH", 0.04)):
        assert _nrmse(run[c], ref[c]) <= bound, c
