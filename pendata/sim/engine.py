"""Batched integration of IndPenSim: many batches advance together.

State is one (batches x 33) float64 array; the loops, the integrator and the
bookkeeping of a control step are one compiled numba kernel, parallel over
batches. Batches never interact, so a seed gives bit-identical rows alone or
inside any group.

Two entry points share the per-batch step:
- :meth:`Engine.step` advances every batch by one control step under given
  manipulated inputs (the stepping API for control);
- :meth:`Engine.run` runs whole batches under input tables in one kernel call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ..schema import BATCH_HOURS, BATCH_SECONDS  # noqa: F401  (re-exported for the simulator's users)
from . import control as ctl
from . import model as m
from .disturbances import NOMINAL_BASE, seeded
from .recipes import BOUNDS

# ------------------------------------------------------------ recorded channels
#: what the kernel writes for every step (row k = state after step k)
RECORD = (
    "S", "DO2", "X", "P", "V", "Wt", "pH", "T",
    *ctl.APPLIED,
    "CO2outgas", "O2", "PAA", "NH3", "viscosity",
    "a0", "a1", "a3", "a4", "CO2_d", "culture_age", "mu_p", "mu_x", "OUR", "CER",
    "yield_kg", "fault", "failed",
)
R = {name: i for i, name in enumerate(RECORD)}
N_RECORD = len(RECORD)
_R_S, _R_DO2, _R_X, _R_P, _R_V, _R_WT, _R_PH, _R_T = (R[c] for c in ("S", "DO2", "X", "P", "V", "Wt", "pH", "T"))
_R_U0 = R["Fs"]
_R_CO2OUT, _R_O2, _R_PAA, _R_NH3, _R_VISC = (R[c] for c in ("CO2outgas", "O2", "PAA", "NH3", "viscosity"))
_R_A0, _R_A1, _R_A3, _R_A4, _R_CO2D, _R_AGE = (R[c] for c in ("a0", "a1", "a3", "a4", "CO2_d", "culture_age"))
_R_MUP, _R_MUX, _R_OUR, _R_CER = (R[c] for c in ("mu_p", "mu_x", "OUR", "CER"))
_R_YIELD, _R_FAULT, _R_FAILED = R["yield_kg"], R["fault"], R["failed"]

#: integration methods: IndPenSim's classic RK4 at 0.005 h (stable below ~0.0057 h),
#: and adaptive ETDRK4 (Cox & Matthews 2002) with the stiff diagonal treated exactly
RK4, ETDRK4 = 0, 1
METHODS = {"rk4": RK4, "etdrk4": ETDRK4}
RK4_H = 0.005
#: local error tolerance of the adaptive integrator (relative to model.ERR_SCALE);
#: the accuracy/speed trade-off is measured by scripts/bench_sim.py
RTOL = 1e-5


class SimulationError(ValueError):
    """Bad simulation input; the message names it."""


def check_dt_minutes(dt_minutes: float) -> int:
    """Validate a control interval; return it in whole seconds."""
    if not isinstance(dt_minutes, (int, float)) or isinstance(dt_minutes, bool) or not math.isfinite(dt_minutes):
        raise SimulationError(f"control interval {dt_minutes!r} is not a number")
    if dt_minutes <= 0:
        raise SimulationError(f"control interval {dt_minutes} min must be positive")
    if dt_minutes > BATCH_SECONDS / 60:
        raise SimulationError(f"control interval {dt_minutes:g} min is longer than the 230 h batch")
    dt_s = round(dt_minutes * 60)
    if abs(dt_minutes * 60 - dt_s) > 1e-6 or dt_s == 0 or BATCH_SECONDS % dt_s:
        raise SimulationError(f"control interval {dt_minutes} min does not divide the 230 h batch")
    return dt_s


def pensimpy_extra_seconds() -> np.ndarray:
    """Extra integration time per 12-min step of PenSimPy's Python path (its float-arange defect).

    PenSimPy integrates step k over np.arange(t[k-1], t[k] + h, h) with h = 0.2/40 h;
    on about a third of the steps that range has one point too many, so the
    step lasts 0.205 h. Only for reproducing PenSimPy's reference files.
    """
    dt_h = ctl.IND_STEP_H
    t = np.arange(0, BATCH_HOURS + dt_h, dt_h)
    h = dt_h / 40
    pts = np.array([len(np.arange(t[k - 1], t[k] + h, h)) for k in range(1, BATCH_SECONDS // ctl.IND_STEP_S + 1)])
    return np.where(pts > 41, round(h * 3600), 0).astype(np.int64)


# ---------------------------------------------------------------- the kernel
@nb.njit(cache=True, nogil=True)
def _segment_params(p, base, dist, c, st, u, j):
    w = st[ctl.K_DIST]
    d = dist[min(j, dist.shape[0] - 1)]
    p[m.P_MUP] = base[0] + w * d[0]
    p[m.P_MUX] = c[ctl.C_MUX] + w * d[1]
    p[m.P_ALPHA_KLA] = base[2]
    p[m.P_N_CONC_PAA] = base[3]
    p[m.P_PAA_C] = base[4] + w * d[5]
    p[m.P_C_S] = m.C_S_NOMINAL + w * d[2]
    p[m.P_C_OIL] = m.C_OIL_NOMINAL + w * d[3]
    p[m.P_ABC] = m.ABC_NOMINAL + w * d[4]
    p[m.P_TCIN] = m.TCIN_NOMINAL + w * d[6]
    p[m.P_O2_IN] = m.O2_IN_NOMINAL + w * d[7]
    p[m.P_FS] = u[ctl.U_FS]
    p[m.P_FOIL] = u[ctl.U_FOIL]
    p[m.P_FG] = u[ctl.U_FG]
    p[m.P_PRESSURE] = u[ctl.U_PRESSURE]
    p[m.P_DISCHARGE] = u[ctl.U_DISCHARGE]
    p[m.P_FW] = u[ctl.U_FW]
    p[m.P_FPAA] = u[ctl.U_FPAA]
    p[m.P_FA] = u[ctl.U_FA]
    p[m.P_FB] = u[ctl.U_FB]
    p[m.P_FC] = u[ctl.U_FC]
    p[m.P_FH] = u[ctl.U_FH]
    p[m.P_W_PAA] = 1.0
    p[m.P_W_CO2] = 1.0


@nb.njit(cache=True, nogil=True)
def _rk4(t0, t1, y, p, work):
    n_sub = max(1, int(math.ceil((t1 - t0) / RK4_H - 1e-9)))
    h = (t1 - t0) / n_sub
    k1, k2, k3, k4, yt, dg = work[0], work[1], work[2], work[3], work[4], work[9]
    n = y.shape[0]
    kc = np.empty(m.N_CONSTS)
    m.segment_constants(p, kc)
    t = t0
    for _ in range(n_sub):
        m.rhs_k(t, y, p, kc, k1, dg, False)
        for i in range(n):
            yt[i] = y[i] + 0.5 * h * k1[i]
        m.rhs_k(t + 0.5 * h, yt, p, kc, k2, dg, False)
        for i in range(n):
            yt[i] = y[i] + 0.5 * h * k2[i]
        m.rhs_k(t + 0.5 * h, yt, p, kc, k3, dg, False)
        for i in range(n):
            yt[i] = y[i] + h * k3[i]
        m.rhs_k(t + h, yt, p, kc, k4, dg, False)
        for i in range(n):
            y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        t += h


# 1/j! for the Taylor series of phi_1..3 on |z| < 1 (13 terms: truncation < 1e-16)
_INV_FACT = np.array([1.0 / math.factorial(j) for j in range(20)])


@nb.njit(cache=True, nogil=True)
def _etd_coeffs(h, dg, e2, q, e1, c1, c2, c3):
    """Per stiff state: e^{z/2}, (h/2) phi1(z/2), e^z and the ETDRK4 weights, z = h lambda <= 0."""
    for j in range(m.N_STIFF):
        z = h * dg[j]
        if z > -1.0:
            # phi_k(x) = sum_i x^i / (i + k)!, in Horner form (no cancellation near 0)
            zh = 0.5 * z
            p1h = 0.0
            p1 = 0.0
            p2 = 0.0
            p3 = 0.0
            for i in range(12, -1, -1):
                p1h = p1h * zh + _INV_FACT[i + 1]
                p1 = p1 * z + _INV_FACT[i + 1]
                p2 = p2 * z + _INV_FACT[i + 2]
                p3 = p3 * z + _INV_FACT[i + 3]
            ez2 = 1.0 + zh * p1h
            ez = 1.0 + z * p1
        else:
            ez2 = math.exp(0.5 * z)
            ez = ez2 * ez2
            p1h = (ez2 - 1.0) / (0.5 * z)
            p1 = (ez - 1.0) / z
            p2 = (ez - 1.0 - z) / (z * z)
            p3 = (ez - 1.0 - z - 0.5 * z * z) / (z * z * z)
        e2[j] = ez2
        q[j] = 0.5 * h * p1h
        e1[j] = ez
        c1[j] = h * (p1 - 3.0 * p2 + 4.0 * p3)
        c2[j] = h * 2.0 * (p2 - 2.0 * p3)
        c3[j] = h * (4.0 * p3 - p2)


@nb.njit(cache=True, nogil=True)
def _etdrk4(t0, t1, y, p, work, integ, rtol):
    """Adaptive ETDRK4 over (t0, t1]: the stiff states' diagonal Jacobian is the linear part.

    Cox & Matthews' ETDRK4; every other state reduces exactly to classic RK4.
    The local error is estimated FSAL-style against the embedded third-order
    solution that replaces the last stage by f(y_new) (for RK4: h/6 (k4 - k5)),
    measured against rtol x ERR_SCALE; a step whose estimate is not finite is
    rejected like an inaccurate one. integ = [last step size, RHS evaluations].
    """
    f0, fa, fb, fc, ya, yb, yc, y1, f1, nn = (work[0], work[1], work[2], work[3], work[4], work[5], work[6],
                                               work[7], work[10], work[11])
    dg = work[9]
    dg1 = work[12]
    n = y.shape[0]
    ns = m.N_STIFF
    stiff = m.STIFF
    inv_tol = np.empty(n)
    for i in range(n):
        inv_tol[i] = 1.0 / (rtol * m.ERR_SCALE[i])
    e2 = np.empty(ns)
    q = np.empty(ns)
    e1 = np.empty(ns)
    c1 = np.empty(ns)
    c2 = np.empty(ns)
    c3 = np.empty(ns)
    h = integ[0]
    if not (h > 0.0):
        h = 0.01
    kc = np.empty(m.N_CONSTS)
    m.segment_constants(p, kc)
    t = t0
    m.rhs_k(t, y, p, kc, f0, dg, True)
    nfe = 1
    n_try = 0
    while t < t1 - 1e-12:
        last = False
        if t + h >= t1 - 1e-9:
            h_use = t1 - t
            last = True
        else:
            h_use = h
        for j in range(ns):
            if dg[j] > 0.0:
                dg[j] = 0.0
        _etd_coeffs(h_use, dg, e2, q, e1, c1, c2, c3)
        for i in range(n):
            ya[i] = y[i] + 0.5 * h_use * f0[i]
        for j in range(ns):
            i = stiff[j]
            nn[j] = f0[i] - dg[j] * y[i]
            ya[i] = e2[j] * y[i] + q[j] * nn[j]
        m.rhs_k(t + 0.5 * h_use, ya, p, kc, fa, dg1, False)
        for i in range(n):
            yb[i] = y[i] + 0.5 * h_use * fa[i]
        for j in range(ns):
            i = stiff[j]
            yb[i] = e2[j] * y[i] + q[j] * (fa[i] - dg[j] * ya[i])
        m.rhs_k(t + 0.5 * h_use, yb, p, kc, fb, dg1, False)
        for i in range(n):
            yc[i] = y[i] + h_use * fb[i]
        for j in range(ns):
            i = stiff[j]
            yc[i] = e2[j] * ya[i] + q[j] * (2.0 * (fb[i] - dg[j] * yb[i]) - nn[j])
        m.rhs_k(t + h_use, yc, p, kc, fc, dg1, False)
        for i in range(n):
            y1[i] = y[i] + h_use / 6.0 * (f0[i] + 2.0 * fa[i] + 2.0 * fb[i] + fc[i])
        for j in range(ns):
            i = stiff[j]
            y1[i] = (e1[j] * y[i] + c1[j] * nn[j] + c2[j] * ((fa[i] - dg[j] * ya[i]) + (fb[i] - dg[j] * yb[i]))
                     + c3[j] * (fc[i] - dg[j] * yc[i]))
        nfe += 3
        bad = False
        err = 0.0
        if not bad:
            m.rhs_k(t + h_use, y1, p, kc, f1, dg1, True)
            nfe += 1
            for i in range(n):
                a = abs(h_use / 6.0 * (fc[i] - f1[i])) * inv_tol[i]
                if a > err:
                    err = a
            for j in range(ns):
                i = stiff[j]
                a = abs(c3[j] * ((fc[i] - dg[j] * yc[i]) - (f1[i] - dg[j] * y1[i]))) * inv_tol[i]
                if a > err:
                    err = a
            if not math.isfinite(err):
                bad = True
        n_try += 1
        if bad or err > 1.0:
            if n_try > 10000 or h_use < 1e-10:
                for i in range(n):
                    y[i] = np.nan
                break
            h = h_use * (0.25 if bad else max(0.2, 0.9 * err ** -0.25))
            continue
        # accept: y <- y1, and the end-point evaluation is the next step's first
        for i in range(n):
            y[i] = y1[i]
            f0[i] = f1[i]
        for j in range(ns):
            dg[j] = dg1[j]
        t = t1 if last else t + h_use
        fac = 5.0 if err < 1e-4 else min(5.0, 0.9 * err ** -0.25)
        if not last or h_use >= h:
            h = h_use * fac
    integ[0] = h
    integ[1] += nfe


@nb.njit(cache=True, nogil=True)
def _fail(y, row):
    for i in range(row.shape[0]):
        row[i] = np.nan
    row[_R_FAILED] = 1.0
    y[m.V] = np.nan


@nb.njit(cache=True, nogil=True)
def _end_loop_step(j, y, c, mu_ring, u):
    """End of IndPenSim step j + 1: its numerical guards and the loops' memory."""
    for i in range(m.N_FLOORED):
        if y[i] <= 0.0:
            y[i] = 0.001
    if y[m.DO2] < 2.0:
        y[m.DO2] = 1.0
    mu_ring[j % mu_ring.shape[0]] = y[m.MUX_INT] / ctl.IND_STEP_H
    ctl.remember(c, u[ctl.U_FPAA], -math.log10(y[m.H]), y[m.T], y[m.PAA], j == 0)


