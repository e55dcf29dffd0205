"""Dataset variants: another sampling rate, irregular sampling, Kalman state estimates.

A variant is an ordinary dataset (same layout, loader, verify, card) whose
manifest names its parent's id and fingerprint and the transform:

- ``resample``: a finer control interval re-simulates the parent's batches
  (same seeds, recipes, PRBS and disturbances; exact, not interpolated). A
  coarser interval that is a multiple of the parent's decimates the parent:
  the rows are the parent's states at the coarse times, inputs their mean
  over each interval and yields their sum, so every batch stays the very
  same batch seen less often (re-simulating with a coarser control hold
  would change the batch itself).
- ``irregular``: the parent's batches re-simulated at 1 min, then observed at
  jittered times with dropouts; online measurements get sensor noise (the
  truth kept as ``<channel>_true``); offline assays are sampled every 8-16 h
  and reported 1-4 h later, with assay noise.
- ``kalman``: UKF or EKF estimates (``<channel>_hat``, ``<channel>_std``; with
  smoothing ``<channel>_smooth``, ``<channel>_smooth_std``) of X, P, S, PAA,
  NH3 and viscosity next to the truth (:mod:`pendata.estimation`).
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__, schema, store
from .build import ConfigError, Outcome, Spec, build
from .schema import BATCH_HOURS
from .strategies import Plan

TRANSFORMS = ("resample", "irregular", "kalman")
UNIT_BATCHES = 10
FINE_MINUTES = 1

#: sensor noise of the irregular variant (standard deviation; "rel" = fraction of the value)
ONLINE_NOISE = {"DO2": 0.2, "pH": 0.01, "T": 0.05, "O2": 0.0005, "CO2outgas": 0.01}
ONLINE_NOISE_REL = {"V": 0.002, "Wt": 0.001}
ASSAY_NOISE_REL = {"X": 0.05, "P": 0.03, "PAA": 0.05, "NH3": 0.05, "viscosity": 0.08}
ASSAY_FIRST_H = (2.0, 6.0)
ASSAY_GAP_H = (8.0, 16.0)
ASSAY_DELAY_H = (1.0, 4.0)
_STREAM_IRREGULAR = 0x495252  # "IRR"

_INPUTS = ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw", "Fpaa", "Fa", "Fb", "Fc", "Fh")
_NEED_KALMAN = (*_INPUTS, "t_h", "DO2", "O2", "CO2outgas", "V", "pH", "T", "Wt",
                "X_offline", "P_offline", "PAA_offline", "NH3_offline", "viscosity_offline", "offline_t_h",
                "X", "P", "S", "PAA", "NH3", "viscosity")


def parse_rate(text: str) -> float:
    """'6min' -> 6.0 (minutes)."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*min", text.strip())
    if not m:
        raise ConfigError(f"--resample {text!r}: expected a rate like 6min, 24min or 60min")
    return float(m.group(1))


