"""Seeded initial conditions, seeded parameters and the filtered disturbances.

The scheme is PenSimPy's, reproduced exactly so that seed s here is seed s
there: with base b = 31 + s, each seeded quantity draws one standard normal
from a fresh legacy ``numpy.random.RandomState(b + offset)``; the eight
disturbance channels share one white-noise sequence from ``RandomState(s)``,
scaled per channel and low-pass filtered by y[n] = 0.995 y[n-1] + 0.005 x[n].
The legacy generator is required for that parity; it is created per seed and
never global.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from . import model as m

#: IndPenSim draws one disturbance value per 12-min step (1150 + 1 of them)
DIST_STEP_H = 0.2
N_DIST = 1151
DIST_NAMES = ("mu_p", "mu_x", "c_s", "c_oil", "abc", "PAA_c", "Tcin", "O2_in")
DIST_SCALES = np.array([0.03, 0.25, 1500.0, 300.0, 0.2, 300000.0, 100.0, 0.02])
#: the low-pass filter of the shared white noise: y[n] = DIST_POLE y[n-1] + DIST_GAIN x[n]
DIST_POLE, DIST_GAIN = 0.995, 0.005

#: seeded parameters, in the order of the engine's base-parameter array
BASE_NAMES = ("mu_p", "mu_x", "alpha_kla", "N_conc_paa", "PAA_c")
#: their population means (the centres of ``seeded``'s draws)
NOMINAL_BASE = (0.041, 0.41, 85.0, 150000.0, 530000.0)


def _draw(rs: np.random.RandomState, b: int) -> float:
    # re-seeding a legacy generator equals a fresh RandomState(b), and is 40x cheaper
    rs.seed(b)
    return float(rs.randn(1)[0])


@dataclass(frozen=True)
class Seeded:
    """What a seed fixes for one batch: initial state, parameters, disturbances."""

    seed: int
    y0: np.ndarray          # (33,) initial state
    base: np.ndarray        # (5,) mu_p, mu_x max, alpha_kla, N_conc_paa, PAA_c
    dist: np.ndarray        # (1151, 8) filtered disturbances per 12-min interval

    def initial_conditions(self) -> dict[str, float]:
        """The seeded values with their PenSimPy names (for cards and checks)."""
        y0 = self.y0
        return {
            "mux": self.base[1], "mup": self.base[0], "S0": y0[m.S], "DO2_0": y0[m.DO2],
            "X0": y0[m.A0] + y0[m.A1], "V0": y0[m.V], "Wt0": y0[m.WT],
            "CO2outgas0": y0[m.CO2OUT], "O2_0": y0[m.O2], "pH0": -np.log10(y0[m.H]),
            "T0": y0[m.T], "a0_0": y0[m.A0], "a1_0": y0[m.A1], "PAA0": y0[m.PAA],
            "NH3_0": y0[m.NH3], "alpha_kla": self.base[2], "N_conc_paa": self.base[3],
            "PAA_c": self.base[4],
        }


#: the largest seed: PenSimPy's scheme seeds legacy generators with seed + offsets up to 64 (below 2**32)
MAX_SEED = 2**32 - 1 - 64


def seeded(seed: int) -> Seeded:
    """Initial state, seeded parameters and disturbance sequence of one seed."""
    if seed < 0 or seed > MAX_SEED:
        raise ValueError(f"seed {seed} is out of range (0 .. {MAX_SEED})")
    b = 31 + seed
    rs = np.random.RandomState()
    x_init = 0.5 + 0.05 * _draw(rs, b)
    mux = 0.41 + 0.025 * _draw(rs, b)
    mup = 0.041 + 0.0025 * _draw(rs, b + 1)
    y0 = np.zeros(m.N_STATES)
    y0[m.S] = 1 + 0.1 * _draw(rs, b + 2)
    y0[m.DO2] = 15 + 0.5 * _draw(rs, b + 3)
    # b + 4 draws an initial total biomass that IndPenSim logs but does not integrate
    y0[m.V] = 5.800e4 + 500 * _draw(rs, b + 5)
    y0[m.WT] = 6.2e4 + 500 * _draw(rs, b + 6)
    y0[m.CO2OUT] = 0.038 + 0.001 * _draw(rs, b + 7)
    y0[m.O2] = 0.20 + 0.05 * _draw(rs, b + 8)
    y0[m.H] = 10 ** (-(6.5 + 0.1 * _draw(rs, b + 9)))
    y0[m.T] = 297 + 0.5 * _draw(rs, b + 10)
    y0[m.VISC] = 4.0
    y0[m.A0] = x_init * (1.0 / 3.0)
    y0[m.A1] = x_init * (2.0 / 3.0)
    y0[m.PAA] = 1400 + 50 * _draw(rs, b + 12)
    y0[m.NH3] = 1700 + 50 * _draw(rs, b + 13)
    alpha_kla = 85 + 10 * _draw(rs, b + 14)
    paa_c = 530000 + 20000 * _draw(rs, b + 15)
    n_conc_paa = 150000 + 2000 * _draw(rs, b + 16)
    rs.seed(seed)
    white = rs.randn(N_DIST)  # PenSimPy draws randn(1151, 1): the same stream
    dist = lfilter([DIST_GAIN], [1.0, -DIST_POLE], white[:, None] * DIST_SCALES[None, :], axis=0)
    return Seeded(seed, y0, np.array([mup, mux, alpha_kla, n_conc_paa, paa_c]), np.ascontiguousarray(dist))


def redraw_disturbances(dist: np.ndarray, known: int, rng: np.random.Generator) -> np.ndarray:
    """The same disturbance process with rows 0..known kept and a fresh future drawn.

    ``dist`` (..., N_DIST, 8) are seeded sequences; every row after ``known``
    continues the filter from row ``known`` with new white noise from ``rng``,
    as a plant whose past disturbances are known but whose future is not.
    """
    dist = np.asarray(dist, dtype=np.float64)
    if dist.shape[-2:] != (N_DIST, len(DIST_NAMES)):
        raise ValueError(f"disturbances have shape {dist.shape}, expected (..., {N_DIST}, {len(DIST_NAMES)})")
    known = int(np.clip(known, 0, N_DIST - 1))
    z = dist[..., 0] / DIST_SCALES[0]          # the one filtered sequence every channel scales
    out = z.copy()
    white = rng.standard_normal(z.shape[:-1] + (N_DIST - 1 - known,))
    for i, n in enumerate(range(known + 1, N_DIST)):
        out[..., n] = DIST_POLE * out[..., n - 1] + DIST_GAIN * white[..., i]
    full = out[..., None] * DIST_SCALES
    full[..., :known + 1, :] = dist[..., :known + 1, :]   # the past exactly as given
    return np.ascontiguousarray(full)
