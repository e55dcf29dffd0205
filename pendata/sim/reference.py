"""A slow, independent integration of the same model with scipy's LSODA.

It runs the engine's own loop, bookkeeping and guard functions, and replaces
only the integrator, so the difference to :class:`Engine` is the integration
error alone. Used by the benchmark and the tests, not for production runs.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

from . import control as ctl
from . import model as m
from .engine import N_RECORD, Engine, Settings, _end_loop_step, _segment_params, _write_row


def run_lsoda(seed: int, inputs: np.ndarray, rtol: float = 1e-9, settings: Settings | None = None,
              dt_minutes: float = 12.0) -> np.ndarray:
    """Record rows (steps x N_RECORD) of one batch under inputs (steps x 7), integrated by LSODA."""
    eng = Engine(dt_minutes)
    eng.reset([seed], settings)
    y, c, mu, base, dist, st = eng.Y[0], eng.C[0], eng.MU[0], eng.BASE[0], eng.DIST[0], eng.settings[0]
    p = np.empty(m.N_PARAMS)
    u = np.empty(ctl.N_APPLIED)
    diag = np.empty(m.N_STIFF)
    atol = rtol * np.where(m.ERR_SCALE < 1e100, m.ERR_SCALE, 1e300)

    def f(t, yy):
        out = np.empty(m.N_STATES)
        m.rhs(t, yy, p, out, diag, False)
        return out

    rows = np.zeros((eng.n_steps, N_RECORD))
    tick = ctl.IND_STEP_S
    for k in range(1, eng.n_steps + 1):
        acc = np.zeros(ctl.N_APPLIED)
        vp_prev = y[m.V] * y[m.P]
        mu_p_acc = mu_x_acc = 0.0
        fault = 0
        s, t1 = (k - 1) * eng.dt_s, k * eng.dt_s
        while s < t1:
            j = s // tick
            e = min(t1, (j + 1) * tick)
            if s == j * tick:
                ctl.growth_cap(c, mu, j + 1)
                ctl.loop_outputs(c, st, j + 1)
                y[m.MUP_INT] = y[m.MUX_INT] = 0.0
            fault |= ctl.applied_inputs(inputs[k - 1], c, st, j + 1, u)
            _segment_params(p, base, dist, c, st, u, j)
            mup0, mux0 = y[m.MUP_INT], y[m.MUX_INT]
            sol = solve_ivp(f, (s / 3600.0, e / 3600.0), y, method="LSODA", rtol=rtol, atol=atol)
            if not sol.success:
                raise RuntimeError(f"LSODA failed at t = {e / 3600:.2f} h: {sol.message}")
            y[:] = sol.y[:, -1]
            mu_p_acc += y[m.MUP_INT] - mup0
            mu_x_acc += y[m.MUX_INT] - mux0
            acc += u * (e - s)
            if e == (j + 1) * tick:
                _end_loop_step(j, y, c, mu, u)
            s = e
        _write_row(y, acc, mu_p_acc, mu_x_acc, vp_prev, fault, eng.dt_s, rows[k - 1])
    return rows
