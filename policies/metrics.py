"""The evaluation protocol's metrics.

Tracking errors exactly as the method paper defines them, for a tracked
variable y against a target y* over the T samples of a batch (t in hours):

    MAE  = 1/T sum |y* - y_t|          MSE  = 1/T sum (y* - y_t)^2
    ITAE = 1/T sum t |y* - y_t|        ITSE = 1/T sum t (y* - y_t)^2

Units: MAE in the variable's unit, MSE in its square, ITAE in h times it,
ITSE in h times its square. Defaults: biomass X against 25 g/L (about the
highest biomass of IndPenSim's batches) and penicillin P against 30 g/L (the
IndPenSim MPC literature's set-point).
"""
from __future__ import annotations

import numpy as np

DEFAULT_TARGETS = {"X": 25.0, "P": 30.0}
#: broth viscosity above which a step counts as a viscosity violation (cP): no batch of the default
#: dataset (recipe, operator, APC and fault batches, seeds 1-100) reaches it (their highest: 108 cP).
#: A policy that games the yield reward can drive the broth there (RL on PenSimPy has seen it)
VISCOSITY_LIMIT = 110.0


def tracking(y: np.ndarray, target: float, t_h: np.ndarray) -> dict[str, float]:
    """MAE, MSE, ITAE and ITSE of samples y at times t_h against a constant target."""
    y = np.asarray(y, dtype=float)
    t = np.asarray(t_h, dtype=float)
    if y.shape != t.shape or y.ndim != 1 or y.size == 0:
        raise ValueError(f"y and t_h must be equal-length 1-D arrays (got {y.shape} and {t.shape})")
    e = target - y
    return {"MAE": float(np.mean(np.abs(e))), "MSE": float(np.mean(e ** 2)),
            "ITAE": float(np.mean(t * np.abs(e))), "ITSE": float(np.mean(t * e ** 2))}


def batch_metrics(rows: dict[str, np.ndarray], targets: dict[str, float] | None = None,
                  violations: int = 0) -> dict:
    """Yield, final P, tracking metrics and constraint counts of one batch's rows (t = 0 excluded)."""
    targets = targets or DEFAULT_TARGETS
    t = np.asarray(rows["t_h"], dtype=float)
    sel = t > 0
    out = {"yield_kg": float(np.nansum(rows["yield_kg"])), "final_P_g_L": float(rows["P"][-1]),
           "constraint_violations": int(violations), "plant_steps": int(sel.sum())}
    if "viscosity" in rows:
        visc = np.asarray(rows["viscosity"], dtype=float)[sel]
        out["viscosity_max"] = float(np.nanmax(visc)) if np.isfinite(visc).any() else float("nan")
        out["viscosity_violations"] = int((visc > VISCOSITY_LIMIT).sum())
    for name, target in targets.items():
        for k, v in tracking(np.asarray(rows[name])[sel], target, t[sel]).items():
            out[f"{name}_{k}"] = v
    return out


def summarize(per_batch: list[dict]) -> dict:
    """Mean and std over batches of every metric."""
    keys = per_batch[0].keys()
    out = {}
    for k in keys:
        v = np.array([b[k] for b in per_batch], dtype=float)
        out[k] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0}
    return out


def paired_interval(a, b) -> tuple[float, float, float]:
    """The mean of a - b over paired samples (seeds, batches) and its 95 % t-interval (NaN bounds below 2 pairs)."""
    from scipy import stats

    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired samples must be equal-length 1-D sequences (got {a.shape} and {b.shape})")
    d = a - b
    m = float(d.mean())
    if d.size < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
    return m, m - h, m + h