@nb.njit(cache=True, nogil=True)
def _write_row(y, acc, mu_p_acc, mu_x_acc, vp_prev, fault, dt_s, row):
    """The record row at the end of a control step."""
    dt_h = dt_s / 3600.0
    row[_R_S] = y[m.S]
    row[_R_DO2] = y[m.DO2]
    row[_R_X] = y[m.A0] + y[m.A1] + y[m.A3] + y[m.A4]
    row[_R_P] = y[m.P]
    row[_R_V] = y[m.V]
    row[_R_WT] = y[m.WT]
    row[_R_PH] = -math.log10(y[m.H])
    row[_R_T] = y[m.T]
    for i in range(ctl.N_APPLIED):  # time-averaged over the step (equal to the held value at 12 min)
        row[_R_U0 + i] = acc[i] / dt_s
    row[_R_CO2OUT] = y[m.CO2OUT]
    row[_R_O2] = y[m.O2]
    row[_R_PAA] = y[m.PAA]
    row[_R_NH3] = y[m.NH3]
    row[_R_VISC] = y[m.VISC]
    row[_R_A0] = y[m.A0]
    row[_R_A1] = y[m.A1]
    row[_R_A3] = y[m.A3]
    row[_R_A4] = y[m.A4]
    row[_R_CO2D] = y[m.CO2D]
    row[_R_AGE] = y[m.AGE]
    row[_R_MUP] = mu_p_acc / dt_h
    row[_R_MUX] = mu_x_acc / dt_h
    # off-gas OUR and CER as IndPenSim logs them
    o2_air = 0.204
    o2, co2 = y[m.O2], y[m.CO2OUT]
    fg = row[_R_U0 + ctl.U_FG]
    row[_R_OUR] = 1.4285714285714286 * fg * (o2_air - o2 * (0.7902 / (1.0 - o2 - co2 / 100.0)))
    row[_R_CER] = 1.9642857142857144 * fg * (0.0065 * co2 * (0.7902 / (1.0 - o2_air - co2 / 100.0) - 0.0330))
    # penicillin gained: in the broth plus what the discharge carried out (IndPenSim's bookkeeping)
    row[_R_YIELD] = (y[m.V] * y[m.P] - vp_prev + row[_R_U0 + ctl.U_DISCHARGE] * y[m.P] * dt_h) / 1000.0
    row[_R_FAULT] = fault
    row[_R_FAILED] = 0.0