@dataclass(frozen=True)
class VariantConfig:
    """What defines a variant's content: its parent and the transform."""

    parent_id: str
    parent_fingerprint: str
    transform: str
    dt_minutes: float | None = None     # resample
    jitter: float = 0.3                 # irregular: +- fraction of the parent interval
    dropout: float = 0.05               # irregular: probability that an online sample is missing
    seed: int = 0                       # irregular: noise and timing
    method: str = "ukf"                 # kalman
    smooth: bool = False                # kalman
    generator: str = f"pendata {__version__}"

    def __post_init__(self) -> None:
        if self.transform not in TRANSFORMS:
            raise ConfigError(f"unknown transform {self.transform!r} (choose {', '.join(TRANSFORMS)})")
        if self.transform == "resample":
            from .sim.engine import SimulationError, check_dt_minutes

            try:
                check_dt_minutes(self.dt_minutes)
            except SimulationError as exc:
                raise ConfigError(f"--resample: {exc}") from None
        if self.transform == "irregular":
            if not (0 <= self.jitter < 0.5):
                raise ConfigError(f"--jitter {self.jitter}: must be in [0, 0.5) of the sampling interval")
            if not (0 <= self.dropout < 0.5):
                raise ConfigError(f"--dropout {self.dropout}: must be in [0, 0.5)")
            if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
                raise ConfigError(f"--seed {self.seed}: must be an integer in 0 .. 2^63 - 1")
        if self.transform == "kalman" and self.method not in ("ukf", "ekf"):
            raise ConfigError(f"--kalman {self.method!r}: choose ukf or ekf")

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items()}
        keep = {"resample": ("dt_minutes",), "irregular": ("jitter", "dropout", "seed"),
                "kalman": ("method", "smooth")}[self.transform]
        for k in ("dt_minutes", "jitter", "dropout", "seed", "method", "smooth"):
            if k not in keep:
                d.pop(k)
        if self.transform == "irregular":
            d["noise"] = {"online_sd": ONLINE_NOISE, "online_rel_sd": ONLINE_NOISE_REL,
                          "assay_rel_sd": ASSAY_NOISE_REL, "assay_first_h": ASSAY_FIRST_H,
                          "assay_gap_h": ASSAY_GAP_H, "assay_delay_h": ASSAY_DELAY_H}
        return d

    @property
    def tag(self) -> str:
        if self.transform == "resample":
            return f"{self.dt_minutes:g}min".replace(".", "p")
        if self.transform == "irregular":
            return "irregular"
        return self.method + ("-smooth" if self.smooth else "")


