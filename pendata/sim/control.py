"""IndPenSim's feedback loops and fault modes, as numba functions of one batch.

The plant's own loops run on IndPenSim's 12-min clock, whatever the control
interval of the recipe or agent that sets the manipulated inputs: pH by
acid/base (PID), temperature by cooling/heating water (PID), optionally PAA by
its feed (PI, the PAT loop), and the cap on the biomass growth rate after a
long decline. They belong to the plant (its regulatory layer), so the plant is
the same at any control interval; their gains are tuned for that clock and go
unstable at a 1-h sample time. Faults override inputs inside IndPenSim's fixed
windows of 12-min steps.
"""
from __future__ import annotations

import numba as nb
import numpy as np

# ---------------------------------------------------------------- input layout
#: the manipulated inputs a recipe or an agent sets (IndPenSim's SBC inputs)
MANIPULATED = ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw", "Fpaa")
#: every input applied to the plant in a step: manipulated, then loop outputs
APPLIED = MANIPULATED + ("Fa", "Fb", "Fc", "Fh")
(U_FS, U_FOIL, U_FG, U_PRESSURE, U_DISCHARGE, U_FW, U_FPAA,
 U_FA, U_FB, U_FC, U_FH) = range(len(APPLIED))
N_APPLIED = len(APPLIED)

# ------------------------------------------------------- per-batch loop memory
# Measured pH, T and PAA of the current and the two previous samples, the loop
# outputs of the current 12-min loop step, the last applied PAA feed, the PAA
# loop's command (NaN while it is off) and the (possibly capped) growth rate.
(C_PH0, C_PH1, C_PH2, C_T0, C_T1, C_T2, C_PAA0, C_PAA1,
 C_FA, C_FB, C_FC, C_FH, C_FPAA, C_FPAA_CMD, C_MUX) = range(15)
N_CTRL = 15

# --------------------------------------------------------- per-batch settings
(K_FAULT, K_PAA_CTRL, K_PAA_SP, K_T_SP, K_PH_SP, K_DIST) = range(6)
N_SETTINGS = 6

FAULT_NAMES = {
    0: "none", 1: "aeration", 2: "back pressure", 3: "substrate feed", 4: "base flow",
    5: "coolant flow", 6: "all of 1-5", 7: "temperature sensor drift", 8: "pH sensor drift",
}

T_SETPOINT = 298.0
PH_SETPOINT = 6.5
PAA_SETPOINT = 1200.0
PAA_LOOP_START_H = 10.0
#: the PAA loop's PI: gain per g/L of error, integral time (h), the feed's ceiling (L/h)
PAA_KP = 0.1
PAA_TI_H = 0.5
PAA_FEED_MAX = 150.0
#: IndPenSim's step: the loops' clock and the unit of its fault windows
IND_STEP_H = 0.2
IND_STEP_S = 720
#: the growth-rate cap looks back over 65 loop steps (13 h)
GROWTH_CAP_WINDOW = 65


@nb.njit(cache=True, nogil=True)
def pid(u_prev: float, ek: float, ek1: float, yk: float, yk1: float, yk2: float,
        u_min: float, u_max: float, kp: float, ti: float, td: float, h: float) -> float:
    """Velocity-form PID of IndPenSim (derivative on the measurement), saturated."""
    p_term = ek - ek1
    i_term = ek * h / ti if ti > 1e-7 else 0.0
    d_term = -td / h * (yk - 2.0 * yk1 + yk2) if td > 0.001 else 0.0
    u = u_prev + kp * (p_term + i_term + d_term)
    if u > u_max:
        u = u_max
    if u < u_min:
        u = u_min
    return u


@nb.njit(cache=True, nogil=True)
def _in(k12: float, lo: float, hi: float) -> bool:
    # windows are inclusive on IndPenSim's step index; k12 is t/0.2 h
    return lo - 1e-9 <= k12 <= hi + 1e-9


@nb.njit(cache=True, nogil=True)
def sensor_drift(k12: float, size: float) -> float:
    """Sensor-drift fault: zero to step 200, a ramp to `size` at step 800, then held."""
    if k12 <= 200.0:
        return 0.0
    if k12 >= 800.0:
        return size
    return size * (k12 - 200.0) / 600.0


