"""IndPenSim mechanistic model: state layout, constants and the right-hand side.

The equations are those of Goldrick et al. (2015, 2019), "The development of an
industrial-scale fed-batch fermentation simulation" (IndPenSim), as ported to
Python by PenSimPy 1.2.5. The right-hand side is written here from those
equations; it is a numba function so that the batched engine can call it
without Python objects per step.

Units follow IndPenSim: concentrations in g/L (DO2 and dissolved CO2 in mg/L),
volume in L, weight in kg, temperature in K, flows in L/h (aeration Fg in
m3/min; the right-hand side converts it to m3/s), pressure in bar gauge.
"""
from __future__ import annotations

import math
import types

import numba as nb
import numpy as np

# ---------------------------------------------------------------- state layout
N_STATES = 33
STATE_NAMES = (
    "S", "DO2", "O2", "P", "V", "Wt", "H", "T", "Q", "viscosity", "culture_age",
    "a0", "a1", "a3", "a4",
    "n0", "n1", "n2", "n3", "n4", "n5", "n6", "n7", "n8", "n9", "nm", "phi0",
    "CO2outgas", "CO2_d", "PAA", "NH3", "mu_p_int", "mu_x_int",
)
(S, DO2, O2, P, V, WT, H, T, Q, VISC, AGE, A0, A1, A3, A4,
 N0, N1, N2, N3, N4, N5, N6, N7, N8, N9, NM, PHI0,
 CO2OUT, CO2D, PAA, NH3, MUP_INT, MUX_INT) = range(N_STATES)
#: states that are floored at 0.001 after every control step (all but the two
#: per-step growth-rate integrals, which restart at zero each step)
N_FLOORED = 31

# ------------------------------------------------------------ parameter vector
# Everything that is constant over one integration segment: seeded kinetic
# parameters (with the disturbance already added), and the held inputs.
N_PARAMS = 23
(P_MUP, P_MUX, P_ALPHA_KLA, P_N_CONC_PAA, P_PAA_C, P_C_S, P_C_OIL, P_ABC,
 P_TCIN, P_O2_IN, P_FS, P_FG, P_FC, P_FH, P_FB, P_FA, P_FW, P_PRESSURE,
 P_DISCHARGE, P_FPAA, P_FOIL, P_W_PAA, P_W_CO2) = range(N_PARAMS)
#: P_W_PAA, P_W_CO2: widths of the PAA and dissolved-CO2 inhibition switches, in
#: units of IndPenSim's (1 mg/L PAA; 0.001 mg/L CO2). The plant uses 1, exactly
#: IndPenSim; a state estimator smooths them to its own uncertainty.

# ---------------------------------------------------------------- constants
# nominal values of the quantities the disturbances act on
C_S_NOMINAL = 600.0        # substrate feed concentration, g/L
C_OIL_NOMINAL = 1000.0     # soybean oil feed concentration, g/L
ABC_NOMINAL = 0.033        # acid/base molar concentration, mol/L
TCIN_NOMINAL = 285.0       # coolant inlet temperature, K
O2_IN_NOMINAL = 0.21       # inlet air O2 mole fraction
RPM = 100.0                # agitator speed
# The acid/base ion balance scales the added flows by IndPenSim's ODE sub-step
# (0.2 h / 40). It is a model constant, kept fixed at every control interval.
ION_ADDITION_STEP_H = 0.005

_PI = math.pi