class VariantSpec(Spec):
    """A transform applied to every batch of a parent dataset."""

    def __init__(self, parent: Path, transform: str, **options) -> None:
        self.parent = parent
        self.pm = store.read_manifest(parent)
        cfg = VariantConfig(parent_id=self.pm["id"], parent_fingerprint=self.pm["fingerprint"],
                            transform=transform, **options)
        self.cfg = cfg
        self.batches = _read_batches(parent)
        self.ids = [int(b) for b in self.batches.column("batch")]
        self.parent_dt = _parent_dt(self.pm)
        step_cols = pq.read_schema(next(iter(_step_files(parent)))).names
        if transform == "resample":
            self.mode = "resimulate" if cfg.dt_minutes < self.parent_dt or not _multiple(cfg.dt_minutes,
                                                                                          self.parent_dt) \
                else "decimate"
            if self.mode == "resimulate" and "recipe_json" not in self.batches.column_names:
                raise ConfigError(f"{parent}: no recipes in its batch table, cannot re-simulate it")
            if self.mode == "resimulate" and self.pm["config"].get("transform") is not None:
                raise ConfigError(f"{parent}: re-simulating needs a generated dataset, not a variant")
        if transform == "irregular":
            if self.pm["config"].get("transform") is not None:
                raise ConfigError(f"{parent}: an irregular variant is made from a generated dataset")
            if abs(self.parent_dt - round(self.parent_dt)) > 1e-9:
                raise ConfigError(f"{parent}: its interval of {self.parent_dt} min is not a whole number of minutes")
        if transform == "kalman":
            missing = [c for c in _NEED_KALMAN if c not in step_cols]
            if missing:
                raise ConfigError(f"{parent}: cannot filter it, it lacks the column(s) {', '.join(missing)}")
        self.pls = None

    # -- Spec
    def describe(self) -> str:
        c = self.cfg
        if c.transform == "resample":
            how = ("re-simulated at the finer interval (same seeds, recipes and disturbances)"
                   if self.mode == "resimulate" else "decimated from the parent (same batches, sampled less often)")
            return f"The parent's batches at a {c.dt_minutes:g}-min interval, {how}."
        if c.transform == "irregular":
            return (f"The parent's batches observed at irregular times: every {self.parent_dt:g} min +- "
                    f"{c.jitter:g} of the interval, {c.dropout:.0%} of samples dropped, with sensor noise, and "
                    f"offline assays at uneven times, reported late, with assay noise (seed {c.seed}).")
        return (f"The parent's rows with {c.method.upper()} state estimates (mechanistic model, logged inputs, "
                f"online DO2 and off-gas, late offline assays){' and RTS-smoothed estimates' if c.smooth else ''}.")

    def config(self) -> dict:
        return self.cfg.to_dict()

    def lineage(self) -> dict:
        return {"id": self.pm["id"], "fingerprint": self.pm["fingerprint"], "transform": _describe(self.cfg)}

    def units(self) -> list[list[int]]:
        n = len(self.ids)
        return [list(range(i, min(n, i + UNIT_BATCHES))) for i in range(0, n, UNIT_BATCHES)]

    def prepare(self) -> None:
        pc = self.pm["config"]
        if self.cfg.transform == "resample" and self.mode == "resimulate" and pc.get("raman"):
            from .strategies import calibrate_paa

            if "apc" in self.batches.column("strategy").to_pylist():
                self.pls, _ = calibrate_paa(pc["seed"], self.cfg.dt_minutes)

    def compute(self, u: int):
        idx = self.units()[u]
        meta = self.batches.take(pa.array(idx))
        t = self.cfg.transform
        if t == "resample":
            return self._resimulate(meta) if self.mode == "resimulate" else self._decimate(meta)
        if t == "irregular":
            return self._irregular(meta)
        return self._kalman(meta)

    def extra_summary(self, batches: pa.Table) -> dict:
        t = self.cfg.transform
        if t == "resample":
            self._card_batches = batches.to_pydict()
            d = np.asarray(batches.column("yield_diff_pct"))
            ok = np.isfinite(d)
            return {"yield_diff_pct": {"median_abs": float(np.median(np.abs(d[ok]))) if ok.any() else None,
                                       "max_abs": float(np.max(np.abs(d[ok]))) if ok.any() else None},
                    "resample_mode": self.mode}
        if t == "irregular":
            return {"mean_dt_h": float(np.nanmean(np.asarray(batches.column("mean_dt_h")))),
                    "assays_per_batch": float(np.mean(np.asarray(batches.column("n_assays"))))}
        return {"kalman": _kalman_summary(batches, self.cfg.smooth)}

    def card_sections(self, summary: dict) -> list[str]:
        t = self.cfg.transform
        if t == "resample":
            lines = _resample_card(self, summary)
        elif t == "irregular":
            lines = _irregular_card(self, summary)
        else:
            lines = _kalman_card(self, summary)
        carried = t == "resample" and (self.mode == "decimate" or self.pm["config"].get("raman"))
        if (self.parent / "raman.h5").exists() and not carried:
            lines += ["Raman spectra are not carried by this transform; the parent's `raman.h5` holds them.", ""]
        return lines

    # -- transforms
    def _plans(self, meta: pa.Table) -> list[Plan]:
        from .sim.recipes import Recipe

        d = meta.to_pydict()
        return [Plan(int(b), s, int(f), bool(p), Recipe.from_json(r),
                     tuple(tuple(x) for x in json.loads(pr)))
                for b, s, f, p, r, pr in zip(d["batch"], d["strategy"], d["fault"], d["paa_control"],
                                              d["recipe_json"], d["prbs_json"])]

    def _resimulate(self, meta: pa.Table):
        from .generate import GenerateConfig, compute_unit

        pc = self.pm["config"]
        gc = GenerateConfig.from_dict({**pc, "dt_minutes": self.cfg.dt_minutes})
        steps, batches, spectra = compute_unit(gc, self._plans(meta), meta.column("split").to_pylist(), self.pls)
        return steps, _with_parent_yield(batches, meta), spectra

    def _decimate(self, meta: pa.Table):
        factor = int(round(self.cfg.dt_minutes / self.parent_dt))
        parent = _parent_rows(self.parent, meta)
        pieces = []
        keep = None
        for b in meta.column("batch").to_pylist():
            rows = parent[b]
            keep = np.arange(0, rows.num_rows, factor)
            pieces.append(_aggregate(rows, keep))
        spectra = None
        if (self.parent / "raman.h5").exists():     # the spectra of the kept rows
            import h5py

            with h5py.File(self.parent / "raman.h5") as h5:
                pos = {int(b): i for i, b in enumerate(h5["batch"][:])}
                spectra = np.stack([h5["intensity"][pos[b]][keep] for b in meta.column("batch").to_pylist()])
        return pa.concat_tables(pieces), _with_parent_yield(_with_yields(meta, pieces), meta), spectra

    def _irregular(self, meta: pa.Table):
        from .generate import GenerateConfig, compute_unit

        pc = self.pm["config"]
        gc = GenerateConfig.from_dict({**pc, "dt_minutes": float(FINE_MINUTES), "raman": False})
        fine, fine_meta, _ = compute_unit(gc, self._plans(meta), meta.column("split").to_pylist(), None)
        bcol = np.asarray(fine.column("batch"))
        pieces, extra = [], {"mean_dt_h": [], "n_assays": [], "dropped_fraction": []}
        for b in meta.column("batch").to_pylist():
            rows = fine.filter(pa.array(bcol == b))
            rng = np.random.default_rng([self.cfg.seed, b, _STREAM_IRREGULAR])
            table, info = _observe(rows, self.parent_dt, self.cfg.jitter, self.cfg.dropout, rng)
            pieces.append(table)
            for k in extra:
                extra[k].append(info[k])
        batches = _with_yields(fine_meta, pieces)
        for k, v in extra.items():
            batches = batches.append_column(k, pa.array(v, type=pa.float64()))
        return pa.concat_tables(pieces), batches, None

    def _kalman(self, meta: pa.Table):
        from .estimation import Estimator

        noise = _noise_for(self.pm)
        parent = _parent_rows(self.parent, meta)
        pieces, per_batch = [], []
        for b in meta.column("batch").to_pylist():
            rows = parent[b]
            cols = {c: rows.column(c).to_numpy(zero_copy_only=False) for c in _NEED_KALMAN}
            t, u, online, measured, assays = estimator_inputs(cols)
            est = Estimator(self.cfg.method, noise).run(t, u, online, measured, assays, smooth=self.cfg.smooth)
            for name, arr in est.items():
                rows = rows.append_column(name, pa.array(arr, type=pa.float64()))
            pieces.append(rows)
            per_batch.append(_batch_errors(cols, est, assays, self.cfg.smooth))
        batches = meta
        for k in per_batch[0]:
            batches = batches.append_column(k, pa.array([d[k] for d in per_batch], type=pa.float64()))
        return pa.concat_tables(pieces), batches, None