@nb.njit(cache=True, nogil=True)
def loop_outputs(c: np.ndarray, st: np.ndarray, k12: int) -> None:
    """Run the plant's loops at the start of IndPenSim step k12 (its 12-min clock).

    Writes the acid, base, cooling and heating flows, and the PAA loop's
    command, into the loop memory c; they hold until the next loop step.
    """
    fault = int(st[K_FAULT])
    h = IND_STEP_H

    # ---- pH loop: base when pH is low, acid when it is high
    ph_sensor = sensor_drift(k12, 0.1) if fault == 8 else 0.0
    ph_sp = st[K_PH_SP]
    ph_err = ph_sp - c[C_PH0] + ph_sensor
    if k12 <= 2:
        ph_err1 = ph_err
    else:
        # IndPenSim (MATLAB fctrl_indpensim, kept in PenSimPy) omits the
        # set-point from the previous error; part of the published model.
        ph_err1 = -c[C_PH1] + ph_sensor
    if ph_err >= -0.05:
        fb = pid(c[C_FB], ph_err, ph_err1, c[C_PH0], c[C_PH1], c[C_PH2], 0.0, 225.0, 8e-2, 4.0e-5, 8.0, h)
        fa = 0.0
    else:
        fa = pid(c[C_FA], ph_err, ph_err1, c[C_PH0], c[C_PH1], c[C_PH2], 0.0, 225.0, 8e-2, 12.5, 0.125, h)
        fb = c[C_FB] * 0.5

    # ---- temperature loop: cooling water, heating water below the set-point
    t_sensor = sensor_drift(k12, 0.4) if fault == 7 else 0.0
    t_sp = st[K_T_SP]
    t_err = t_sp - c[C_T0] + t_sensor
    t_err1 = t_err if k12 <= 2 else t_sp - c[C_T1] + t_sensor
    if t_err <= 0.05:
        fc = pid(c[C_FC], t_err, t_err1, c[C_T0], c[C_T1], c[C_T2], 0.0, 1.5e3, -300.0, 1.6, 0.005, h)
        fh = c[C_FH] * 0.1
    else:
        # IndPenSim starts the heating PID from the previous *cooling* flow
        fh = pid(c[C_FC], t_err, t_err1, c[C_T0], c[C_T1], c[C_T2], 0.0, 1.5e3, 50.0, 0.050, 1.0, h)
        fc = c[C_FC] * 0.3
    if fc < 1e-4:
        fc = 1e-4
    if fh < 1e-4:
        fh = 1e-4

    # ---- faults on the loop outputs (PenSimPy numbering)
    if fault == 4 or fault == 6:
        if _in(k12, 400, 420):
            fb = 5.0
        if _in(k12, 700, 800):
            fb = 10.0
    if fault == 5 or fault == 6:
        if _in(k12, 350, 450):
            fc = 2.0
        if _in(k12, 1200, 1350):
            fc = 10.0

    # ---- PAA loop (IndPenSim's PAT control): PI on the PAA measurement
    cmd = np.nan
    if st[K_PAA_CTRL] > 0.5 and k12 * IND_STEP_H >= PAA_LOOP_START_H - 1e-9:
        e = st[K_PAA_SP] - c[C_PAA0]
        e1 = e if k12 <= 2 else st[K_PAA_SP] - c[C_PAA1]
        cmd = pid(c[C_FPAA], e, e1, 0.0, 0.0, 0.0, 0.0, PAA_FEED_MAX, PAA_KP, PAA_TI_H, 0.0, h)

    c[C_FA] = fa
    c[C_FB] = fb
    c[C_FC] = fc
    c[C_FH] = fh
    c[C_FPAA_CMD] = cmd


@nb.njit(cache=True, nogil=True)
def applied_inputs(um: np.ndarray, c: np.ndarray, st: np.ndarray, k12: int, u: np.ndarray) -> int:
    """Inputs acting during IndPenSim step k12: the held manipulated inputs um with
    fault overrides and the PAA loop's command, then the loop outputs.

    Returns 1 when a fault is active in step k12, else 0.
    """
    for i in range(7):
        u[i] = um[i]
    fault = int(st[K_FAULT])
    active = 1 if fault == 7 or fault == 8 else 0
    if fault == 1 or fault == 6:
        if _in(k12, 100, 120) or _in(k12, 500, 550):
            u[U_FG] = 20.0
            active = 1
    if fault == 2 or fault == 6:
        if _in(k12, 500, 520) or _in(k12, 1000, 1200):
            u[U_PRESSURE] = 2.0
            active = 1
    if fault == 3 or fault == 6:
        if _in(k12, 100, 150):
            u[U_FS] = 2.0
            active = 1
        if _in(k12, 380, 460) or _in(k12, 1000, 1070):
            u[U_FS] = 20.0
            active = 1
    if fault == 4 or fault == 6:
        if _in(k12, 400, 420) or _in(k12, 700, 800):
            active = 1
    if fault == 5 or fault == 6:
        if _in(k12, 350, 450) or _in(k12, 1200, 1350):
            active = 1
    cmd = c[C_FPAA_CMD]
    if cmd == cmd:
        u[U_FPAA] = cmd
    u[U_FA] = c[C_FA]
    u[U_FB] = c[C_FB]
    u[U_FC] = c[C_FC]
    u[U_FH] = c[C_FH]
    return active


@nb.njit(cache=True, nogil=True)
def remember(c: np.ndarray, fpaa: float, ph: float, temp: float, paa: float, first: bool) -> None:
    """Record the measurements at the end of a loop step, and the PAA feed that acted."""
    if first:
        # IndPenSim's histories start from the first completed step, not from t = 0
        c[C_PH0] = ph
        c[C_PH1] = ph
        c[C_PH2] = ph
        c[C_T0] = temp
        c[C_T1] = temp
        c[C_T2] = temp
        c[C_PAA0] = paa
        c[C_PAA1] = paa
    else:
        c[C_PH2] = c[C_PH1]
        c[C_PH1] = c[C_PH0]
        c[C_PH0] = ph
        c[C_T2] = c[C_T1]
        c[C_T1] = c[C_T0]
        c[C_T0] = temp
        c[C_PAA1] = c[C_PAA0]
        c[C_PAA0] = paa
    c[C_FPAA] = fpaa


@nb.njit(cache=True, nogil=True)
def growth_cap(c: np.ndarray, mu_ring: np.ndarray, k: int) -> None:
    """Cap mu_x,max after a sustained decline of the biomass growth rate.

    IndPenSim: when the step-mean growth rate fell in all but one of the last
    W-1 loop steps (W = 65), mu_x,max is set to the latest step-mean rate.
    mu_ring[(j - 1) % W] holds the step-mean rate of step j.
    """
    w = mu_ring.shape[0]
    if k <= w:
        return
    falls = 0
    for j in range(k - w, k - 1):
        if mu_ring[j % w] - mu_ring[(j - 1) % w] < 0.0:
            falls += 1
    if falls >= w - 2:
        c[C_MUX] = mu_ring[(k - 2) % w]