@nb.njit(cache=True, nogil=True)
def _step_one(k, dt_s, extra, method, rtol, y, c, mu_ring, integ, base, dist, st, u_in, paa_meas,
              row, p, work):
    """Advance one batch by control step k (1-based) under held inputs u_in; write its row.

    The step is integrated in segments bounded by the control grid and the
    loops' 12-min clock: at every tick the loops act and the guards apply.
    """
    if not math.isfinite(y[m.V]):  # failed in an earlier step
        _fail(y, row)
        return
    u = work[8, :ctl.N_APPLIED]
    acc = work[8, ctl.N_APPLIED:2 * ctl.N_APPLIED]
    for i in range(ctl.N_APPLIED):
        acc[i] = 0.0
    if paa_meas == paa_meas:
        c[ctl.C_PAA0] = paa_meas  # the PAA loop sees this estimate instead of the truth
    vp_prev = y[m.V] * y[m.P]
    mu_p_acc = 0.0
    mu_x_acc = 0.0
    fault = 0
    tick = ctl.IND_STEP_S
    s = (k - 1) * dt_s
    t1 = k * dt_s
    while s < t1:
        j = s // tick                      # IndPenSim step j + 1 spans (j, j + 1] ticks
        e = min(t1, (j + 1) * tick)
        if s == j * tick:
            ctl.growth_cap(c, mu_ring, j + 1)
            ctl.loop_outputs(c, st, j + 1)
            y[m.MUP_INT] = 0.0
            y[m.MUX_INT] = 0.0
        fault |= ctl.applied_inputs(u_in, c, st, j + 1, u)
        _segment_params(p, base, dist, c, st, u, j)
        mup0 = y[m.MUP_INT]
        mux0 = y[m.MUX_INT]
        t_b = e + (extra[j] if e == (j + 1) * tick and j < extra.shape[0] else 0)
        if method == RK4:
            _rk4(s / 3600.0, t_b / 3600.0, y, p, work)
            integ[1] += 4 * max(1, int(math.ceil((t_b - s) / 3600.0 / RK4_H - 1e-9)))
        else:
            _etdrk4(s / 3600.0, t_b / 3600.0, y, p, work, integ, rtol)
        ok = y[m.H] > 0.0
        for i in range(m.N_STATES):
            if not math.isfinite(y[i]):
                ok = False
        if not ok:
            _fail(y, row)
            return
        mu_p_acc += y[m.MUP_INT] - mup0
        mu_x_acc += y[m.MUX_INT] - mux0
        for i in range(ctl.N_APPLIED):
            acc[i] += u[i] * (e - s)
        if e == (j + 1) * tick:
            _end_loop_step(j, y, c, mu_ring, u)
        s = e

    _write_row(y, acc, mu_p_acc, mu_x_acc, vp_prev, fault, dt_s, row)