# ---------------------------------------------------------------- helpers
def _step_files(folder: Path):
    return [p for s in store.SPLITS if (p := folder / "data" / f"steps-{s}.parquet").exists()]


def _read_batches(folder: Path) -> pa.Table:
    parts = [pq.read_table(p) for s in store.SPLITS if (p := folder / "data" / f"batches-{s}.parquet").exists()]
    t = pa.concat_tables(parts, promote_options="default")
    order = np.argsort(np.asarray(t.column("batch")), kind="stable")
    return t.take(pa.array(order))


def _parent_dt(pm: dict) -> float:
    c = pm["config"]
    if "dt_minutes" in c and c.get("transform") in (None, "resample"):
        return float(c["dt_minutes"])
    return float("nan")


def _multiple(a: float, b: float) -> bool:
    r = a / b
    return abs(r - round(r)) < 1e-9 and round(r) >= 1


def _parent_rows(folder: Path, meta: pa.Table) -> dict[int, pa.Table]:
    want = set(meta.column("batch").to_pylist())
    out: dict[int, pa.Table] = {}
    for p in _step_files(folder):
        t = pq.read_table(p, filters=[("batch", "in", sorted(want))])
        if t.num_rows == 0:
            continue
        bcol = np.asarray(t.column("batch"))
        for b in sorted(set(bcol.tolist())):
            out[b] = t.filter(pa.array(bcol == b))
    return out


