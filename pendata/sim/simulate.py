"""Whole-batch simulation: seeds and a recipe in, per-step rows and yields out."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from .. import schema
from . import raman as raman_mod
from .assays import record_assays
from .engine import RECORD, RTOL, Engine, Settings, SimulationError
from .recipes import Recipe

_INT_COLUMNS = {"batch": pa.int64(), "fault": pa.int8(), "failed": pa.int8()}


@dataclass(frozen=True)
class SimResult:
    """Outcome of :func:`simulate`."""

    seeds: np.ndarray           # (batches,)
    yields: np.ndarray          # (batches,) kg; NaN where the integration failed
    failed_at_h: np.ndarray     # (batches,) time of failure, NaN when the batch finished
    table: pa.Table             # one row per batch and step, columns of pendata.schema
    raman: np.ndarray | None    # (batches, rows, wavenumbers) float32 when asked for

    @property
    def failed(self) -> np.ndarray:
        """Seeds whose integration failed."""
        return self.seeds[np.isfinite(self.failed_at_h)]


def simulate(seeds: Sequence[int] | np.ndarray, recipe: Recipe | Sequence[Recipe] | None = None,
             dt_minutes: float = 12.0, fault: int | Sequence[int] = 0, raman: bool = False,
             paa_control: bool | Sequence[bool] = True, timing: str = "exact", include_initial: bool = True,
             rtol: float = RTOL, method: str = "etdrk4", inputs: np.ndarray | None = None) -> SimResult:
    """Simulate whole batches, one per seed, under a recipe (IndPenSim's default if None).

    ``paa_control`` turns on IndPenSim's PAT loop (PAA held at 1200 after 10 h),
    PenSimPy's default. ``timing="pensimpy"`` reproduces PenSimPy's step lengths
    (its float-arange defect) for comparison with its files. ``inputs``
    (batches x steps x 7) overrides the recipe with explicit manipulated inputs.
    """
    seeds = np.atleast_1d(np.asarray(seeds, dtype=np.int64))
    engine = Engine(dt_minutes, method=method, rtol=rtol, timing=timing)
    rows0 = engine.reset(seeds, Settings(fault=np.asarray(fault), paa_control=np.asarray(paa_control)))
    n = seeds.size
    if inputs is None:
        if recipe is None or isinstance(recipe, Recipe):
            recipes = [recipe if recipe is not None else Recipe()] * n
        else:
            recipes = list(recipe)
        if len(recipes) != n:
            raise SimulationError(f"{len(recipes)} recipes for {n} seeds")
        cache: dict[int, np.ndarray] = {}
        inputs = np.stack([cache.setdefault(id(r), r.table(engine.dt_h, engine.n_steps)) for r in recipes])
    rec = engine.run(inputs)
    return finish(engine, rows0, rec, raman, include_initial)


_RAMAN_INPUTS = ("S", "PAA", "P", "X", "viscosity")


def finish(engine: Engine, rows0: np.ndarray, rec: np.ndarray, raman: bool | np.ndarray = False,
           include_initial: bool = True) -> SimResult:
    """A SimResult from an engine's t = 0 rows and step rows (batches x steps x record).

    ``raman`` is False, True (synthesise spectra now) or spectra already made
    for every row including t = 0 (batches x steps + 1 x wavenumbers).
    """
    seeds = engine.seeds
    rec_all = np.concatenate([rows0[:, None, :], rec], axis=1)
    if not include_initial:
        rec_all = rec_all[:, 1:]
    k0 = 0 if include_initial else 1
    t_h = np.arange(k0, engine.n_steps + 1) * engine.dt_s / 3600.0
    dt_h = np.full(t_h.size, engine.dt_h)
    if include_initial:
        dt_h[0] = 0.0
    failed = rec_all[:, :, RECORD.index("failed")] > 0.5
    yields = np.where(failed.any(axis=1), np.nan, np.nansum(rec_all[:, :, RECORD.index("yield_kg")], axis=1))
    first = np.where(failed.any(axis=1), t_h[np.argmax(failed, axis=1)], np.nan)
    table = to_table(seeds, t_h, dt_h, rec_all)
    spectra = None
    if isinstance(raman, np.ndarray):
        spectra = raman if include_initial else raman[:, 1:]
    elif raman:
        spectra = np.stack([raman_mod.spectra({c: rec_all[i, :, RECORD.index(c)] for c in _RAMAN_INPUTS}, int(s),
                                              first_row=k0)
                            for i, s in enumerate(seeds)])
    return SimResult(seeds, yields, first, table, spectra)


def batch_columns(t_h: np.ndarray, dt_h: np.ndarray, rec_b: np.ndarray) -> dict[str, np.ndarray]:
    """The schema's columns (but batch) of one batch from its record rows."""
    cols = {name: rec_b[:, i] for i, name in enumerate(RECORD)}
    cols["t_h"] = t_h
    cols["dt_h"] = dt_h
    cols.update(record_assays(cols, t_h))
    return cols


def to_table(seeds: np.ndarray, t_h: np.ndarray, dt_h: np.ndarray, rec: np.ndarray) -> pa.Table:
    """The per-step table (batch-major) of a group of batches."""
    n, r, _ = rec.shape
    per_batch = [batch_columns(t_h, dt_h, rec[i]) for i in range(n)]
    arrays = {}
    for name in schema.NAMES:
        if name == "batch":
            arrays[name] = pa.array(np.repeat(seeds, r), type=pa.int64())
            continue
        col = np.concatenate([pb[name] for pb in per_batch])
        if name in _INT_COLUMNS:
            # rows of a failed batch are NaN: they carry failed = 1 and no fault flag
            arrays[name] = pa.array(np.nan_to_num(col, nan=0.0).astype(np.int8), type=_INT_COLUMNS[name])
        else:
            arrays[name] = pa.array(col, type=pa.float64())
    fields = [pa.field(c.name, arrays[c.name].type, metadata={"unit": c.unit, "kind": c.kind,
                                                               "long_name": c.long_name})
              for c in schema.CHANNELS]
    return pa.Table.from_arrays([arrays[c.name] for c in schema.CHANNELS], schema=pa.schema(fields))
