"""IndPenSim's plant as a differentiable torch model: the equations, the loops and the guards of
``pendata.sim`` without disturbances, so that autograd gives the gradient of a rollout's yield with respect
to the inputs.

The simulator itself (``pendata.sim.engine``) is a numba kernel: fast, bit-reproducible, and opaque to
autograd. A hybrid agent's model-based actor loss and the gradient measure of ``operators.response`` need
d(yield)/d(inputs) through the model, so this module writes the same step in torch: IndPenSim's
right-hand side (``pendata.sim.model.rhs_k``), ETDRK4 with the stiff states' diagonal as its linear part
(the engine's scheme, here at a fixed number of sub-steps per 12-min step instead of the engine's adaptive
ones), the pH, temperature and PAA loops and the growth-rate cap on IndPenSim's 12-min clock
(``pendata.sim.control``), the guards at the end of every loop step, and the yield bookkeeping of the
engine's record row. The tests hold it to the engine on the same state (``Engine.make_nominal`` /
``make_estimated``: the engine without disturbances).

Scope: 12-min control steps (one loop step each), no faults, no disturbances. A state comes from an engine
(``TorchPlant.from_engine``), e.g. the plant's own state or a filter's estimate of it
(``Engine.make_estimated``), so this is a world model of IndPenSim's structure whose knowledge of the batch
is whatever that state and those parameters are.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from pendata.schema import BATCH_SECONDS
from pendata.sim import control as ctl
from pendata.sim import model as m
from pendata.sim.engine import Engine
from pendata.sim.model import CONSTANTS as K
from pendata.sim.recipes import BOUNDS

from .base import ModelError

_T = torch.Tensor
#: ETDRK4 sub-steps per 12-min step; the tests measure the error against the engine's adaptive steps
SUBSTEPS = 6
_INV_FACT = [1.0 / math.factorial(j) for j in range(20)]
#: 12-min steps in a batch
N_STEPS = BATCH_SECONDS // ctl.IND_STEP_S
_U_LO = torch.tensor([BOUNDS[n][0] for n in ctl.MANIPULATED], dtype=torch.float64)
_U_HI = torch.tensor([BOUNDS[n][1] for n in ctl.MANIPULATED], dtype=torch.float64)


def _tanh_switch(x: _T) -> _T:
    return 0.5 * (1.0 + torch.tanh(x))


def rhs(t, y: _T, p: _T) -> tuple[_T, _T]:
    """dy/dt (B, 33) of IndPenSim's states and the stiff states' diagonal Jacobian (B, 5) at time t (h; a
    number or one per batch).

    The same equations as ``pendata.sim.model.rhs_k`` term by term (see there for the physics), on batches
    of states y (B, 33) and parameter rows p (B, N_PARAMS), with its branches as ``torch.where``.
    """
    col = y.unbind(-1)
    par = p.unbind(-1)
    s_broth = col[m.S]
    s = s_broth.clamp(min=0.0)
    a_0, a_1, a_3, a_4 = col[m.A0], col[m.A1], col[m.A3], col[m.A4]
    vol, temp, h_ion = col[m.V], col[m.T], col[m.H]
    total_x = a_0 + a_1 + a_3 + a_4

    mu_p, mux_max, c_s, o2_in = par[m.P_MUP], par[m.P_MUX], par[m.P_C_S], par[m.P_O2_IN]
    fs, fc, fh, fb, fa = par[m.P_FS], par[m.P_FC], par[m.P_FH], par[m.P_FB], par[m.P_FA]
    fg = par[m.P_FG] / 60.0
    fw = par[m.P_FW].clamp(min=0.0)
    pressure, f_discharge = par[m.P_PRESSURE], -par[m.P_DISCHARGE]
    fpaa, foil = par[m.P_FPAA], par[m.P_FOIL]

    rho_b = 1100.0 + col[m.P] + total_x
    h_b = (vol / 1000.0) / (math.pi * K.R_VESSEL ** 2) * (1.0 - K.EPSILON)
    p_bottom = 1.0 + pressure + rho_b * h_b * 9.81e-5
    p_top = 1.0 + pressure
    total_pressure = (p_bottom - p_top) / torch.log(p_bottom / p_top)
    viscosity = torch.where(col[m.VISC] <= 4.0, torch.ones_like(vol), col[m.VISC])
    do_star = total_pressure * o2_in / K.HENRY_O2

    ph = -torch.log10(h_ion)
    ph_inhib = 1.0 / (1.0 + h_ion / K.K1 + K.K2 / h_ion)
    nh3_inhib = 0.5 * (1.0 - torch.tanh(K.A_INHIB * (K.X_CRIT_N - col[m.NH3])))
    t_inhib = (K.K_G * torch.exp(-K.EG / (K.R_GAS * temp)) - K.K_D * torch.exp(-K.ED / (K.R_GAS * temp)))
    co2_inhib = _tanh_switch(K.A_INHIB * (K.X_CRIT_CO2 - col[m.CO2D] * 1000.0) / par[m.P_W_CO2])
    do2_inhib_x = 0.5 * (1.0 - torch.tanh(K.A_INHIB * (K.X_CRIT_DO2 * do_star - col[m.DO2])))
    do2_inhib_p = 0.5 * (1.0 - torch.tanh(K.A_INHIB * (K.P_CRIT_DO2 * do_star - col[m.DO2])))
    paa_inhib_x = _tanh_switch((K.X_CRIT_PAA - col[m.PAA]) / par[m.P_W_PAA])
    paa_inhib_p = _tanh_switch((col[m.PAA] - K.P_CRIT_PAA) / par[m.P_W_PAA])
    mu_h = torch.exp(K.B1 + K.B2 * ph + K.B3 * temp + K.B4 * ph * ph + K.B5 * temp * temp)
    p_inhib = 2.5 * K.P_STD_DEV * (1.0 / (K.P_STD_DEV * 2.5066282746310002)
                                    * torch.exp(-0.5 * ((s - K.MEAN_P) / K.P_STD_DEV) ** 2))

    growth_inhib = ph_inhib * nh3_inhib * t_inhib * do2_inhib_x * co2_inhib * paa_inhib_x
    mu_e = mux_max * growth_inhib
    mu_a0 = K.RATIO_MU_E_MU_B * mu_e
    age = col[m.AGE] / total_x
    k_diff = (0.75 - age * K.BETA_1).clamp(min=K.K_DIFF_L)

    r_b0 = mu_a0 * a_1 * s / (K.K_B + s)
    r_sb0 = K.Y_SX * r_b0
    r_e1 = mu_e * a_0 * s / (K.K_E + s)
    r_se1 = K.Y_SX * r_e1
    r_d1 = K.MU_DIFF * a_0 / (k_diff + s)
    r_m0 = K.M_S * a_0 / (k_diff + s)

    v_2 = col[m.PHI0] + y[:, m.N0 + 1:m.N0 + 10] @ _VAC_WEIGHTS
    rho_a1 = a_1 / (a_1 / K.RHO_A0 + v_2)
    v_a1 = a_1 / (2.0 * rho_a1) - v_2

    prod_inhib = p_inhib * do2_inhib_p * paa_inhib_p
    r_p = mu_p * K.RHO_A0 * v_a1 * prod_inhib - mu_h * col[m.P]
    r_m1 = K.M_S * K.RHO_A0 * v_a1 * s / (K.K_V + s)
    r_d4 = K.MU_A * a_3

    dy = [None] * m.N_STATES
    dy[m.N0] = ((K.MU_V * v_a1 / (K.K_V + s)) * (1.909859317102744 * (K.R_0 + K.DELTA_0) ** -3)
                - K.K_VAC * col[m.N0])
    lo, mid, hi = y[:, m.N0:m.N0 + 9], y[:, m.N0 + 1:m.N0 + 10], y[:, m.N0 + 2:m.N0 + 11]
    dn = (-K.K_VAC * (hi - lo) / (2.0 * K.DELTA_R) + K.D_VAC * (hi - 2.0 * mid + lo) / (K.DELTA_R * K.DELTA_R))
    for j, d in enumerate(dn.unbind(-1), start=1):
        dy[m.N0 + j] = d
    r_k = K.R_0 + 8.0 * K.DELTA_R
    r_m = K.R_0 + 10.0 * K.DELTA_R
    dy[m.NM] = K.K_VAC * dy[m.N9] / (r_m - r_k) - K.MU_A * col[m.NM]
    n_k = col[m.N9]
    dy[m.PHI0] = K.MU_V * v_a1 / (K.K_V + s) - K.K_VAC * col[m.N0] * (math.pi * (K.R_0 + K.DELTA_0) ** 3) / 6.0

    f_evp = vol * K.ALPHA_EVP * (torch.exp(2.5 * (temp - K.T0) / (K.TV - K.T0)) - 1.0)
    rho_feed = c_s / 1000.0 * K.RHO_G + (1.0 - c_s / 1000.0) * K.RHO_W
    dil = (fs + fb + fa + fw - f_evp + fpaa) / vol
    dv = fs + fb + fa + fw + f_discharge / (rho_b / 1000.0) - f_evp + fpaa
    dwt = (fs * rho_feed / 1000.0 + K.RHO_OIL / 1000.0 * foil + fb + fa + fw + f_discharge
           - f_evp + fpaa * K.RHO_PAA / 1000.0)

    vac_loss = (math.pi * (r_k + r_m) ** 3 / 6.0) * K.RHO_D * K.K_VAC * n_k
    da0 = r_b0 - r_d1 - a_0 * dil
    da1 = r_e1 - r_b0 + r_d1 - vac_loss - a_1 * dil
    da3 = vac_loss - r_d4 - a_3 * dil
    da4 = r_d4 - a_4 * dil
    dp = r_p - col[m.P] * dil
    dx = da0 + da1 + da3 + da4
    q_rxn = (dx * K.Y_QX * vol * K.Y_O2_X / 1000.0 + dp * K.Y_QX * vol * K.Y_O2_P / 1000.0).clamp(min=0.0)

    n_rps = m.RPM / 60.0
    d_imp = 2.0 * K.R_IMP
    unaerated = K.N_IMP * K.PO * rho_b * n_rps ** 3 * d_imp ** 5
    p_g = 0.706 * ((unaerated ** 2 * n_rps * d_imp ** 3) / fg ** 0.56) ** 0.45
    variable_power = p_g / 1000.0

    dy[m.S] = (-r_se1 - r_sb0 - r_m0 - r_m1 - K.Y_SP * mu_p * K.RHO_A0 * v_a1 * prod_inhib
               + fs * c_s / vol + foil * par[m.P_C_OIL] / vol - s_broth * dil)

    v_s = fg / (math.pi * K.R_VESSEL ** 2)
    v_m = vol / 1000.0
    p_air = (v_s * K.R_GAS * temp * v_m / (22.4 * h_b)) * torch.log(1.0 + rho_b * 9.81 * h_b / (p_top * 1e5))
    p_total = variable_power + p_air
    oil_f = foil / vol
    kla = (par[m.P_ALPHA_KLA] * (v_s ** K.KLA_A * (p_total / v_m) ** K.KLA_B * (viscosity / 100.0) ** K.KLA_C)
           * (1.0 - oil_f ** K.KLA_D))
    our = -dx * K.Y_O2_X - K.M_O2_X * total_x - dp * K.Y_O2_P
    otr = kla * (do_star - col[m.DO2])
    dy[m.DO2] = our + otr - col[m.DO2] * dil

    vg = K.EPSILON * v_m
    q_in = K.GAS_O2 * fg
    q_out = fg * (K.N2_IN / (1.0 - col[m.O2] - col[m.CO2OUT] / 100.0)) * K.GAS_O2
    dy[m.O2] = (q_in * o2_in - q_out * col[m.O2] - 0.06 * otr * v_m) / (vg * K.GAS_HOLDUP)
    dy[m.P], dy[m.V], dy[m.WT] = dp, dv, dwt

    ph_dis = fs + foil + fb + fa + f_discharge + fw
    growth_h = (K.GAMMA1 * (r_b0 + r_e1 + r_d4 + r_d1 + K.M_PH * total_x) + K.GAMMA1 * r_p
                + K.GAMMA2 * ph_dis)
    abc, st = par[m.P_ABC], m.ION_ADDITION_STEP_H
    b_acid = -(h_ion * vol + abc * fa * st - abc * fb * st) / (vol + fb * st + fa * st)
    oh = 1e-14 / h_ion - h_ion
    b_base = -(oh * vol - abc * fa * st + abc * fb * st) / (vol + fb * st + fa * st)
    dy[m.H] = torch.where(ph < 7.0,
                          growth_h + ((-b_acid + torch.sqrt(b_acid * b_acid + 4e-14)) / 2.0 - h_ion),
                          -growth_h + ((-b_base - torch.sqrt(b_base * b_base + 4e-14)) / 2.0 - oh))

    fc_m3, fh_m3 = fc / 1000.0, fh / 1000.0
    q_cool = (K.ALPHA_1 / 1000.0) * fc ** (K.BETA_T + 1.0) * (
        (temp - par[m.P_TCIN]) / (fc_m3 + (K.ALPHA_1 * fc_m3 ** K.BETA_T) / 2.0 * rho_b * K.C_PS))
    q_heat = (K.ALPHA_1 / 1000.0) * fh ** (K.BETA_T + 1.0) * (
        (temp - K.TH) / (fh_m3 + (K.ALPHA_1 * fh_m3 ** K.BETA_T) / 2.0 * rho_b * K.C_PS))
    dq = (fs * rho_feed * K.C_PS * (K.TF - temp) / 1000.0 + fw * K.RHO_W * K.C_PW * (K.TW - temp) / 1000.0
          - f_evp * rho_b * K.C_PW / 1000.0 - K.DH_EVAP * f_evp * K.RHO_W / 1000.0 + q_rxn + p_total
          - q_cool - q_heat - K.U_JACKET * K.A_C * (temp - K.TAIR))
    dy[m.T] = dq / ((vol / 1000.0) * K.C_PW * rho_b)
    dy[m.Q] = dq
    t = torch.as_tensor(t, dtype=y.dtype)
    dy[m.VISC] = (3.0 * a_0 ** (1.0 / 3.0) * (1.0 / (1.0 + torch.exp(-K.K1_VIS * (t - K.T1_VIS))))
                  * (1.0 / (1.0 + torch.exp(-K.K2_VIS * (t - K.T2_VIS)))) - K.K3 * fw)
    dy[m.AGE] = total_x
    dy[m.A0], dy[m.A1], dy[m.A3], dy[m.A4] = da0, da1, da3, da4

    cer = (a_0 + a_1) * K.Q_CO2 * vol
    dy[m.CO2OUT] = (K.GAS_CO2 * fg * K.C_CO2_IN + cer - K.GAS_CO2 * fg * col[m.CO2OUT]) / (vg * K.GAS_HOLDUP)
    henry_co2 = torch.exp(11.25 - 395.9 / (temp - 175.9)) / 4400.0
    c_star_co2 = total_pressure * col[m.CO2OUT] / henry_co2
    dy[m.CO2D] = kla * K.DELTA_C_0 * (c_star_co2 - col[m.CO2D]) - col[m.CO2D] * dil
    dy[m.PAA] = (fpaa * par[m.P_PAA_C] / vol - K.Y_PAA_P * dp - K.Y_PAA_X * dx - K.M_PAA * col[m.P]
                 - col[m.PAA] * dil)
    n_growth = (-r_b0 - r_e1 - r_d1 - r_d4) * K.Y_NX
    dy[m.NH3] = (n_growth - dp * K.Y_NP - K.M_N * total_x + par[m.P_N_CONC_PAA] * fpaa / vol
                 + K.N_CONC_OIL * foil / vol - col[m.NH3] * dil)
    dy[m.MUP_INT] = mu_p
    dy[m.MUX_INT] = mu_e

    # the stiff states' diagonal Jacobian (their dominant terms), as the engine's exponential integrator uses it
    ke, kb = (K.K_E + s) ** 2, (K.K_B + s) ** 2
    kd, kv = (k_diff + s) ** 2, (K.K_V + s) ** 2
    dp_inhib = -p_inhib * (s - K.MEAN_P) / (K.P_STD_DEV * K.P_STD_DEV)
    d_s = (-K.Y_SX * mu_e * a_0 * K.K_E / ke - K.Y_SX * mu_a0 * a_1 * K.K_B / kb + K.M_S * a_0 / kd
           - K.M_S * K.RHO_A0 * v_a1 * K.K_V / kv
           - K.Y_SP * mu_p * K.RHO_A0 * v_a1 * do2_inhib_p * paa_inhib_p * dp_inhib - dil)
    diag = torch.stack([
        torch.where(s_broth > 0.0, d_s, -dil),
        -kla - dil,
        -q_out * (1.0 + col[m.O2] / (1.0 - col[m.O2] - col[m.CO2OUT] / 100.0)) / (vg * K.GAS_HOLDUP),
        -K.GAS_CO2 * fg / (vg * K.GAS_HOLDUP),
        -kla * K.DELTA_C_0 - dil], dim=-1)
    return torch.stack(dy, dim=-1), diag


def _etd_coeffs(h: float, dg: _T) -> tuple[_T, ...]:
    """e^{z/2}, (h/2) phi1(z/2), e^z and the ETDRK4 weights per stiff state, z = h lambda <= 0: the engine's
    coefficients, from a Taylor series for |z| < 0.1 (8 terms: truncation below 1e-12) and closed forms beyond
    (cancellation below 1e-12 there); each branch evaluated only where it is finite."""
    z = h * dg
    small = z > -0.1
    zs = torch.where(small, z, torch.zeros_like(z))              # series branch
    zh = 0.5 * zs
    p1h = torch.zeros_like(z)
    p1, p2, p3 = torch.zeros_like(z), torch.zeros_like(z), torch.zeros_like(z)
    for i in range(7, -1, -1):
        p1h = p1h * zh + _INV_FACT[i + 1]
        p1 = p1 * zs + _INV_FACT[i + 1]
        p2 = p2 * zs + _INV_FACT[i + 2]
        p3 = p3 * zs + _INV_FACT[i + 3]
    zl = torch.where(small, torch.full_like(z, -1.0), z)          # closed-form branch
    ez2l = torch.exp(0.5 * zl)
    ezl = ez2l * ez2l
    ez2 = torch.where(small, 1.0 + zh * p1h, ez2l)
    ez = torch.where(small, 1.0 + zs * p1, ezl)
    p1h = torch.where(small, p1h, (ez2l - 1.0) / (0.5 * zl))
    p1 = torch.where(small, p1, (ezl - 1.0) / zl)
    p2 = torch.where(small, p2, (ezl - 1.0 - zl) / (zl * zl))
    p3 = torch.where(small, p3, (ezl - 1.0 - zl - 0.5 * zl * zl) / (zl * zl * zl))
    return (ez2, 0.5 * h * p1h, ez, h * (p1 - 3.0 * p2 + 4.0 * p3), h * 2.0 * (p2 - 2.0 * p3),
            h * (4.0 * p3 - p2))


_STIFF = list(m.STIFF)
#: the vacuole volume's weights of the nine size classes n1..n9 (the engine's loop, as one product)
_VAC_WEIGHTS = torch.tensor([4.1887902047863905 * (K.R_0 + k * K.DELTA_R) ** 3 * K.DELTA_R for k in range(9)],
                            dtype=torch.float64)


def _with_stiff(full: _T, stiff: _T) -> _T:
    """full (B, 33) with its stiff states replaced by stiff (B, 5)."""
    out = full.clone()
    out[:, _STIFF] = stiff
    return out


def etdrk4(t0, h_total: float, y: _T, p: _T, substeps: int = SUBSTEPS) -> _T:
    """ETDRK4 (Cox & Matthews) over (t0, t0 + h_total] in ``substeps`` equal steps (t0: a number or one per
    batch): the engine's scheme at a fixed step (the stiff states' diagonal Jacobian as the linear part, every
    other state classic RK4)."""
    h = h_total / substeps
    t = t0
    for _ in range(substeps):
        f0, dg = rhs(t, y, p)
        dg = dg.clamp(max=0.0)
        e2, q, e1, c1, c2, c3 = _etd_coeffs(h, dg)
        ys = y[:, _STIFF]
        nn = f0[:, _STIFF] - dg * ys
        ya = _with_stiff(y + 0.5 * h * f0, e2 * ys + q * nn)
        fa, _ = rhs(t + 0.5 * h, ya, p)
        na = fa[:, _STIFF] - dg * ya[:, _STIFF]
        yb = _with_stiff(y + 0.5 * h * fa, e2 * ys + q * na)
        fb, _ = rhs(t + 0.5 * h, yb, p)
        nb = fb[:, _STIFF] - dg * yb[:, _STIFF]
        yc = _with_stiff(y + h * fb, e2 * ya[:, _STIFF] + q * (2.0 * nb - nn))
        fc, _ = rhs(t + h, yc, p)
        nc = fc[:, _STIFF] - dg * yc[:, _STIFF]
        y = _with_stiff(y + h / 6.0 * (f0 + 2.0 * fa + 2.0 * fb + fc),
                        e1 * ys + c1 * nn + c2 * (na + nb) + c3 * nc)
        t += h
    return y


def _pid(u_prev, ek, ek1, yk, yk1, yk2, u_max, kp, ti, td, h):
    """``pendata.sim.control.pid`` on tensors (velocity form, derivative on the measurement, saturated)."""
    d = -td / h * (yk - 2.0 * yk1 + yk2) if td > 0.001 else 0.0
    return (u_prev + kp * (ek - ek1 + ek * h / ti + d)).clamp(0.0, u_max)


class TorchPlant:
    """Batches of IndPenSim's plant without disturbances, stepped in torch (float64) at 12-min steps.

    State: the model states Y (B, 33), the loops' memory C (B, N_CTRL), the growth-cap ring MU (B, 65), the
    base parameters BASE (B, 5), the settings ST (B, N_SETTINGS) and each batch's step k (B,; batches at
    different steps of their batch step together, e.g. start points drawn from a replay buffer). ``step(u)``
    takes the
    manipulated inputs (B, 7, ``control.MANIPULATED``), clipped to their bounds as the env clips them, and
    returns the penicillin gained in the step (kg, the engine's ``yield_kg``) and the new states; every
    operation is differentiable in u and in the state (the loops' branches and guards piecewise).
    """

    def __init__(self, Y, C, MU, BASE, ST, k, substeps: int = SUBSTEPS) -> None:
        self.Y, self.C, self.MU, self.BASE, self.ST = Y, C, MU, BASE, ST
        self.k = torch.as_tensor(k, dtype=torch.int64).expand(Y.shape[0]).clone()
        self.substeps = int(substeps)

    @classmethod
    def from_engine(cls, eng: Engine, substeps: int = SUBSTEPS) -> TorchPlant:
        """The engine's current plants (every batch), as tensors; the engine must run 12-min steps with no
        fault and no disturbance from here on (e.g. after ``make_nominal`` or ``make_estimated``)."""
        if eng.dt_s != ctl.IND_STEP_S or np.any(eng.extra):
            raise ModelError("TorchPlant steps IndPenSim's 12-min clock with exact timing only")
        if np.any(eng.settings[:, ctl.K_FAULT] != 0):
            raise ModelError("TorchPlant models no fault: the engine has batches with a fault set")
        if np.any(eng.DIST != 0) and np.any(eng.settings[:, ctl.K_DIST] != 0):
            raise ModelError("TorchPlant models no disturbance: make the engine nominal or estimated first")
        t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
        return cls(t(eng.Y), t(eng.C), t(eng.MU), t(eng.BASE), t(eng.settings), eng.k, substeps)

    #: the columns of ``pack``: the model states, the loops' memory, the growth-cap ring, the base parameters
    #: and the settings
    PACKED = m.N_STATES + ctl.N_CTRL + ctl.GROWTH_CAP_WINDOW + 5 + ctl.N_SETTINGS

    @staticmethod
    def pack(eng: Engine) -> np.ndarray:
        """The engine's plants as rows (B, ``PACKED``), e.g. to keep in a replay buffer (``unpack``)."""
        return np.concatenate([eng.Y, eng.C, eng.MU, eng.BASE, eng.settings], axis=1)

    @classmethod
    def unpack(cls, rows, k, substeps: int = SUBSTEPS) -> TorchPlant:
        """Plants from ``pack``'s rows (B, ``PACKED``) at steps k (B,)."""
        rows = torch.as_tensor(rows, dtype=torch.float64)
        cut = np.cumsum([0, m.N_STATES, ctl.N_CTRL, ctl.GROWTH_CAP_WINDOW, 5, ctl.N_SETTINGS])
        return cls(*(rows[:, a:b] for a, b in zip(cut[:-1], cut[1:])), k, substeps)

    def clone(self) -> TorchPlant:
        """An independent plant at the same state (stepping one leaves the other; tensors are not copied,
        every step makes new ones)."""
        return TorchPlant(self.Y, self.C, self.MU, self.BASE, self.ST, self.k.clone(), self.substeps)

    @classmethod
    def cat(cls, plants: list[TorchPlant]) -> TorchPlant:
        """One plant of every batch of ``plants``, stepped together."""
        if len({p.substeps for p in plants}) != 1:
            raise ModelError("plants to join must have the same sub-steps")
        return cls(*(torch.cat([getattr(p, n) for p in plants]) for n in ("Y", "C", "MU", "BASE", "ST", "k")),
                   plants[0].substeps)

    def _loops(self, k12: _T) -> None:
        """``control.loop_outputs`` without faults, at the start of loop step k12 (B,)."""
        c, st, h = self.C.unbind(-1), self.ST.unbind(-1), ctl.IND_STEP_H
        early = k12 <= 2
        ph_err = st[ctl.K_PH_SP] - c[ctl.C_PH0]
        ph_err1 = torch.where(early, ph_err, -c[ctl.C_PH1])     # IndPenSim's missing set-point, as the engine
        base_on = ph_err >= -0.05
        fb = torch.where(base_on, _pid(c[ctl.C_FB], ph_err, ph_err1, c[ctl.C_PH0], c[ctl.C_PH1], c[ctl.C_PH2],
                                       225.0, 8e-2, 4.0e-5, 8.0, h), c[ctl.C_FB] * 0.5)
        fa = torch.where(base_on, torch.zeros_like(fb),
                         _pid(c[ctl.C_FA], ph_err, ph_err1, c[ctl.C_PH0], c[ctl.C_PH1], c[ctl.C_PH2],
                              225.0, 8e-2, 12.5, 0.125, h))
        t_err = st[ctl.K_T_SP] - c[ctl.C_T0]
        t_err1 = torch.where(early, t_err, st[ctl.K_T_SP] - c[ctl.C_T1])
        cool = t_err <= 0.05
        fc = torch.where(cool, _pid(c[ctl.C_FC], t_err, t_err1, c[ctl.C_T0], c[ctl.C_T1], c[ctl.C_T2],
                                    1.5e3, -300.0, 1.6, 0.005, h), c[ctl.C_FC] * 0.3).clamp(min=1e-4)
        fh = torch.where(cool, c[ctl.C_FH] * 0.1,
                         _pid(c[ctl.C_FC], t_err, t_err1, c[ctl.C_T0], c[ctl.C_T1], c[ctl.C_T2],
                              1.5e3, 50.0, 0.050, 1.0, h)).clamp(min=1e-4)
        e = st[ctl.K_PAA_SP] - c[ctl.C_PAA0]
        e1 = torch.where(early, e, st[ctl.K_PAA_SP] - c[ctl.C_PAA1])
        on = (st[ctl.K_PAA_CTRL] > 0.5) & (k12 * h >= ctl.PAA_LOOP_START_H - 1e-9)
        cmd = torch.where(on, _pid(c[ctl.C_FPAA], e, e1, 0.0, 0.0, 0.0, 150.0, 0.1, 0.50, 0.0, h),
                          torch.full_like(fa, float("nan")))
        cols = list(c)
        cols[ctl.C_FA], cols[ctl.C_FB], cols[ctl.C_FC], cols[ctl.C_FH], cols[ctl.C_FPAA_CMD] = fa, fb, fc, fh, cmd
        self.C = torch.stack(cols, dim=-1)

    def _growth_cap(self, k: _T) -> None:
        """``control.growth_cap``: mu_x,max set to the latest step-mean growth rate after a long decline
        (at loop step k (B,))."""
        w = ctl.GROWTH_CAP_WINDOW
        if not bool((k > w).any()):
            return
        j = k[:, None] - w + torch.arange(w - 1)[None]          # (B, w - 1): steps k - w .. k - 2
        falls = ((self.MU.gather(1, j % w) - self.MU.gather(1, (j - 1) % w)) < 0.0).sum(dim=1)
        latest = self.MU.gather(1, ((k - 2) % w)[:, None])[:, 0]
        cols = list(self.C.unbind(-1))
        cols[ctl.C_MUX] = torch.where((k > w) & (falls >= w - 2), latest, cols[ctl.C_MUX])
        self.C = torch.stack(cols, dim=-1)

    def params(self, u: _T) -> _T:
        """Parameter rows (B, N_PARAMS) for the applied inputs u (B, 11, ``control.APPLIED``), no disturbance."""
        b, cc = self.BASE.unbind(-1), self.C.unbind(-1)
        one = torch.ones_like(b[0])
        p = [None] * m.N_PARAMS
        p[m.P_MUP], p[m.P_MUX], p[m.P_ALPHA_KLA], p[m.P_N_CONC_PAA], p[m.P_PAA_C] = (
            b[0], cc[ctl.C_MUX], b[2], b[3], b[4])
        p[m.P_C_S], p[m.P_C_OIL], p[m.P_ABC] = m.C_S_NOMINAL * one, m.C_OIL_NOMINAL * one, m.ABC_NOMINAL * one
        p[m.P_TCIN], p[m.P_O2_IN] = m.TCIN_NOMINAL * one, m.O2_IN_NOMINAL * one
        uu = u.unbind(-1)
        for j, q in ((ctl.U_FS, m.P_FS), (ctl.U_FOIL, m.P_FOIL), (ctl.U_FG, m.P_FG), (ctl.U_PRESSURE, m.P_PRESSURE),
                     (ctl.U_DISCHARGE, m.P_DISCHARGE), (ctl.U_FW, m.P_FW), (ctl.U_FPAA, m.P_FPAA),
                     (ctl.U_FA, m.P_FA), (ctl.U_FB, m.P_FB), (ctl.U_FC, m.P_FC), (ctl.U_FH, m.P_FH)):
            p[q] = uu[j]
        p[m.P_W_PAA], p[m.P_W_CO2] = one, one
        return torch.stack(p, dim=-1)

    def step(self, u: _T) -> _T:
        """Advance every batch one 12-min step under manipulated inputs u (B, 7); return the step's yield (B,)
        in kg: V P gained plus what the discharge carried out, the engine's bookkeeping."""
        if bool((self.k >= N_STEPS).any()):
            raise ModelError("the batch is over")
        if u.shape != (self.Y.shape[0], len(ctl.MANIPULATED)):
            raise ModelError(f"inputs have shape {tuple(u.shape)}, expected ({self.Y.shape[0]}, "
                             f"{len(ctl.MANIPULATED)})")
        u = torch.minimum(torch.maximum(u.to(torch.float64), _U_LO), _U_HI)
        k = self.k + 1
        j = k - 1                                              # IndPenSim step j + 1 spans (j, j + 1] ticks
        self._growth_cap(j + 1)
        self._loops(j + 1)
        y = self.Y.clone()
        y[:, m.MUP_INT] = 0.0
        y[:, m.MUX_INT] = 0.0
        c = self.C.unbind(-1)
        cmd = c[ctl.C_FPAA_CMD]
        fpaa = torch.where(torch.isnan(cmd), u[:, ctl.U_FPAA], torch.nan_to_num(cmd))
        applied = torch.stack([*u[:, :ctl.U_FPAA].unbind(-1), fpaa, c[ctl.C_FA], c[ctl.C_FB], c[ctl.C_FC],
                               c[ctl.C_FH]], dim=-1)
        vp_prev = self.Y[:, m.V] * self.Y[:, m.P]
        y = etdrk4(j.to(torch.float64) * ctl.IND_STEP_H, ctl.IND_STEP_H, y, self.params(applied), self.substeps)
        # the guards at the end of the loop step, and the loops' memory
        floored = y[:, :m.N_FLOORED]
        y = torch.cat([torch.where(floored <= 0.0, torch.full_like(floored, 0.001), floored),
                       y[:, m.N_FLOORED:]], dim=1)
        y[:, m.DO2] = torch.where(y[:, m.DO2] < 2.0, torch.ones_like(y[:, m.DO2]), y[:, m.DO2])
        mu = self.MU.scatter(1, (j % self.MU.shape[1])[:, None], (y[:, m.MUX_INT] / ctl.IND_STEP_H)[:, None])
        cols = list(c)
        ph, temp, paa = -torch.log10(y[:, m.H]), y[:, m.T], y[:, m.PAA]
        first = j == 0                                         # the histories start from the first step
        cols[ctl.C_PH2] = torch.where(first, ph, cols[ctl.C_PH1])
        cols[ctl.C_PH1] = torch.where(first, ph, cols[ctl.C_PH0])
        cols[ctl.C_PH0] = ph
        cols[ctl.C_T2] = torch.where(first, temp, cols[ctl.C_T1])
        cols[ctl.C_T1] = torch.where(first, temp, cols[ctl.C_T0])
        cols[ctl.C_T0] = temp
        cols[ctl.C_PAA1] = torch.where(first, paa, cols[ctl.C_PAA0])
        cols[ctl.C_PAA0] = paa
        cols[ctl.C_FPAA] = fpaa
        self.C, self.MU, self.Y, self.k = torch.stack(cols, dim=-1), mu, y, k
        dt_h = ctl.IND_STEP_H
        return (y[:, m.V] * y[:, m.P] - vp_prev + u[:, ctl.U_DISCHARGE] * y[:, m.P] * dt_h) / 1000.0


#: the reserved world-model name of IndPenSim's own equations (a hybrid agent's ``--model``)
EQUATIONS = "pensim-equations"


def view_states(plant: TorchPlant, states=None) -> _T:
    """A plant's channels (B, S) as a world model's state channels (``operators.base.STATES`` unless given):
    the model states themselves, X the sum of the four hyphal fractions, pH from the ion concentration, and
    the loops' acid and base flows of the step just taken."""
    from .base import STATES

    y, c = plant.Y, plant.C
    have = {"S": y[:, m.S], "DO2": y[:, m.DO2], "X": y[:, m.A0] + y[:, m.A1] + y[:, m.A3] + y[:, m.A4],
            "P": y[:, m.P], "V": y[:, m.V], "pH": -torch.log10(y[:, m.H]), "T": y[:, m.T], "PAA": y[:, m.PAA],
            "NH3": y[:, m.NH3], "viscosity": y[:, m.VISC], "CO2outgas": y[:, m.CO2OUT], "O2": y[:, m.O2],
            "Fa": c[:, ctl.C_FA], "Fb": c[:, ctl.C_FB]}
    names = tuple(states or STATES)
    missing = [n for n in names if n not in have]
    if missing:
        raise ModelError(f"the plant has no channel {', '.join(missing)}")
    return torch.stack([have[n] for n in names], dim=-1)


class EquationsWorld:
    """IndPenSim's equations as a hybrid agent's world model: what ``policies.hybrid`` reads of a world model
    (``config.states``, ``config.actions``, ``config.stats`` for the actor's normalisation), and a
    differentiable step through ``TorchPlant`` from a plant state (an engine's, ``TorchPlant.pack``; on the
    plant, the UKF's estimate). Not a history-window model: it starts from a state, not from a window.

    The statistics normalising the actor's view are those of ``batches`` recipe batches of the population's
    mean plant (seeds 0.., mean parameters, no disturbances), computed once.
    """

    name = EQUATIONS

    def __init__(self, batches: int = 2) -> None:
        from types import SimpleNamespace

        from pendata.sim.recipes import Recipe

        from .base import MODEL_INPUTS, STATES

        eng = Engine(12.0)
        eng.reset(list(range(batches)))
        eng.make_nominal()
        table = Recipe().table(eng.dt_h, eng.n_steps)
        rows = eng.run(np.repeat(table[None], batches, axis=0))
        from pendata.sim.engine import RECORD

        x = rows[..., [RECORD.index(n) for n in STATES]].reshape(-1, len(STATES))
        self.config = SimpleNamespace(family="equations", states=STATES, actions=MODEL_INPUTS,
                                      stats={"state_mean": x.mean(0).tolist(), "state_std": x.std(0).tolist()},
                                      dataset={"id": EQUATIONS, "note": "IndPenSim's equations, no data"})