def _aggregate(rows: pa.Table, keep: np.ndarray) -> pa.Table:
    """Rows at the kept indices: states there, inputs averaged and yields summed since the previous kept row."""
    cols = {name: rows.column(name).to_numpy(zero_copy_only=False) for name in rows.column_names}
    t = cols["t_h"]
    out = {}
    starts = np.concatenate([[0], keep[:-1] + 1])
    ends = keep + 1
    dt = np.diff(np.concatenate([[t[keep[0]]], t[keep]]))
    for name, arr in cols.items():
        if name in _INPUTS:
            w = cols["dt_h"]
            vals = np.full(len(keep), np.nan)
            for i, (a, e) in enumerate(zip(starts, ends)):
                if keep[i] == 0:
                    continue
                seg = slice(max(a, 1), e)
                vals[i] = np.sum(arr[seg] * w[seg]) / np.sum(w[seg])
            out[name] = vals
        elif name == "yield_kg":
            out[name] = np.array([np.sum(arr[a:e]) if keep[i] else 0.0 for i, (a, e) in enumerate(zip(starts, ends))])
        elif name in ("fault", "failed"):
            out[name] = np.array([np.max(arr[a:e]) for a, e in zip(starts, ends)]).astype(arr.dtype)
        elif name == "dt_h":
            out[name] = dt
        elif name.endswith("_offline") or name == "offline_t_h":
            out[name] = _move_assays(arr, keep, starts, ends)
        else:
            out[name] = arr[keep]
    return pa.table({n: pa.array(out[n], type=rows.schema.field(n).type) for n in rows.column_names},
                    schema=rows.schema)


def _move_assays(arr: np.ndarray, keep, starts, ends) -> np.ndarray:
    # an assay reported between kept rows appears on the next kept row (its sample time is kept)
    out = np.full(len(keep), np.nan)
    for i, (a, e) in enumerate(zip(starts, ends)):
        seg = arr[a:e]
        hits = seg[np.isfinite(seg)]
        if hits.size:
            out[i] = hits[-1]
    return out


def _with_yields(meta: pa.Table, pieces: list[pa.Table]) -> pa.Table:
    """The per-batch table with the yields of the new rows."""
    y = [float(np.sum(p.column("yield_kg").to_numpy())) if not p.column("failed").to_numpy().any() else np.nan
         for p in pieces]
    i = meta.column_names.index("yield_kg")
    return meta.set_column(i, "yield_kg", pa.array(y, type=pa.float64()))


def _with_parent_yield(batches: pa.Table, parent_meta: pa.Table) -> pa.Table:
    py = dict(zip(parent_meta.column("batch").to_pylist(), parent_meta.column("yield_kg").to_pylist()))
    parent = np.array([py[b] for b in batches.column("batch").to_pylist()], dtype=float)
    y = np.asarray(batches.column("yield_kg"), dtype=float)
    batches = batches.append_column("parent_yield_kg", pa.array(parent))
    return batches.append_column("yield_diff_pct", pa.array((y / parent - 1) * 100))