@nb.njit(cache=True, parallel=True)
def _step_kernel(k, dt_s, EXTRA, method, rtol, Y, C, MU, INTEG, BASE, DIST, ST, U, PAA_MEAS, ROWS):
    for b in nb.prange(Y.shape[0]):
        p = np.empty(m.N_PARAMS)
        work = np.empty((13, m.N_STATES))
        _step_one(k, dt_s, EXTRA, method, rtol, Y[b], C[b], MU[b], INTEG[b], BASE[b], DIST[b], ST[b], U[b],
                  PAA_MEAS[b], ROWS[b], p, work)


@nb.njit(cache=True, parallel=True)
def _run_kernel(k0, dt_s, EXTRA, method, rtol, Y, C, MU, INTEG, BASE, DIST, ST, UTAB, REC):
    for b in nb.prange(Y.shape[0]):
        p = np.empty(m.N_PARAMS)
        work = np.empty((13, m.N_STATES))
        for s in range(UTAB.shape[1]):
            _step_one(k0 + s, dt_s, EXTRA, method, rtol, Y[b], C[b], MU[b], INTEG[b], BASE[b], DIST[b],
                      ST[b], UTAB[b, s], np.nan, REC[b, s], p, work)


# ---------------------------------------------------------------- Python side
#: the bounds of the manipulated inputs, in the order of control.MANIPULATED
_U_LO = np.array([BOUNDS[name][0] for name in ctl.MANIPULATED])
_U_HI = np.array([BOUNDS[name][1] for name in ctl.MANIPULATED])

