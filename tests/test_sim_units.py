"""Recipes, loops, faults, assays and Raman spectra."""
import json

import numpy as np
import pytest

from pendata import Recipe, simulate
from pendata.sim import control as ctl
from pendata.sim import raman
from pendata.sim.assays import assay_rows
from pendata.sim.recipes import RecipeError


# ---------------------------------------------------------------- recipes
def test_recipe_values_apply_on_the_interval_ending_at_their_time():
    r = Recipe()
    tab = r.table(0.2, 1150)
    fs = tab[:, ctl.U_FS]
    # row k holds the input over ((k-1) dt, k dt]: (0, 3] -> 8, (3, 12] -> 15
    assert fs[14] == 8 and fs[15] == 15            # steps ending 3.0 h and 3.2 h
    pressure = tab[:, ctl.U_PRESSURE]
    assert pressure[61] == 0.6 and pressure[62] == 0.7   # 12.4 h is the last 0.6 step
    discharge = tab[:, ctl.U_DISCHARGE]
    assert discharge[499] == 0 and discharge[500] == 4000 and discharge[509] == 4000 and discharge[510] == 0
    fine = r.table(0.1, 2300)[:, ctl.U_FS]
    assert fine[29] == 8 and fine[30] == 15         # 3.0 h and 3.1 h
    assert r.value_at("Fs", 0.0) == 8 and r.value_at("Fs", 500.0) == 80


def test_recipe_json_round_trip_and_partial_recipes():
    r = Recipe.from_json(json.dumps({"Fs": [{"time": 10, "value": 50}, {"time": 230, "value": 60}]}))
    assert r.value_at("Fs", 5) == 50 and r.value_at("Fs", 11) == 60
    assert r.profiles["Foil"] == Recipe().profiles["Foil"]
    assert Recipe.from_json(r.to_json()) == r


@pytest.mark.parametrize("text, message", [
    ("[1, 2]", "JSON object"),
    ('{"Fs": []}', "non-empty"),
    ('{"Fs": [{"time": 1}]}', "set-point"),
    ('{"Fs": [{"time": 1, "value": "8"}]}', "numbers"),
    ('{"Fs": [{"time": 1, "value": -8}]}', "outside"),
    ('{"Fs": [{"time": 5, "value": 8}, {"time": 5, "value": 9}]}', "increase"),
    ('{"Fs": [{"time": -1, "value": 8}]}', "negative"),
    ('{"Fs": [{"time": 1, "value": NaN}]}', "not finite"),
    ('{"Fx": [{"time": 1, "value": 8}]}', "unknown recipe channel"),
    ('{"Fs": [{"time": 1, "value": 8}', "not valid JSON"),
])
def test_bad_recipes_are_rejected_with_a_message(text, message):
    with pytest.raises(RecipeError, match=message):
        Recipe.from_json(text)


# ---------------------------------------------------------------- loops
def test_pid_is_indpensims_velocity_form():
    # u = u_prev + Kp (e - e1 + e h / Ti - Td / h (y - 2 y1 + y2)), saturated
    u = ctl.pid(10.0, 0.5, 0.2, 6.0, 6.1, 6.3, 0.0, 225.0, 0.08, 2.0, 0.4, 0.2)
    assert u == pytest.approx(10.0 + 0.08 * (0.3 + 0.5 * 0.2 / 2.0 - 0.4 / 0.2 * (6.0 - 12.2 + 6.3)))
    assert ctl.pid(10.0, 1e6, 0.0, 0, 0, 0, 0.0, 225.0, 1.0, 1.0, 0.0, 0.2) == 225.0
    assert ctl.pid(10.0, -1e6, 0.0, 0, 0, 0, 0.0, 225.0, 1.0, 1.0, 0.0, 0.2) == 0.0
    # Ti <= 1e-7 and Td <= 0.001 switch the I and D terms off
    assert ctl.pid(1.0, 0.5, 0.2, 1, 5, 9, -9, 9, 1.0, 0.0, 0.0, 0.2) == pytest.approx(1.3)


def test_growth_cap_fires_after_63_falls_in_64_steps():
    c = np.zeros(ctl.N_CTRL)
    c[ctl.C_MUX] = 0.41
    ring = np.zeros(ctl.GROWTH_CAP_WINDOW)
    rates = np.linspace(0.3, 0.1, 65)
    rates[30] = rates[29] + 0.01          # one rise: 63 of 64 differences fall
    for j, r in enumerate(rates):         # loop steps 1..65
        ring[j % 65] = r
    ctl.growth_cap(c, ring, 65)           # not before step 66
    assert c[ctl.C_MUX] == 0.41
    ctl.growth_cap(c, ring, 66)
    assert c[ctl.C_MUX] == pytest.approx(rates[-1])
    c[ctl.C_MUX] = 0.41
    rates[40] = rates[39] + 0.01          # two rises: no cap
    for j, r in enumerate(rates):
        ring[j % 65] = r
    ctl.growth_cap(c, ring, 66)
    assert c[ctl.C_MUX] == 0.41