def _observe(rows: pa.Table, dt_min: float, jitter: float, dropout: float, rng) -> tuple[pa.Table, dict]:
    """Irregular, noisy online samples and uneven, late, noisy assays of one finely simulated batch."""
    cols = {n: rows.column(n).to_numpy(zero_copy_only=False).copy() for n in rows.column_names}
    t_fine = cols["t_h"]
    n_fine = len(t_fine)
    step = FINE_MINUTES / 60.0
    nominal = np.arange(dt_min, BATCH_HOURS * 60 + 1e-9, dt_min) / 60.0
    jit = rng.uniform(-jitter, jitter, nominal.size) * dt_min / 60.0
    times = np.clip(np.round((nominal + jit) / step) * step, step, BATCH_HOURS)
    times[-1] = BATCH_HOURS
    keep_mask = rng.uniform(size=times.size) >= dropout
    keep_mask[-1] = True
    times = np.unique(times[keep_mask])
    idx = np.concatenate([[0], np.rint(times / step).astype(int)])
    idx = np.unique(np.clip(idx, 0, n_fine - 1))
    # clear the fine rows' regular assays: this variant has its own lab schedule
    for name in ("X", "P", "PAA", "NH3", "viscosity"):
        cols[f"{name}_offline"][:] = np.nan
    cols["offline_t_h"][:] = np.nan
    fine = pa.table({n: pa.array(cols[n], type=rows.schema.field(n).type) for n in rows.column_names},
                    schema=rows.schema)
    table = _aggregate(fine, idx)
    out = {n: table.column(n).to_numpy(zero_copy_only=False).copy() for n in table.column_names}
    t = out["t_h"]
    # sensor noise on what the plant measures online; the truth stays beside it
    true_cols = {}
    for name, sd in ONLINE_NOISE.items():
        true_cols[f"{name}_true"] = out[name].copy()
        out[name] = out[name] + rng.normal(0.0, sd, t.size)
    for name, rel in ONLINE_NOISE_REL.items():
        true_cols[f"{name}_true"] = out[name].copy()
        out[name] = out[name] * (1.0 + rng.normal(0.0, rel, t.size))
    o2, co2, fg = out["O2"], out["CO2outgas"], out["Fg"]
    out["OUR"] = 1.4285714285714286 * fg * (0.204 - o2 * (0.7902 / (1.0 - o2 - co2 / 100.0)))
    out["CER"] = 1.9642857142857144 * fg * (0.0065 * co2 * (0.7902 / (1.0 - 0.204 - co2 / 100.0) - 0.0330))
    out["OUR"][0] = out["CER"][0] = np.nan
    # the lab: uneven sampling, late results, assay noise
    n_assays = 0
    ts = rng.uniform(*ASSAY_FIRST_H)
    while ts < BATCH_HOURS - ASSAY_DELAY_H[0]:
        tr = ts + rng.uniform(*ASSAY_DELAY_H)
        k = int(np.searchsorted(t, tr - 1e-9))
        j = int(round(ts / step))
        noise = {name: rng.normal(0.0, rel) for name, rel in ASSAY_NOISE_REL.items()}
        while k < t.size and np.isfinite(out["offline_t_h"][k]):
            k += 1
        if k < t.size:
            for name in ASSAY_NOISE_REL:
                out[f"{name}_offline"][k] = cols[name][j] * (1.0 + noise[name])
            out["offline_t_h"][k] = t_fine[j]
            n_assays += 1
        ts += rng.uniform(*ASSAY_GAP_H)
    arrays = {n: pa.array(out[n], type=table.schema.field(n).type) for n in table.column_names}
    fields = list(table.schema)
    for name, arr in true_cols.items():
        arrays[name] = pa.array(arr, type=pa.float64())
        fields.append(pa.field(name, pa.float64()))
    result = pa.Table.from_arrays([arrays[f.name] for f in fields], schema=pa.schema(fields))
    info = {"mean_dt_h": float(np.mean(np.diff(t))), "n_assays": float(n_assays),
            "dropped_fraction": float(1 - (t.size - 1) / nominal.size)}
    return result, info


def estimator_inputs(cols: dict) -> tuple:
    """(t, inputs, online, measured, assays) of one batch's columns, for the estimator."""
    t = np.asarray(cols["t_h"], dtype=float)
    u = np.stack([np.asarray(cols[c], dtype=float) for c in _INPUTS], axis=1)
    online = np.stack([np.asarray(cols[c], dtype=float) for c in ("DO2", "O2", "CO2outgas")], axis=1)
    measured = np.stack([np.asarray(cols[c], dtype=float) for c in ("V", "pH", "T", "Wt")], axis=1)
    rows = np.nonzero(np.isfinite(np.asarray(cols["offline_t_h"], dtype=float)))[0]
    assays = [(float(cols["offline_t_h"][k]), float(t[k]),
               {c: float(cols[f"{c}_offline"][k]) for c in ("X", "P", "PAA", "NH3", "viscosity")}) for k in rows]
    return t, u, online, measured, assays


def _noise_for(pm: dict):
    from .estimation import NoiseModel

    noise = pm["config"].get("noise")
    if noise is None:       # noise-free measurements: the filter's defaults stand for model error
        return NoiseModel()
    online = {k: v for k, v in noise["online_sd"].items() if k in ("DO2", "O2", "CO2outgas")}
    return NoiseModel(online=online, offline_rel=dict(noise["assay_rel_sd"]))


_EST = ("X", "P", "S", "PAA", "NH3", "viscosity")