@dataclass
class Settings:
    """Per-batch plant settings (loops and faults); scalars apply to every batch."""

    fault: int | np.ndarray = 0
    paa_control: bool | np.ndarray = True
    paa_setpoint: float | np.ndarray = ctl.PAA_SETPOINT
    T_setpoint: float | np.ndarray = ctl.T_SETPOINT
    pH_setpoint: float | np.ndarray = ctl.PH_SETPOINT
    disturbances: bool | np.ndarray = True

    def array(self, n: int) -> np.ndarray:
        """The (n, N_SETTINGS) array the kernel reads."""
        st = np.empty((n, ctl.N_SETTINGS))
        fault = np.broadcast_to(np.asarray(self.fault), (n,))
        if np.any((fault < 0) | (fault > 8)) or np.any(fault != np.round(fault)):
            raise SimulationError(f"fault must be an integer 0..8 (got {sorted(set(fault.tolist()))})")
        st[:, ctl.K_FAULT] = fault
        st[:, ctl.K_PAA_CTRL] = np.broadcast_to(np.asarray(self.paa_control, dtype=float), (n,))
        st[:, ctl.K_PAA_SP] = np.broadcast_to(np.asarray(self.paa_setpoint, dtype=float), (n,))
        st[:, ctl.K_T_SP] = np.broadcast_to(np.asarray(self.T_setpoint, dtype=float), (n,))
        st[:, ctl.K_PH_SP] = np.broadcast_to(np.asarray(self.pH_setpoint, dtype=float), (n,))
        st[:, ctl.K_DIST] = np.broadcast_to(np.asarray(self.disturbances, dtype=float), (n,))
        if not np.all(np.isfinite(st)):
            raise SimulationError("plant settings must be finite")
        return st