# morphology / kinetics
_RATIO_MU_E_MU_B = 0.4
_P_STD_DEV = 0.0015
_MEAN_P = 0.002
_MU_V = 1.71e-4
_MU_A = 3.5e-3
_MU_DIFF = 5.36e-3
_BETA_1 = 0.006
_K_B = 0.05
_K_DIFF_L = 0.09
_K_E = 0.009
_K_V = 0.05
_DELTA_R = 0.75e-4
_K_VAC = 3.22e-5           # vacuole growth rate k_v
_D_VAC = 2.66e-11          # vacuole diffusion D
_RHO_A0 = 0.35
_RHO_D = 0.18
_R_0 = 1.5e-4
_DELTA_0 = 1e-4
# yields and maintenance
_Y_SX = 1.85
_Y_SP = 0.9
_M_S = 0.029
_Y_O2_X = 650.0
_Y_O2_P = 160.0
_M_O2_X = 17.5
# mass transfer
_KLA_A = 0.38
_KLA_B = 0.34
_KLA_C = -0.38
_KLA_D = 0.25
_HENRY_O2 = 0.0251
_N_IMP = 3.0
_R_VESSEL = 2.1
_R_IMP = 0.85
_PO = 5.0
_EPSILON = 0.1
_R_GAS = 8.314
_X_CRIT_DO2 = 0.1
_P_CRIT_DO2 = 0.3
_A_INHIB = 1.0
# heat
_TF = 288.0
_TW = 288.0
_TH = 333.0
_TAIR = 290.0
_C_PS = 5.9
_C_PW = 4.18
_DH_EVAP = 2430.7
_U_JACKET = 36.0
_A_C = 105.0
_EG = 14880.0
_ED = 173250.0
_K_G = 450.0
_K_D = 2.5e29
_Y_QX = 25.0
_ALPHA_1 = 2451.8
_BETA_T = 2.88
# pH
_GAMMA1 = 0.0325e-5
_GAMMA2 = 2.5e-11
_M_PH = 0.0025
_K1 = 1e-5
_K2 = 2.5e-8
# nitrogen
_N_CONC_OIL = 20000.0
_N_CONC_SHOT = 400000.0
_Y_NX = 10.0
_Y_NP = 80.0
_M_N = 0.03
_X_CRIT_N = 150.0
# PAA
_Y_PAA_P = 187.5
_Y_PAA_X = 45.0
_M_PAA = 1.05
_X_CRIT_PAA = 2400.0
_P_CRIT_PAA = 200.0
# product degradation (mu_h as a function of pH and T)
_B1 = -64.29
_B2 = -1.825
_B3 = 0.3649
_B4 = 0.1280
_B5 = -4.9496e-04
# CO2
_DELTA_C_0 = 0.89
_Q_CO2 = 0.1353
_X_CRIT_CO2 = 7570.0
_C_CO2_IN = 0.033
# viscosity
_K3 = 0.005
_K1_VIS = 0.001
_K2_VIS = 0.0001
_T1_VIS = 1.0
_T2_VIS = 250.0
# evaporation, densities
_ALPHA_EVP = 5.2400e-4
_RHO_G = 1540.0
_RHO_OIL = 900.0
_RHO_W = 1000.0
_RHO_PAA = 1000.0
_N2_IN = 0.79
_TV = 373.0
_T0 = 273.0
# gas-phase conversion factors of IndPenSim (mol per m3/s and mol per m3 gas)
_GAS_O2 = 85714.28571428572
_GAS_CO2 = 117857.14285714287
_GAS_HOLDUP = 1293.3035714285716

#: the model constants above, by name without the underscore (``CONSTANTS.R_VESSEL``): the read-only view other
#: forms of these equations use (``operators.mechanistic``, the torch form), so that both read one set of values
CONSTANTS = types.SimpleNamespace(**{k[1:]: v for k, v in dict(globals()).items()
                                     if k.startswith("_") and k[1:2].isupper() and isinstance(v, float)})


#: magnitudes that local integration errors are measured against (tolerance x
#: scale is the absolute error allowed per step); sugar at its low fed-batch
#: level, temperature in kelvin of deviation, the heat integral not at all
ERR_SCALE = np.array([
    0.01, 15.0, 0.2, 30.0, 1e5, 1e5, 3e-7, 1.0, 1e300, 50.0, 5000.0,
    5.0, 20.0, 3.0, 0.5,
    2e12, 4e12, 4e12, 4e12, 4e12, 4e12, 4e12, 4e12, 4e12, 4e12, 7e11, 15.0,
    2.0, 8.0, 1500.0, 2000.0, 0.01, 0.02,
])

#: the states whose own-rate is fast (up to ~500 1/h): substrate (Monod with a
#: tiny saturation constant), dissolved O2 and CO2 (kLa), off-gas O2 and CO2
STIFF = np.array([S, DO2, O2, CO2OUT, CO2D])
N_STIFF = 5