def _batch_errors(cols: dict, est: dict, assays, smooth: bool) -> dict:
    """Per-batch error sums (poolable exactly) of every estimate, next to the naive one.

    Rows count from the batch's first reported assay on, where the naive
    estimate (the last delayed assay held) exists.
    """
    from .estimation import naive_estimates

    out = {}
    t = np.asarray(cols["t_h"], dtype=float)
    first = min((a[1] for a in assays), default=np.inf)
    rows = t >= first - 1e-9
    for c in _EST:
        truth = np.asarray(cols[c], dtype=float)
        ok = rows & np.isfinite(est[f"{c}_hat"]) & np.isfinite(truth)
        err = est[f"{c}_hat"][ok] - truth[ok]
        out[f"{c}_n"] = float(ok.sum())
        out[f"{c}_sse"] = float(np.sum(err ** 2))
        out[f"{c}_covered"] = float(np.sum(np.abs(err) <= 1.96 * est[f"{c}_std"][ok]))
        if c in ("X", "P", "PAA", "NH3", "viscosity"):
            naive = naive_estimates(t, assays, c)[ok]
            out[f"{c}_naive_sse"] = float(np.nansum((naive - truth[ok]) ** 2))
        if smooth:
            e2 = est[f"{c}_smooth"][ok] - truth[ok]
            out[f"{c}_smooth_sse"] = float(np.sum(e2 ** 2))
            out[f"{c}_smooth_covered"] = float(np.sum(np.abs(e2) <= 1.96 * est[f"{c}_smooth_std"][ok]))
        out[f"{c}_rmse"] = float(np.sqrt(out[f"{c}_sse"] / max(out[f"{c}_n"], 1)))
    return out


def _kalman_summary(batches: pa.Table, smooth: bool) -> dict:
    """Pooled RMSE and coverage per channel, overall and by split."""
    d = batches.to_pydict()
    split = np.asarray(d["split"])
    out = {}
    for name, sel in [("all batches", np.ones(len(split), bool))] + [(s, split == s) for s in store.SPLITS]:
        if not sel.any():
            continue
        stats = {}
        for c in _EST:
            n = float(np.sum(np.asarray(d[f"{c}_n"])[sel]))
            if n == 0:
                continue
            rmse = math.sqrt(np.sum(np.asarray(d[f"{c}_sse"])[sel]) / n)
            naive = (math.sqrt(np.sum(np.asarray(d[f"{c}_naive_sse"])[sel]) / n)
                     if f"{c}_naive_sse" in d else None)
            s = {"rmse": rmse, "naive_rmse": naive, "ratio": naive / rmse if naive and rmse > 0 else None,
                 "coverage95": float(np.sum(np.asarray(d[f"{c}_covered"])[sel]) / n), "rows": int(n)}
            if smooth:
                s["smooth_rmse"] = math.sqrt(np.sum(np.asarray(d[f"{c}_smooth_sse"])[sel]) / n)
                s["smooth_coverage95"] = float(np.sum(np.asarray(d[f"{c}_smooth_covered"])[sel]) / n)
            stats[c] = s
        out[name] = stats
    return out


def _describe(cfg: VariantConfig) -> str:
    if cfg.transform == "resample":
        return f"pendata variant --resample {cfg.dt_minutes:g}min"
    if cfg.transform == "irregular":
        return f"pendata variant --irregular --jitter {cfg.jitter:g} --dropout {cfg.dropout:g} --seed {cfg.seed}"
    return f"pendata variant --kalman {cfg.method}{' --smooth' if cfg.smooth else ''}"


def _resample_card(spec: VariantSpec, summary: dict) -> list[str]:
    why = ("A finer interval re-simulates: the plant's loops keep IndPenSim's 12-min clock, so only the "
           "control hold and the sampling change and the batches are the parent's, seen more often."
           if summary["resample_mode"] == "resimulate" else
           "A coarser interval decimates: each batch stays the very batch of the parent (states at the coarse "
           "times, inputs averaged over each interval, yields summed); re-simulating with a coarser control "
           "hold would change the batches themselves.")
    lines = ["## Yield against the parent", "", why, "",
             f"Median |difference| {summary['yield_diff_pct']['median_abs']:.4f} %, largest "
             f"{summary['yield_diff_pct']['max_abs']:.4f} %.", "",
             "| batch | parent yield (kg) | yield (kg) | difference (%) |", "|---:|---:|---:|---:|"]
    b = spec._card_batches
    for i, p, y, d in zip(b["batch"], b["parent_yield_kg"], b["yield_kg"], b["yield_diff_pct"]):
        lines.append(f"| {i} | {p:,.2f} | {y:,.2f} | {d:+.4f} |")
    return lines + [""]


