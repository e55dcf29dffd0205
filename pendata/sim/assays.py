"""Offline laboratory assays: IndPenSim's sampling scheme, actually recorded.

IndPenSim assays NH3, viscosity, PAA, P and X at 1 h, every 12 h and at the end
of the batch; each result is reported 4 steps (0.8 h) after its sample was
taken. PenSimPy meant to record them but its exact float test on the step time
never fires; here they are recorded. The row of an assay carries the sampled
values and ``offline_t_h``, the time the sample was taken; other rows are NaN.
"""
from __future__ import annotations

import numpy as np

ASSAY_EVERY_H = 12.0
ASSAY_DELAY_H = 0.8
FIRST_ASSAY_H = 1.0


def assay_rows(t_h: np.ndarray, delay_h: float = ASSAY_DELAY_H) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the rows that report an assay, and of the rows their samples come from.

    ``t_h`` are the row times of one batch (t = 0 first, if present). An assay
    due at time T is reported on the first row at or after T; its sample is the
    row ``round(delay / dt)`` rows earlier (at least one).
    """
    t_end = t_h[-1]
    due = np.concatenate(([FIRST_ASSAY_H], np.arange(ASSAY_EVERY_H, t_end, ASSAY_EVERY_H), [t_end]))
    report = np.unique(np.searchsorted(t_h, due - 1e-9, side="left"))
    report = report[report < len(t_h)]
    dt = float(np.median(np.diff(t_h))) if len(t_h) > 1 else 1.0
    lag = max(1, int(round(delay_h / dt)))
    report = report[report - lag >= 0]
    return report, report - lag


def record_assays(columns: dict[str, np.ndarray], t_h: np.ndarray,
                  channels: tuple[str, ...] = ("X", "P", "PAA", "NH3", "viscosity")) -> dict[str, np.ndarray]:
    """The ``<channel>_offline`` columns and ``offline_t_h`` of one batch."""
    report, sample = assay_rows(t_h)
    out = {}
    for name in channels:
        col = np.full(len(t_h), np.nan)
        col[report] = columns[name][sample]
        out[f"{name}_offline"] = col
    when = np.full(len(t_h), np.nan)
    when[report] = t_h[sample]
    out["offline_t_h"] = when
    return out
