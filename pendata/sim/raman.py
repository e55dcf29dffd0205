"""Simulated Raman spectra of the broth, seeded and reproducible.

A spectrum is a sum of band shapes scaled by the broth composition, a
fluorescence background that grows with biomass and viscosity, a slowly
wandering baseline and detector noise:

    I(nu) = F(nu) (1 + 0.02 X + 0.004 viscosity) + sum_c  c_c B_c(nu)  + W(nu) + e(nu)

Bands (Lorentzian, positions in 1/cm) follow the main Raman bands of each
species: glucose (1125, 1060, 911, 520, 420), phenylacetic acid (1003 ring
breathing, 1030, 1600, 620), penicillin G (1003, 1605, 1775 beta-lactam C=O),
biomass (1660 amide I, 1450 CH2, 1003 phenylalanine) and water (1640 bending,
constant). The model is ours, not IndPenSim's: IndPenSim loads a measured
reference spectrum and draws unseeded noise; the channel, grid (200-2399 /cm,
1 /cm) and linear concentration response are what PAT models need.

Randomness: one ``numpy.random.Generator`` per batch, seeded from the batch
seed and a fixed stream tag, so spectra depend on nothing but the seed and the
trajectory.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import savgol_filter

WAVENUMBERS = np.arange(200.0, 2400.0, 1.0)
N_WAVENUMBERS = WAVENUMBERS.size
_STREAM = 0x52414D41  # "RAMA": keeps Raman noise independent of every other seeded stream

# (position, half width, relative height) per band
_BANDS = {
    "S": ((1125, 18, 1.0), (1060, 20, 0.8), (911, 15, 0.45), (520, 16, 0.5), (420, 14, 0.35)),
    "PAA": ((1003, 6, 1.0), (1030, 8, 0.35), (1600, 10, 0.3), (620, 9, 0.2)),
    "P": ((1003, 6, 0.8), (1605, 10, 0.5), (1775, 12, 0.45)),
    "X": ((1660, 30, 0.6), (1450, 22, 0.5), (1003, 6, 0.3)),
}
# counts per unit of each channel's own unit (S, P, X in g/L; PAA in mg/L)
_GAIN = {"S": 900.0, "PAA": 1.6, "P": 120.0, "X": 60.0}
_WATER = ((1640, 45, 1500.0),)
SPECIES = tuple(_BANDS)


def _lorentz(nu0: float, hw: float) -> np.ndarray:
    return 1.0 / (1.0 + ((WAVENUMBERS - nu0) / hw) ** 2)


def _basis() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    bands = np.stack([
        _GAIN[name] * sum(h * _lorentz(nu, w) for nu, w, h in _BANDS[name]) for name in SPECIES
    ])
    water = sum(h * _lorentz(nu, w) for nu, w, h in _WATER)
    fluorescence = 4000.0 * np.exp(-((WAVENUMBERS - 1700.0) / 1400.0) ** 2) + 800.0
    return bands, water, fluorescence


_BANDS_B, _WATER_B, _FLUOR_B = _basis()


def spectra(columns: dict[str, np.ndarray], seed: int, first_row: int = 0) -> np.ndarray:
    """Spectra (rows x N_WAVENUMBERS, float32) for rows of one batch.

    ``columns`` holds per-row S, PAA, P, X and viscosity; ``first_row`` is the
    index of its first row in the batch. Row r's noise comes from its own
    stream (seed, r), so spectra made step by step equal those made at once.
    """
    conc = np.stack([np.nan_to_num(np.asarray(columns[name], dtype=float)) for name in SPECIES], axis=1)
    n = conc.shape[0]
    x = np.nan_to_num(np.asarray(columns["X"], dtype=float))
    visc = np.nan_to_num(np.asarray(columns["viscosity"], dtype=float))
    background = (1.0 + 0.02 * x + 0.004 * visc)[:, None] * _FLUOR_B[None, :]
    draws = np.empty((2, n, N_WAVENUMBERS))
    for r in range(n):
        rng = np.random.default_rng([int(seed), _STREAM, first_row + r])
        draws[:, r, :] = rng.standard_normal((2, N_WAVENUMBERS))
    # baseline wander: a smoothed random walk along the wavenumber axis, per spectrum
    wander = uniform_filter1d(np.cumsum(draws[0], axis=1), 51, axis=1)
    wander -= wander.mean(axis=1, keepdims=True)
    out = conc @ _BANDS_B + _WATER_B[None, :] + background + 3.0 * wander + 15.0 * draws[1]
    return out.astype(np.float32)


# ---------------------------------------------------------------- calibration
def preprocess(spec: np.ndarray) -> np.ndarray:
    """Savitzky-Golay first derivative (window 15, order 2): removes the smooth background."""
    return savgol_filter(np.asarray(spec, dtype=np.float64), 15, 2, deriv=1, axis=-1)


@dataclass(frozen=True)
class PLS:
    """A PLS1 calibration (NIPALS) from preprocessed spectra to one concentration."""

    x_mean: np.ndarray
    y_mean: float
    coef: np.ndarray
    n_components: int

    @classmethod
    def fit(cls, spec: np.ndarray, y: np.ndarray, n_components: int = 6) -> PLS:
        """Fit on spectra (samples x wavenumbers) and reference values y."""
        x = preprocess(spec)
        x_mean = x.mean(axis=0)
        y = np.asarray(y, dtype=np.float64)
        y_mean = float(y.mean())
        xr = x - x_mean
        yr = y - y_mean
        w_all, p_all, q_all = [], [], []
        for _ in range(n_components):
            w = xr.T @ yr
            w /= np.linalg.norm(w)
            t = xr @ w
            tt = t @ t
            p = xr.T @ t / tt
            q = yr @ t / tt
            xr = xr - np.outer(t, p)
            yr = yr - q * t
            w_all.append(w)
            p_all.append(p)
            q_all.append(q)
        w_m, p_m, q_v = np.array(w_all).T, np.array(p_all).T, np.array(q_all)
        coef = w_m @ np.linalg.solve(p_m.T @ w_m, q_v)
        return cls(x_mean, y_mean, coef, n_components)

    def predict(self, spec: np.ndarray) -> np.ndarray:
        """Concentrations of spectra (samples x wavenumbers)."""
        return (preprocess(spec) - self.x_mean) @ self.coef + self.y_mean