def _irregular_card(spec: VariantSpec, summary: dict) -> list[str]:
    lines = ["## Sampling and noise", "",
             f"Online samples every {summary['mean_dt_h'] * 60:.1f} min on average (nominal "
             f"{spec.parent_dt:g} min, jitter +-{spec.cfg.jitter:g} of it, {spec.cfg.dropout:.0%} dropped); "
             f"{summary['assays_per_batch']:.1f} assays per batch, first after {ASSAY_FIRST_H[0]:g}-"
             f"{ASSAY_FIRST_H[1]:g} h, then every {ASSAY_GAP_H[0]:g}-{ASSAY_GAP_H[1]:g} h, results "
             f"{ASSAY_DELAY_H[0]:g}-{ASSAY_DELAY_H[1]:g} h after sampling (`offline_t_h` is the sample time).", "",
             "| channel | sensor noise (sd) |", "|---|---|"]
    for name, sd in ONLINE_NOISE.items():
        lines.append(f"| {name} | {sd:g} {schema.unit(name)} |")
    for name, rel in ONLINE_NOISE_REL.items():
        lines.append(f"| {name} | {rel:.1%} of the value |")
    for name, rel in ASSAY_NOISE_REL.items():
        lines.append(f"| {name}_offline | {rel:.0%} of the value |")
    lines += ["", "OUR and CER are recomputed from the noisy off-gas; `<channel>_true` holds each noisy "
              "channel's true value.", ""]
    return lines


def _kalman_card(spec: VariantSpec, summary: dict) -> list[str]:
    k = summary["kalman"]
    lines = ["## Estimates against the truth", "",
             "Pooled over the rows after each batch's first assay (where the naive estimate, the last "
             "delayed assay held, exists). Coverage: fraction of rows whose truth lies in the 95 % interval "
             "(estimate +- 1.96 sd).", ""]
    for split, stats in k.items():
        lines += [f"### {split}", "", "| channel | estimate RMSE | naive RMSE | ratio | 95 % coverage |"
                  + (" smoothed RMSE | smoothed coverage |" if spec.cfg.smooth else ""),
                  "|---|---:|---:|---:|---:|" + ("---:|---:|" if spec.cfg.smooth else "")]
        for c, s in stats.items():
            naive = "-" if s["naive_rmse"] is None else f"{s['naive_rmse']:.4g}"
            ratio = "-" if s["ratio"] is None else f"{s['ratio']:.2f}"
            row = f"| {c} [{schema.unit(c)}] | {s['rmse']:.4g} | {naive} | {ratio} | {s['coverage95']:.3f} |"
            if spec.cfg.smooth:
                row += f" {s['smooth_rmse']:.4g} | {s['smooth_coverage95']:.3f} |"
            lines.append(row)
        lines.append("")
    return lines


def make_variant(source: str | Path, transform: str, root: Path, name: str | None = None,
                 workers: int | None = None, resume: bool = False, progress=None, log=lambda s: None,
                 **options) -> Outcome:
    """Build a variant of ``source`` (id or folder) under ``root``; the parent must pass ``pendata verify``
    (file hashes and content fingerprint) first, so the lineage recorded is the data read."""
    parent = store.resolve(source, root)
    try:
        store.verify(parent)
    except store.StoreError as exc:
        raise store.StoreError(f"parent {source} fails verification, not deriving from it: {exc}") from None
    spec = VariantSpec(parent, transform, **options)
    pname = spec.pm.get("name") or parent.name.rsplit("-v", 1)[0]
    return build(spec, root, name or f"{pname}-{spec.cfg.tag}", workers=workers, resume=resume,
                 progress=progress, log=log)