#: what depends on the parameters alone, so an integrator computes it once per
#: segment (:func:`segment_constants`): powers of the held flows
N_CONSTS = 6
K_FG_056, K_VS_038, K_FC_B1, K_FCM3_B, K_FH_B1, K_FHM3_B = range(N_CONSTS)


@nb.njit(cache=True, nogil=True)
def segment_constants(p: np.ndarray, k: np.ndarray) -> None:
    """Fill k (N_CONSTS) with the right-hand side's terms that depend on p alone.

    The same expressions as the right-hand side evaluated them inline, so the
    results are bit for bit those of before: the powers are half its cost.
    """
    fg = p[P_FG] / 60.0
    k[K_FG_056] = fg ** 0.56
    k[K_VS_038] = (fg / (_PI * _R_VESSEL ** 2)) ** _KLA_A
    fc = p[P_FC]
    fh = p[P_FH]
    k[K_FC_B1] = fc ** (_BETA_T + 1.0)
    k[K_FCM3_B] = (fc / 1000.0) ** _BETA_T
    k[K_FH_B1] = fh ** (_BETA_T + 1.0)
    k[K_FHM3_B] = (fh / 1000.0) ** _BETA_T


@nb.njit(cache=True, nogil=True)
def rhs(t: float, y: np.ndarray, p: np.ndarray, dy: np.ndarray, diag: np.ndarray, want_diag: bool) -> None:
    """Write dy/dt of the 33 IndPenSim states at time t (h) into dy (see :func:`rhs_k`)."""
    k = np.empty(N_CONSTS)
    segment_constants(p, k)
    rhs_k(t, y, p, k, dy, diag, want_diag)