class Engine:
    """Many IndPenSim batches advancing together, step by step or whole-batch.

    ``reset(seeds)`` seeds every batch; ``step(u)`` applies the manipulated
    inputs ``u`` (batches x 7, in the order of ``control.MANIPULATED``) over one
    control interval and returns the recorded row of every batch.
    """

    def __init__(self, dt_minutes: float = 12.0, method: str = "etdrk4", rtol: float = RTOL,
                 timing: str = "exact") -> None:
        self.dt_s = check_dt_minutes(dt_minutes)
        self.dt_h = self.dt_s / 3600.0
        self.n_steps = BATCH_SECONDS // self.dt_s
        if method not in METHODS:
            raise SimulationError(f"unknown integration method {method!r} (choose {', '.join(METHODS)})")
        self.method = METHODS[method]
        if not (isinstance(rtol, (int, float)) and math.isfinite(rtol) and 0 < rtol < 1):
            raise SimulationError(f"rtol must be a number in (0, 1) (got {rtol!r})")
        self.rtol = float(rtol)
        if timing == "exact":
            self.extra = np.zeros(BATCH_SECONDS // ctl.IND_STEP_S, dtype=np.int64)
        elif timing == "pensimpy":
            if self.dt_s != ctl.IND_STEP_S:
                raise SimulationError("timing='pensimpy' reproduces PenSimPy's 12-min steps only")
            self.extra = pensimpy_extra_seconds()
        else:
            raise SimulationError(f"unknown timing {timing!r} (choose exact or pensimpy)")
        self.k = 0
        self.seeds = np.zeros(0, dtype=np.int64)

    # ---- setup
    def reset(self, seeds, settings: Settings | None = None) -> np.ndarray:
        """Seed every batch; return the t = 0 rows (batches x N_RECORD)."""
        seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
        if seeds.ndim != 1 or seeds.size == 0:
            raise SimulationError("give at least one seed")
        n = seeds.size
        self.seeds = seeds
        self.settings = (settings or Settings()).array(n)
        sd = [seeded(int(s)) for s in seeds]
        self.Y = np.stack([s.y0 for s in sd])
        self.BASE = np.stack([s.base for s in sd])
        self.DIST = np.stack([s.dist for s in sd])
        self.C = np.zeros((n, ctl.N_CTRL))
        ph0 = -np.log10(self.Y[:, m.H])
        for i, v in ((ctl.C_PH0, ph0), (ctl.C_PH1, ph0), (ctl.C_PH2, ph0)):
            self.C[:, i] = v
        for i in (ctl.C_T0, ctl.C_T1, ctl.C_T2):
            self.C[:, i] = self.Y[:, m.T]
        # IndPenSim's PAA history starts empty (zero); the loop starts at 10 h anyway
        self.C[:, ctl.C_MUX] = self.BASE[:, 1]
        self.MU = np.zeros((n, ctl.GROWTH_CAP_WINDOW))
        self.INTEG = np.zeros((n, 2))  # last adaptive step size (h), RHS evaluations
        self.k = 0
        return self.initial_rows()

    def initial_rows(self) -> np.ndarray:
        """The t = 0 record rows: the seeded state, no inputs (NaN), zero yield."""
        Y = self.Y
        rows = np.zeros((Y.shape[0], N_RECORD))
        rows[:, _R_S] = Y[:, m.S]
        rows[:, _R_DO2] = Y[:, m.DO2]
        rows[:, _R_X] = Y[:, m.A0] + Y[:, m.A1] + Y[:, m.A3] + Y[:, m.A4]
        rows[:, _R_P] = Y[:, m.P]
        rows[:, _R_V] = Y[:, m.V]
        rows[:, _R_WT] = Y[:, m.WT]
        rows[:, _R_PH] = -np.log10(Y[:, m.H])
        rows[:, _R_T] = Y[:, m.T]
        rows[:, _R_CO2OUT] = Y[:, m.CO2OUT]
        rows[:, _R_O2] = Y[:, m.O2]
        rows[:, _R_PAA] = Y[:, m.PAA]
        rows[:, _R_NH3] = Y[:, m.NH3]
        rows[:, _R_VISC] = Y[:, m.VISC]
        rows[:, _R_A0] = Y[:, m.A0]
        rows[:, _R_A1] = Y[:, m.A1]
        rows[:, _R_CO2D] = Y[:, m.CO2D]
        rows[:, _R_U0:_R_U0 + ctl.N_APPLIED] = np.nan  # no input has acted yet
        rows[:, _R_MUX] = np.nan
        rows[:, _R_MUP] = np.nan
        rows[:, _R_OUR] = np.nan
        rows[:, _R_CER] = np.nan
        return rows

    def make_nominal(self, base=NOMINAL_BASE) -> None:
        """Forget what the seeds fixed beyond the current state: every batch's parameters at ``base`` (the
        population's means ``NOMINAL_BASE`` unless given, e.g. a filter's estimates; 5 or batches x 5) and no
        disturbances from here on; IndPenSim's growth cap, once it has acted, stays (it is the culture's
        measured growth rate, not a parameter)."""
        uncapped = self.C[:, ctl.C_MUX] == self.BASE[:, 1]
        self.BASE[:] = base
        self.C[uncapped, ctl.C_MUX] = self.BASE[uncapped, 1]
        self.DIST[:] = 0.0

    def make_estimated(self, y, base) -> None:
        """Every batch's state replaced by an estimate ``y`` (``N_STATES`` or batches x ``N_STATES``, e.g. a
        filter's) and its parameters by ``base``, no disturbances from here on (as ``make_nominal``)."""
        self.make_nominal(base)
        self.Y[:] = y

    def clone(self, copies: int, batch: int = 0) -> Engine:
        """An engine of `copies` identical copies of one batch's current plant (a perfect model of it)."""
        c = Engine.__new__(Engine)
        c.__dict__.update({k: v for k, v in self.__dict__.items()
                           if k not in ("Y", "C", "MU", "INTEG", "BASE", "DIST", "settings", "seeds")})
        for name in ("Y", "C", "MU", "INTEG", "BASE", "DIST", "settings"):
            setattr(c, name, np.repeat(getattr(self, name)[batch:batch + 1], copies, axis=0).copy())
        c.seeds = np.repeat(self.seeds[batch:batch + 1], copies)
        return c

    # ---- advancing
    def _check_u(self, u: np.ndarray, n_steps: int | None = None) -> np.ndarray:
        n = self.Y.shape[0]
        shape = (n, 7) if n_steps is None else (n, n_steps, 7)
        u = np.asarray(u, dtype=np.float64)
        if u.shape != shape:
            try:
                u = np.broadcast_to(u, shape)
            except ValueError:
                raise SimulationError(f"inputs have shape {u.shape}, expected {shape}") from None
        if not np.isfinite(u).all():
            raise SimulationError("manipulated inputs contain NaN or infinite values")
        if (u < _U_LO).any() or (u > _U_HI).any():
            bad = [name for j, name in enumerate(ctl.MANIPULATED)
                   if np.any(u[..., j] < _U_LO[j]) or np.any(u[..., j] > _U_HI[j])]
            raise SimulationError(f"manipulated inputs out of bounds: {', '.join(bad)}")
        return np.ascontiguousarray(u)

    def step(self, u, paa_measurement=None) -> np.ndarray:
        """Advance every batch one control step under inputs u; return the new rows.

        ``paa_measurement`` (batches,) replaces the true PAA seen by the PAA loop
        (e.g. a Raman-based estimate); NaN entries fall back to the truth.
        """
        if self.k >= self.n_steps:
            raise SimulationError("the batch is over: reset() first")
        u = self._check_u(u)
        n = self.Y.shape[0]
        if paa_measurement is None:
            meas = np.full(n, np.nan)              # the loop sees the truth
        else:
            meas = np.ascontiguousarray(paa_measurement, dtype=np.float64)
            if meas.shape != (n,):
                raise SimulationError(f"paa_measurement has shape {meas.shape}, expected ({n},)")
        rows = np.zeros((n, N_RECORD))
        self.k += 1
        _step_kernel(self.k, self.dt_s, self.extra, self.method, self.rtol, self.Y, self.C,
                     self.MU, self.INTEG, self.BASE, self.DIST, self.settings, u, meas, rows)
        return rows

    def run(self, utab) -> np.ndarray:
        """Run the remaining steps under input tables (batches x steps x 7); return all rows."""
        n_left = self.n_steps - self.k
        utab = self._check_u(utab, n_left)
        n = self.Y.shape[0]
        rec = np.zeros((n, n_left, N_RECORD))
        _run_kernel(self.k + 1, self.dt_s, self.extra, self.method, self.rtol, self.Y, self.C,
                    self.MU, self.INTEG, self.BASE, self.DIST, self.settings, utab, rec)
        self.k = self.n_steps
        return rec



# ---------------------------------------------------------------- open-loop propagation
@nb.njit(cache=True, parallel=True)
def _propagate_kernel(t0, t1, Y, P, rtol, OK):
    for i in nb.prange(Y.shape[0]):
        work = np.empty((13, m.N_STATES))
        integ = np.zeros(2)
        y = Y[i]
        _etdrk4(t0, t1, y, P[i], work, integ, rtol)
        ok = True
        for j in range(m.N_STATES):
            if not math.isfinite(y[j]):
                ok = False
        OK[i] = ok


def propagate(y: np.ndarray, params: np.ndarray, t0_h: float, t1_h: float, rtol: float = 1e-4) -> np.ndarray:
    """Integrate states (n x 33) open loop from t0 to t1 under fixed parameters (n x N_PARAMS), in place.

    No loops and no guards act: this is the model a state estimator propagates
    with the logged inputs. Returns a boolean mask of rows that stayed finite.
    """
    ok = np.zeros(y.shape[0], dtype=np.bool_)
    _propagate_kernel(float(t0_h), float(t1_h), y, params, rtol, ok)
    return ok


def nominal_params(base: np.ndarray, u: np.ndarray, switch_width: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Parameter rows (n x N_PARAMS) with seeded/estimated base (n x 5) and applied inputs (n x 11), no disturbance.

    ``switch_width`` widens the PAA and dissolved-CO2 inhibition switches (1 = IndPenSim's).
    """
    n = base.shape[0]
    p = np.empty((n, m.N_PARAMS))
    p[:, m.P_W_PAA] = switch_width[0]
    p[:, m.P_W_CO2] = switch_width[1]
    p[:, m.P_MUP] = base[:, 0]
    p[:, m.P_MUX] = base[:, 1]
    p[:, m.P_ALPHA_KLA] = base[:, 2]
    p[:, m.P_N_CONC_PAA] = base[:, 3]
    p[:, m.P_PAA_C] = base[:, 4]
    p[:, m.P_C_S] = m.C_S_NOMINAL
    p[:, m.P_C_OIL] = m.C_OIL_NOMINAL
    p[:, m.P_ABC] = m.ABC_NOMINAL
    p[:, m.P_TCIN] = m.TCIN_NOMINAL
    p[:, m.P_O2_IN] = m.O2_IN_NOMINAL
    for j, k in ((ctl.U_FS, m.P_FS), (ctl.U_FOIL, m.P_FOIL), (ctl.U_FG, m.P_FG), (ctl.U_PRESSURE, m.P_PRESSURE),
                 (ctl.U_DISCHARGE, m.P_DISCHARGE), (ctl.U_FW, m.P_FW), (ctl.U_FPAA, m.P_FPAA), (ctl.U_FA, m.P_FA),
                 (ctl.U_FB, m.P_FB), (ctl.U_FC, m.P_FC), (ctl.U_FH, m.P_FH)):
        p[:, k] = u[:, j]
    return p