def test_sensor_drift_ramps_between_steps_200_and_800():
    assert ctl.sensor_drift(200, 0.4) == 0.0
    assert ctl.sensor_drift(500, 0.4) == pytest.approx(0.2)
    assert ctl.sensor_drift(900, 0.4) == 0.4


# ---------------------------------------------------------------- faults
@pytest.fixture(scope="module")
def faults():
    seeds = [11] * 1
    base = simulate(seeds).table.to_pydict()
    return {0: base, **{f: simulate(seeds, fault=f).table.to_pydict() for f in range(1, 9)}}


def _col(tab, c):
    return np.asarray(tab[c])


def test_fault_windows_override_the_inputs(faults):
    t = _col(faults[0], "t_h")
    win = lambda lo, hi: (t >= lo * 0.2 - 1e-9) & (t <= hi * 0.2 + 1e-9)  # IndPenSim step windows
    fg = _col(faults[1], "Fg")
    assert np.all(fg[win(100, 120) | win(500, 550)] == 20) and np.all(fg[win(121, 499)] > 20)
    assert np.all(_col(faults[2], "pressure")[win(500, 520) | win(1000, 1150)] == 2)
    fs = _col(faults[3], "Fs")
    assert np.all(fs[win(100, 150)] == 2) and np.all(fs[win(380, 460) | win(1000, 1070)] == 20)
    fb = _col(faults[4], "Fb")
    assert np.all(fb[win(400, 420)] == 5) and np.all(fb[win(700, 800)] == 10)
    assert np.all(_col(faults[5], "Fc")[win(350, 450)] == 2)
    f6 = faults[6]
    assert np.all(_col(f6, "Fg")[win(100, 120)] == 20) and np.all(_col(f6, "Fc")[win(350, 450)] == 2)
    for f in (1, 2, 3, 4, 5):
        flag = _col(faults[f], "fault")
        changed = flag == 1
        assert changed.sum() > 10 and np.all(_col(faults[0], "fault") == 0)


def test_sensor_drift_faults_shift_the_held_variable(faults):
    t = _col(faults[0], "t_h")
    late = t > 170
    # the loop holds the *reading* at the set-point: a +0.4 K error biases the true T
    dT = np.mean(_col(faults[7], "T")[late]) - np.mean(_col(faults[0], "T")[late])
    dpH = np.mean(_col(faults[8], "pH")[late]) - np.mean(_col(faults[0], "pH")[late])
    assert 0.3 < dT < 0.5
    assert 0.07 < dpH < 0.13
    assert np.all(_col(faults[7], "fault")[1:] == 1)


def test_faults_cost_yield(faults):
    y0 = np.sum(_col(faults[0], "yield_kg"))
    assert np.sum(_col(faults[6], "yield_kg")) < 0.97 * y0


# ---------------------------------------------------------------- assays
def test_assays_every_12_h_report_the_sample_taken_4_steps_earlier():
    tab = simulate([3]).table.to_pydict()
    t = _col(tab, "t_h")
    rows = np.nonzero(np.isfinite(_col(tab, "X_offline")))[0]
    assert list(t[rows]) == pytest.approx([1.0] + [12.0 * i for i in range(1, 20)] + [230.0])
    for name in ("X", "P", "PAA", "NH3", "viscosity"):
        off = _col(tab, f"{name}_offline")
        assert np.array_equal(off[rows], _col(tab, name)[rows - 4])
        assert np.isnan(np.delete(off, rows)).all()
    assert np.allclose(_col(tab, "offline_t_h")[rows], t[rows] - 0.8)


def test_assay_delay_follows_the_control_interval():
    t = np.arange(0, 230.0001, 0.1)
    report, sample = assay_rows(t)
    assert np.allclose(t[report] - t[sample], 0.8)
    t = np.arange(0, 230.0001, 1.0)
    report, sample = assay_rows(t)
    assert np.allclose(t[report] - t[sample], 1.0)  # never less than one step


# ---------------------------------------------------------------- raman
def test_raman_spectra_are_seeded_and_follow_composition():
    res = simulate([4, 5], raman=True)
    sp = res.raman
    assert sp.shape == (2, 1151, raman.N_WAVENUMBERS) and sp.dtype == np.float32
    again = simulate([4], raman=True).raman
    assert np.array_equal(again[0], sp[0])
    assert not np.array_equal(sp[0], sp[1])
    # composition is recoverable: least squares on the band basis finds P to a few %
    cols = res.table.to_pydict()
    batch = np.asarray(cols["batch"])
    p = np.asarray(cols["P"])[batch == 4]
    late = slice(600, 1151)
    i1775 = np.argmin(abs(raman.WAVENUMBERS - 1775))
    i1900 = np.argmin(abs(raman.WAVENUMBERS - 1900))
    band = sp[0, late, i1775 - 3:i1775 + 4].mean(1) - sp[0, late, i1900 - 3:i1900 + 4].mean(1)
    assert np.corrcoef(band, p[late])[0, 1] > 0.9