@nb.njit(cache=True, nogil=True)
def rhs_k(t: float, y: np.ndarray, p: np.ndarray, kc: np.ndarray, dy: np.ndarray, diag: np.ndarray,
          want_diag: bool) -> None:
    """Write dy/dt of the 33 IndPenSim states at time t (h) into dy; kc = segment_constants(p).

    With want_diag, also write into diag the diagonal Jacobian entries
    d(dy_i)/d(y_i) of the STIFF states (their dominant terms), for the
    exponential integrator.

    One deliberate difference from IndPenSim: the uptake kinetics see the
    available sugar max(S, 0). Under starvation maintenance drives S below
    zero within a step (IndPenSim floors it after the step), and there the
    published terms s / (K + s) have poles at S = -K that change sign; their
    solution depends on the integrator (LSODA steps across them). With S > 0,
    i.e. in every non-starved batch, nothing changes.
    """
    s_broth = y[S]
    s = s_broth if s_broth > 0.0 else 0.0
    a_0 = y[A0]
    a_1 = y[A1]
    a_3 = y[A3]
    a_4 = y[A4]
    vol = y[V]
    temp = y[T]
    h_ion = y[H]
    total_x = a_0 + a_1 + a_3 + a_4

    mu_p = p[P_MUP]
    mux_max = p[P_MUX]
    c_s = p[P_C_S]
    o2_in = p[P_O2_IN]
    fs = p[P_FS]
    fg = p[P_FG] / 60.0                      # m3/min -> m3/s
    fc = p[P_FC]
    fh = p[P_FH]
    fb = p[P_FB]
    fa = p[P_FA]
    fw = p[P_FW]
    if fw < 0.0:
        fw = 0.0
    pressure = p[P_PRESSURE]
    f_discharge = -p[P_DISCHARGE]            # removal enters the balances negative
    fpaa = p[P_FPAA]
    foil = p[P_FOIL]

    rho_b = 1100.0 + y[P] + total_x          # broth density, g/L

    # hydrostatics: liquid height and log-mean pressure
    h_b = (vol / 1000.0) / (_PI * _R_VESSEL ** 2) * (1.0 - _EPSILON)
    p_bottom = 1.0 + pressure + rho_b * h_b * 9.81e-5
    p_top = 1.0 + pressure
    total_pressure = (p_bottom - p_top) / math.log(p_bottom / p_top)

    viscosity = y[VISC]
    if viscosity <= 4.0:
        viscosity = 1.0
    do_star = total_pressure * o2_in / _HENRY_O2

    # inhibition terms (IndPenSim "Inhib = 2": all on)
    ph = -math.log10(h_ion)
    ph_inhib = 1.0 / (1.0 + h_ion / _K1 + _K2 / h_ion)
    nh3_inhib = 0.5 * (1.0 - math.tanh(_A_INHIB * (_X_CRIT_N - y[NH3])))
    t_inhib = _K_G * math.exp(-_EG / (_R_GAS * temp)) - _K_D * math.exp(-_ED / (_R_GAS * temp))
    co2_inhib = 0.5 * (1.0 + math.tanh(_A_INHIB * (_X_CRIT_CO2 - y[CO2D] * 1000.0) / p[P_W_CO2]))
    do2_inhib_x = 0.5 * (1.0 - math.tanh(_A_INHIB * (_X_CRIT_DO2 * do_star - y[DO2])))
    do2_inhib_p = 0.5 * (1.0 - math.tanh(_A_INHIB * (_P_CRIT_DO2 * do_star - y[DO2])))
    paa_inhib_x = 0.5 * (1.0 + math.tanh((_X_CRIT_PAA - y[PAA]) / p[P_W_PAA]))
    paa_inhib_p = 0.5 * (1.0 + math.tanh((y[PAA] - _P_CRIT_PAA) / p[P_W_PAA]))
    mu_h = math.exp(_B1 + _B2 * ph + _B3 * temp + _B4 * ph * ph + _B5 * temp * temp)

    # substrate inhibition of production (a Gaussian in S)
    p_inhib = 2.5 * _P_STD_DEV * (1.0 / (_P_STD_DEV * 2.5066282746310002)
                                  * math.exp(-0.5 * ((s - _MEAN_P) / _P_STD_DEV) ** 2))

    growth_inhib = ph_inhib * nh3_inhib * t_inhib * do2_inhib_x * co2_inhib * paa_inhib_x
    mu_e = mux_max * growth_inhib            # extension of A0
    mu_a0 = _RATIO_MU_E_MU_B * mu_e          # branching

    age = y[AGE] / total_x
    k_diff = 0.75 - age * _BETA_1
    if k_diff < _K_DIFF_L:
        k_diff = _K_DIFF_L

    r_b0 = mu_a0 * a_1 * s / (_K_B + s)
    r_sb0 = _Y_SX * r_b0
    r_e1 = mu_e * a_0 * s / (_K_E + s)
    r_se1 = _Y_SX * r_e1
    r_d1 = _MU_DIFF * a_0 / (k_diff + s)
    r_m0 = _M_S * a_0 / (k_diff + s)

    # vacuole volume: phi0 plus the nine discretised size classes
    v_2 = y[PHI0]
    for k in range(9):
        rk = _R_0 + k * _DELTA_R
        v_2 += 4.1887902047863905 * rk * rk * rk * y[N0 + 1 + k] * _DELTA_R
    rho_a1 = a_1 / (a_1 / _RHO_A0 + v_2)
    v_a1 = a_1 / (2.0 * rho_a1) - v_2

    prod_inhib = p_inhib * do2_inhib_p * paa_inhib_p
    r_p = mu_p * _RHO_A0 * v_a1 * prod_inhib - mu_h * y[P]
    r_m1 = _M_S * _RHO_A0 * v_a1 * s / (_K_V + s)
    r_d4 = _MU_A * a_3

    dn0 = (_MU_V * v_a1 / (_K_V + s)) * (1.909859317102744 * (_R_0 + _DELTA_0) ** -3) - _K_VAC * y[N0]
    for j in range(1, 10):
        i = N0 + j
        dy[i] = (-_K_VAC * (y[i + 1] - y[i - 1]) / (2.0 * _DELTA_R)
                 + _D_VAC * (y[i + 1] - 2.0 * y[i] + y[i - 1]) / (_DELTA_R * _DELTA_R))
    dn9 = dy[N9]
    r_k = _R_0 + 8.0 * _DELTA_R
    r_m = _R_0 + 10.0 * _DELTA_R
    dnm = _K_VAC * dn9 / (r_m - r_k) - _MU_A * y[NM]
    n_k = y[N9]
    dphi0 = _MU_V * v_a1 / (_K_V + s) - _K_VAC * y[N0] * (_PI * (_R_0 + _DELTA_0) ** 3) / 6.0

    # volume and weight
    f_evp = vol * _ALPHA_EVP * (math.exp(2.5 * (temp - _T0) / (_TV - _T0)) - 1.0)
    rho_feed = c_s / 1000.0 * _RHO_G + (1.0 - c_s / 1000.0) * _RHO_W
    dilution = fs + fb + fa + fw - f_evp + fpaa
    dil = dilution / vol
    dv = fs + fb + fa + fw + f_discharge / (rho_b / 1000.0) - f_evp + fpaa
    dwt = (fs * rho_feed / 1000.0 + _RHO_OIL / 1000.0 * foil + fb + fa + fw + f_discharge
           - f_evp + fpaa * _RHO_PAA / 1000.0)

    vac_loss = (_PI * (r_k + r_m) ** 3 / 6.0) * _RHO_D * _K_VAC * n_k
    da0 = r_b0 - r_d1 - a_0 * dil
    da1 = r_e1 - r_b0 + r_d1 - vac_loss - a_1 * dil
    da3 = vac_loss - r_d4 - a_3 * dil
    da4 = r_d4 - a_4 * dil
    dp = r_p - y[P] * dil
    dx = da0 + da1 + da3 + da4

    q_rxn = dx * _Y_QX * vol * _Y_O2_X / 1000.0 + dp * _Y_QX * vol * _Y_O2_P / 1000.0
    if q_rxn < 0.0:
        q_rxn = 0.0

    # gassed power input (Michel-Miller correlation)
    n_rps = RPM / 60.0
    d_imp = 2.0 * _R_IMP
    unaerated = _N_IMP * _PO * rho_b * n_rps ** 3 * d_imp ** 5
    p_g = 0.706 * ((unaerated ** 2 * n_rps * d_imp ** 3) / kc[K_FG_056]) ** 0.45
    variable_power = p_g / 1000.0

    dy[S] = (-r_se1 - r_sb0 - r_m0 - r_m1 - _Y_SP * mu_p * _RHO_A0 * v_a1 * prod_inhib
             + fs * c_s / vol + foil * p[P_C_OIL] / vol - s_broth * dil)

    # oxygen transfer
    v_s = fg / (_PI * _R_VESSEL ** 2)
    v_m = vol / 1000.0
    p_air = (v_s * _R_GAS * temp * v_m / (22.4 * h_b)) * math.log(1.0 + rho_b * 9.81 * h_b / (p_top * 1e5))
    p_total = variable_power + p_air
    oil_f = foil / vol
    kla = (p[P_ALPHA_KLA] * (kc[K_VS_038] * (p_total / v_m) ** _KLA_B * (viscosity / 100.0) ** _KLA_C)
           * (1.0 - oil_f ** _KLA_D))
    our = -dx * _Y_O2_X - _M_O2_X * total_x - dp * _Y_O2_P
    otr = kla * (do_star - y[DO2])
    dy[DO2] = our + otr - y[DO2] * dil

    vg = _EPSILON * v_m
    q_in = _GAS_O2 * fg
    q_out = fg * (_N2_IN / (1.0 - y[O2] - y[CO2OUT] / 100.0)) * _GAS_O2
    dy[O2] = (q_in * o2_in - q_out * y[O2] - 0.06 * otr * v_m) / (vg * _GAS_HOLDUP)

    dy[P] = dp
    dy[V] = dv
    dy[WT] = dwt

    # pH: ion balance of acid/base addition, growth and production
    ph_dis = fs + foil + fb + fa + f_discharge + fw
    growth_h = _GAMMA1 * (r_b0 + r_e1 + r_d4 + r_d1 + _M_PH * total_x) + _GAMMA1 * r_p + _GAMMA2 * ph_dis
    abc = p[P_ABC]
    st = ION_ADDITION_STEP_H
    if ph < 7.0:
        b = -(h_ion * vol + abc * fa * st - abc * fb * st) / (vol + fb * st + fa * st)
        dy[H] = growth_h + ((-b + math.sqrt(b * b + 4e-14)) / 2.0 - h_ion)
    else:
        oh = 1e-14 / h_ion - h_ion
        b = -(oh * vol - abc * fa * st + abc * fb * st) / (vol + fb * st + fa * st)
        dy[H] = -growth_h + ((-b - math.sqrt(b * b + 4e-14)) / 2.0 - oh)

    # heat balance
    fc_m3 = fc / 1000.0
    fh_m3 = fh / 1000.0
    q_cool = (_ALPHA_1 / 1000.0) * kc[K_FC_B1] * (
        (temp - p[P_TCIN]) / (fc_m3 + (_ALPHA_1 * kc[K_FCM3_B]) / 2.0 * rho_b * _C_PS))
    q_heat = (_ALPHA_1 / 1000.0) * kc[K_FH_B1] * (
        (temp - _TH) / (fh_m3 + (_ALPHA_1 * kc[K_FHM3_B]) / 2.0 * rho_b * _C_PS))
    dq = (fs * rho_feed * _C_PS * (_TF - temp) / 1000.0 + fw * _RHO_W * _C_PW * (_TW - temp) / 1000.0
          - f_evp * rho_b * _C_PW / 1000.0 - _DH_EVAP * f_evp * _RHO_W / 1000.0 + q_rxn + p_total
          - q_cool - q_heat - _U_JACKET * _A_C * (temp - _TAIR))
    dy[T] = dq / ((vol / 1000.0) * _C_PW * rho_b)
    dy[Q] = dq

    dy[VISC] = (3.0 * a_0 ** (1.0 / 3.0) * (1.0 / (1.0 + math.exp(-_K1_VIS * (t - _T1_VIS))))
                * (1.0 / (1.0 + math.exp(-_K2_VIS * (t - _T2_VIS)))) - _K3 * fw)
    dy[AGE] = total_x
    dy[A0] = da0
    dy[A1] = da1
    dy[A3] = da3
    dy[A4] = da4
    dy[N0] = dn0
    dy[NM] = dnm
    dy[PHI0] = dphi0

    # CO2 in the off-gas and dissolved
    cer = (a_0 + a_1) * _Q_CO2 * vol
    dy[CO2OUT] = (_GAS_CO2 * fg * _C_CO2_IN + cer - _GAS_CO2 * fg * y[CO2OUT]) / (vg * _GAS_HOLDUP)
    henry_co2 = math.exp(11.25 - 395.9 / (temp - 175.9)) / 4400.0
    c_star_co2 = total_pressure * y[CO2OUT] / henry_co2
    dy[CO2D] = kla * _DELTA_C_0 * (c_star_co2 - y[CO2D]) - y[CO2D] * dil

    dy[PAA] = fpaa * p[P_PAA_C] / vol - _Y_PAA_P * dp - _Y_PAA_X * dx - _M_PAA * y[P] - y[PAA] * dil

    n_growth = (-r_b0 - r_e1 - r_d1 - r_d4) * _Y_NX
    dy[NH3] = (n_growth - dp * _Y_NP - _M_N * total_x + p[P_N_CONC_PAA] * fpaa / vol
               + _N_CONC_OIL * foil / vol - y[NH3] * dil)
    dy[MUP_INT] = mu_p
    dy[MUX_INT] = mu_e

    if want_diag:
        if s_broth <= 0.0:  # uptake is flat below zero sugar
            diag[0] = -dil
        ke = (_K_E + s) * (_K_E + s)
        kb = (_K_B + s) * (_K_B + s)
        kd = (k_diff + s) * (k_diff + s)
        kv = (_K_V + s) * (_K_V + s)
        dp_inhib = -p_inhib * (s - _MEAN_P) / (_P_STD_DEV * _P_STD_DEV)
        if s_broth > 0.0:
            diag[0] = (-_Y_SX * mu_e * a_0 * _K_E / ke - _Y_SX * mu_a0 * a_1 * _K_B / kb + _M_S * a_0 / kd
                       - _M_S * _RHO_A0 * v_a1 * _K_V / kv
                       - _Y_SP * mu_p * _RHO_A0 * v_a1 * do2_inhib_p * paa_inhib_p * dp_inhib - dil)
        diag[1] = -kla - dil
        diag[2] = -q_out * (1.0 + y[O2] / (1.0 - y[O2] - y[CO2OUT] / 100.0)) / (vg * _GAS_HOLDUP)
        diag[3] = -_GAS_CO2 * fg / (vg * _GAS_HOLDUP)
        diag[4] = -kla * _DELTA_C_0 - dil
