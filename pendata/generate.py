"""``pendata generate``: versioned batch datasets, built crash-safely and resumably.

Work is cut into units of consecutive batches. Each unit is simulated (in this
process, in a process pool, or as a Ray task) and written to the build's
``parts/`` folder, marked done last. Assembly streams the units into one
Parquet file per split (a row group per batch), writes the per-batch tables,
spectra, card and manifest into ``build/``, and renames it into place. Until
that rename the only thing under the root is ``.<name>-v<N>.partial/``, which
``--resume`` finishes.
"""
from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__, schema, store
from .strategies import STRATEGIES, Plan, allocate, assign, calibrate_paa, plan_batches, run_plans

MAX_BATCHES = 1_000_000
UNIT_BATCHES = 50
UNIT_BATCHES_RAMAN = 8
_STREAM_SPLIT = 0x53504C  # "SPL"


class ConfigError(ValueError):
    """A generation config that cannot be used; the message names the field."""


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a dataset's content (and nothing else)."""

    batches: int = 100
    seed: int = 0
    strategy: str = "mix"
    dt_minutes: float = 12.0
    raman: bool = False
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    schema_version: int = schema.SCHEMA_VERSION
    generator: str = f"pendata {__version__}"

    def __post_init__(self) -> None:
        if not isinstance(self.batches, int) or isinstance(self.batches, bool) or self.batches <= 0:
            raise ConfigError(f"--batches must be a positive integer (got {self.batches})")
        if self.batches > MAX_BATCHES:
            raise ConfigError(f"--batches {self.batches} is more than {MAX_BATCHES}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 4000:
            raise ConfigError(f"--seed must be an integer in 0..3999 (got {self.seed})")
        if self.strategy != "mix" and self.strategy not in STRATEGIES:
            raise ConfigError(f"unknown strategy {self.strategy!r} (choose mix, {', '.join(STRATEGIES)})")
        from .sim.engine import SimulationError, check_dt_minutes
        try:
            check_dt_minutes(self.dt_minutes)
        except SimulationError as exc:
            raise ConfigError(f"--dt-minutes: {exc}") from None
        split = tuple(float(f) for f in self.split)
        if len(split) != 3 or not all(np.isfinite(split)) or min(split) < 0 or abs(sum(split) - 1) > 1e-9:
            raise ConfigError(f"--split needs three non-negative fractions that sum to 1 (got {self.split})")
        object.__setattr__(self, "split", split)
        object.__setattr__(self, "dt_minutes", float(self.dt_minutes))

    def to_dict(self) -> dict:
        """JSON-ready form (the manifest's ``config``)."""
        d = asdict(self)
        d["split"] = list(self.split)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "GenerateConfig":
        """Inverse of :meth:`to_dict`."""
        return cls(**{**d, "split": tuple(d["split"])})

    @property
    def seeds(self) -> list[int]:
        """Simulator seeds of the batches (seed 0 gives PenSimPy seeds 1..N)."""
        base = 1 + self.seed * MAX_BATCHES
        return list(range(base, base + self.batches))

    @property
    def unit_batches(self) -> int:
        return UNIT_BATCHES_RAMAN if self.raman else UNIT_BATCHES


def splits_of(config: GenerateConfig, strategies: list[str]) -> list[str]:
    """Split of each batch: by batch, seeded, stratified by strategy.

    Split sizes are allocated over all batches (so a small dataset still gets a
    test batch), then spread over the strategies by their largest remaining
    share; within a strategy the batches are shuffled.
    """
    rng = np.random.default_rng([config.seed, _STREAM_SPLIT])
    fractions = dict(zip(store.SPLITS, config.split))
    sizes = allocate(len(strategies), fractions)
    n_of = {s: strategies.count(s) for s in STRATEGIES if s in strategies}
    counts = {s: dict.fromkeys(store.SPLITS, 0) for s in n_of}
    left = dict(n_of)
    for split in reversed(store.SPLITS[1:]):
        for _ in range(sizes[split]):
            cands = [s for s in n_of if left[s] > 0]
            best = max(cands, key=lambda s: (n_of[s] * fractions[split] - counts[s][split],
                                             -sum(counts[s][x] for x in store.SPLITS[1:])))
            counts[best][split] += 1
            left[best] -= 1
    out = [""] * len(strategies)
    for strat in n_of:
        counts[strat][store.SPLITS[0]] = left[strat]
        idx = [i for i, s in enumerate(strategies) if s == strat]
        names = [name for name in store.SPLITS for _ in range(counts[strat][name])]
        for j, p in enumerate(rng.permutation(len(idx))):
            out[idx[p]] = names[j]
    return out


@dataclass
class Job:
    """A planned generation: config, plans, splits and the units of work."""

    config: GenerateConfig
    plans: list[Plan]
    splits: list[str]
    units: list[list[int]] = field(default_factory=list)

    @classmethod
    def plan(cls, config: GenerateConfig) -> "Job":
        strategies = assign(config.batches, config.strategy)
        plans = plan_batches(config.seeds, strategies, config.seed)
        splits = splits_of(config, strategies)
        n, u = config.batches, config.unit_batches
        return cls(config, plans, splits, [list(range(i, min(n, i + u))) for i in range(0, n, u)])


# ---------------------------------------------------------------- one unit of work
_BATCH_FIELDS = ("batch", "strategy", "fault", "paa_control", "split", "yield_kg", "harvested_kg", "failed",
                 "failed_at_h", "final_P", "final_X", "final_V", "paa_estimate_rmse")


def compute_unit(config: GenerateConfig, plans: list[Plan], splits: list[str], pls) -> tuple:
    """Simulate one unit; return (steps table, batches table, spectra or None)."""
    from .sim.disturbances import seeded

    res = run_plans(plans, config.dt_minutes, raman_spectra=config.raman, pls=pls)
    steps = res.table
    n = len(plans)
    rows = steps.num_rows // n
    cols = {c: np.asarray(steps.column(c)).reshape(n, rows) for c in ("P", "X", "V", "discharge", "dt_h", "PAA")}
    harvested = np.nansum(cols["discharge"][:, 1:] * cols["P"][:, 1:] * cols["dt_h"][:, 1:], axis=1) / 1000
    rmse = np.full(n, np.nan)
    if res.raman is not None and pls is not None:
        for i, p in enumerate(plans):
            if p.strategy == "apc":
                rmse[i] = float(np.sqrt(np.nanmean((pls.predict(res.raman[i]) - cols["PAA"][i]) ** 2)))
    batch_cols: dict[str, list] = {k: [] for k in _BATCH_FIELDS}
    extra: dict[str, list] = {}
    for i, p in enumerate(plans):
        meta = p.metadata()
        vals = {"batch": p.seed, "strategy": p.strategy, "fault": p.fault, "paa_control": p.paa_control,
                "split": splits[i], "yield_kg": res.yields[i], "harvested_kg": harvested[i],
                "failed": bool(np.isfinite(res.failed_at_h[i])), "failed_at_h": res.failed_at_h[i],
                "final_P": cols["P"][i, -1], "final_X": cols["X"][i, -1], "final_V": cols["V"][i, -1],
                "paa_estimate_rmse": rmse[i]}
        for k in _BATCH_FIELDS:
            batch_cols[k].append(vals[k])
        for k in ("recipe_json", "recipe_factors_json", "prbs_json"):
            extra.setdefault(k, []).append(meta[k])
        for k, v in seeded(p.seed).initial_conditions().items():
            extra.setdefault(f"ic_{k}", []).append(float(v))
    types = {"batch": pa.int64(), "strategy": pa.string(), "fault": pa.int8(), "paa_control": pa.bool_(),
             "split": pa.string(), "failed": pa.bool_()}
    arrays = {k: pa.array(v, type=types.get(k, pa.float64())) for k, v in batch_cols.items()}
    arrays.update({k: pa.array(v, type=pa.string() if k.endswith("_json") else pa.float64())
                   for k, v in extra.items()})
    return steps, pa.table(arrays), res.raman


def _part(parts: Path, u: int, kind: str) -> Path:
    return parts / f"unit-{u:06d}.{kind}"


def write_unit(parts: Path, u: int, steps: pa.Table, batches: pa.Table, spectra) -> None:
    """Write a unit's files atomically; its .done marker last."""
    rows = steps.num_rows // batches.num_rows
    with store.atomic_path(_part(parts, u, "steps.parquet")) as tmp:
        pq.write_table(steps, tmp, row_group_size=rows, compression="zstd")
    with store.atomic_path(_part(parts, u, "batches.parquet")) as tmp:
        pq.write_table(batches, tmp)
    if spectra is not None:
        with store.atomic_path(_part(parts, u, "raman.npy")) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, spectra, allow_pickle=False)
    with store.atomic_path(_part(parts, u, "done")) as tmp:
        tmp.write_text(json.dumps({"batches": batches.num_rows}))


def _unit_done(parts: Path, u: int) -> bool:
    return _part(parts, u, "done").exists()


def _work_local(config_dict: dict, plans: list[Plan], splits: list[str], pls, parts: str, u: int) -> int:
    config = GenerateConfig.from_dict(config_dict)
    steps, batches, spectra = compute_unit(config, plans, splits, pls)
    write_unit(Path(parts), u, steps, batches, spectra)
    return len(plans)


def _init_worker(threads: int) -> None:
    import numba

    numba.set_num_threads(max(1, threads))


# ---------------------------------------------------------------- the run
@dataclass
class Outcome:
    """What a generation produced."""

    id: str
    path: Path
    manifest: dict
    reused: bool = False


def _next_version(root: Path, name: str, config: GenerateConfig) -> tuple[int, store.Entry | None, Path | None]:
    """(version, complete entry with this config or None, partial folder with this config or None)."""
    versions = [0]
    same_complete = None
    same_partial = None
    for e in store.entries(root):
        if e.name != name:
            continue
        versions.append(e.version)
        if e.complete:
            try:
                cfg = store.read_manifest(e.path).get("config")
            except store.StoreError:
                continue
            if cfg == config.to_dict():
                same_complete = e
        else:
            try:
                cfg = json.loads((e.path / "config.json").read_text())
            except (OSError, json.JSONDecodeError):
                continue
            if cfg == config.to_dict():
                same_partial = e
    if same_partial is not None:
        return same_partial.version, same_complete, same_partial.path
    return max(versions) + 1, same_complete, None


def generate(config: GenerateConfig, root: Path, name: str = "indpensim", workers: int | None = None,
             resume: bool = False, backend: str = "local", address: str | None = None,
             progress: Callable[[int], None] | None = None, log: Callable[[str], None] = lambda s: None) -> Outcome:
    """Build (or find) the dataset of ``config`` under ``root``; see the module docstring."""
    store.check_name(name)
    store.check_root(root, create=False)
    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r} (choose local or ray)")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ConfigError("--backend ray needs Ray: pip install -e '.[distributed]'") from None
    store.check_root(root, create=True)
    with store.name_lock(root, name):
        version, existing, partial = _next_version(root, name, config)
        if existing is not None:
            if partial is not None:
                shutil.rmtree(partial, ignore_errors=True)  # a finished build's leftover
            return Outcome(existing.id, existing.path, store.read_manifest(existing.path), reused=True)
        if partial is not None and not resume:
            raise store.StoreError(f"an interrupted build of this config is at {partial}: "
                                   "pass --resume to finish it, or delete that folder")
        did = store.dataset_id(name, version)
        work = partial or root / f".{name}-v{version}.partial"
        parts = work / "parts"
        parts.mkdir(parents=True, exist_ok=True)
        (work / "config.json").write_text(json.dumps(config.to_dict(), sort_keys=True))
        job = Job.plan(config)
        t0 = time.perf_counter()
        pls, pls_rmse = (None, float("nan"))
        if config.raman and any(p.strategy == "apc" for p in job.plans):
            pls, pls_rmse = calibrate_paa(config.seed, config.dt_minutes)
        todo = [u for u in range(len(job.units)) if not _unit_done(parts, u)]
        done_batches = sum(len(job.units[u]) for u in range(len(job.units)) if u not in todo)
        if done_batches and progress:
            progress(done_batches)
        if resume and done_batches:
            log(f"resuming {did}: {done_batches} of {config.batches} batches already done")
        _run_units(job, todo, parts, pls, workers, backend, address, progress)
        t_sim = time.perf_counter() - t0
        build = work / "build"
        if build.exists():
            shutil.rmtree(build)
        manifest = _assemble(job, parts, build, did, name, version, pls_rmse, t_sim)
        final = root / f"{name}-v{version}"
        os.rename(build, final)
        store.fsync_dir(root)
        shutil.rmtree(work, ignore_errors=True)
        return Outcome(did, final, manifest)


def _run_units(job: Job, todo: list[int], parts: Path, pls, workers: int | None, backend: str,
               address: str | None, progress) -> None:
    cfg = job.config.to_dict()

    def args(u):
        idx = job.units[u]
        return [job.plans[i] for i in idx], [job.splits[i] for i in idx]

    if not todo:
        return
    if backend == "ray":
        _run_units_ray(job, todo, parts, pls, address, progress, args)
        return
    n_cpu = os.cpu_count() or 1
    # a spawned worker costs about a second to start; below ~4 units per worker one process wins
    workers = min(workers or max(1, min(n_cpu, len(todo) // 4)), len(todo))
    if workers <= 1:
        for u in todo:
            plans, splits = args(u)
            steps, batches, spectra = compute_unit(job.config, plans, splits, pls)
            write_unit(parts, u, steps, batches, spectra)
            if progress:
                progress(len(plans))
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(max(1, n_cpu // workers),)) as pool:
        pending = {pool.submit(_work_local, cfg, *args(u), pls, str(parts), u) for u in todo}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                n = f.result()
                if progress:
                    progress(n)


def _ray_unit(cfg: dict, plans, splits, pls):
    config = GenerateConfig.from_dict(cfg)
    steps, batches, spectra = compute_unit(config, plans, splits, pls)
    return _ipc(steps), _ipc(batches), spectra


def _ipc(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue().to_pybytes()


def _from_ipc(data: bytes) -> pa.Table:
    return pa.ipc.open_stream(pa.py_buffer(data)).read_all()


def _run_units_ray(job, todo, parts, pls, address, progress, args) -> None:
    import ray

    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
    try:
        remote = ray.remote(_ray_unit)
        cfg = job.config.to_dict()
        limit = max(2, int(ray.cluster_resources().get("CPU", 2)) * 2)
        queue = list(todo)
        inflight: dict = {}
        while queue or inflight:
            while queue and len(inflight) < limit:
                u = queue.pop(0)
                inflight[remote.remote(cfg, *args(u), pls)] = u
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                u = inflight.pop(ref)
                steps_b, batches_b, spectra = ray.get(ref)
                write_unit(parts, u, _from_ipc(steps_b), _from_ipc(batches_b), spectra)
                if progress:
                    progress(len(job.units[u]))
    finally:
        if started_here:
            ray.shutdown()


# ---------------------------------------------------------------- assembly
def _assemble(job: Job, parts: Path, build: Path, did: str, name: str, version: int, pls_rmse: float,
              t_sim: float) -> dict:
    from .card import figure_batches, write_card, write_figure

    config = job.config
    (build / "data").mkdir(parents=True)
    units = range(len(job.units))
    batches = pa.concat_tables([pq.read_table(_part(parts, u, "batches.parquet")) for u in units])
    split_col = np.asarray(batches.column("split").to_pylist())
    ids = np.asarray(batches.column("batch"))
    fp = store.Fingerprint()
    files = []
    rows_per_batch = 0
    typical = figure_batches(batches)
    figure_rows: dict[int, pa.Table] = {}
    split_of = dict(zip(ids.tolist(), split_col.tolist()))
    writers: dict[str, pq.ParquetWriter] = {}
    step_rows = dict.fromkeys(store.SPLITS, 0)
    for u in units:
        steps = pq.read_table(_part(parts, u, "steps.parquet"))
        bcol = np.asarray(steps.column("batch"))
        for b in dict.fromkeys(bcol.tolist()):
            rows = steps.filter(pa.array(bcol == b))
            rows_per_batch = rows.num_rows
            split = split_of[b]
            if split not in writers:
                writers[split] = pq.ParquetWriter(build / "data" / f"steps-{split}.parquet", rows.schema,
                                                  compression="zstd")
            writers[split].write_table(rows, row_group_size=rows.num_rows)
            fp.add_table(f"steps/{b}", rows)
            step_rows[split] += rows.num_rows
            if b in typical:
                figure_rows[b] = rows
    for split in store.SPLITS:
        if split in writers:
            writers[split].close()
            files.append(f"data/steps-{split}.parquet")
        part = batches.filter(pa.array(split_col == split))
        if part.num_rows:
            pq.write_table(part, build / "data" / f"batches-{split}.parquet")
            files.append(f"data/batches-{split}.parquet")
        fp.add_table(f"batches/{split}", part)
    if config.raman:
        files.append(_write_raman(build / "raman.h5", job, parts, ids, split_col, fp, rows_per_batch))
    write_figure(build / "trajectories.png", figure_rows, batches)
    files.append("trajectories.png")
    fingerprint = fp.hexdigest()
    summary = _summary(batches, step_rows, rows_per_batch, pls_rmse)
    write_card(build / "README.md", did, config, summary, fingerprint, files, t_sim)
    files.append("README.md")
    manifest = {
        "id": did, "name": name, "version": version,
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": config.to_dict(),
        "seeds": [int(s) for s in ids],
        "splits": {s: [int(b) for b in ids[split_col == s]] for s in store.SPLITS},
        "package_versions": _versions(),
        "schema": [{"name": c.name, "unit": c.unit, "kind": c.kind} for c in schema.CHANNELS],
        "summary": summary,
        "fingerprint": fingerprint,
        "files": store.file_table(build, files),
    }
    store.write_manifest(build, manifest)
    store.fsync_tree(build)
    return manifest


def _write_raman(path: Path, job: Job, parts: Path, ids, split_col, fp, rows_per_batch) -> str:
    import h5py

    from .sim.raman import N_WAVENUMBERS, WAVENUMBERS

    n = len(ids)
    with h5py.File(path, "w") as h5:
        h5.create_dataset("wavenumber", data=WAVENUMBERS)
        h5.create_dataset("batch", data=ids)
        h5.create_dataset("split", data=np.array(split_col, dtype="S10"))
        inten = h5.create_dataset("intensity", shape=(n, rows_per_batch, N_WAVENUMBERS), dtype=np.float32,
                                  chunks=(1, min(rows_per_batch, 128), N_WAVENUMBERS),
                                  compression="gzip", compression_opts=1, shuffle=True)
        h5.attrs["layout"] = "intensity[batch, row, wavenumber]: rows as in the step tables, batches as in 'batch'"
        h5.attrs["unit"] = "counts (simulated)"
        i = 0
        for u in range(len(job.units)):
            spec = np.load(_part(parts, u, "raman.npy"), allow_pickle=False)
            inten[i:i + spec.shape[0]] = spec
            for j in range(spec.shape[0]):
                fp.add_array(f"raman/{ids[i + j]}", spec[j])
            i += spec.shape[0]
    return path.name


def _summary(batches: pa.Table, step_rows: dict, rows_per_batch: int, pls_rmse: float) -> dict:
    strat = np.asarray(batches.column("strategy").to_pylist())
    yields = np.asarray(batches.column("yield_kg"))
    fault = np.asarray(batches.column("fault"))
    split = np.asarray(batches.column("split").to_pylist())
    by = {}
    for s in STRATEGIES:
        sel = strat == s
        if sel.any():
            y = yields[sel]
            ok = y[np.isfinite(y)]
            by[s] = {"batches": int(sel.sum()), "failed": int((~np.isfinite(y)).sum()),
                     "yield_mean_kg": float(ok.mean()) if ok.size else None,
                     "yield_std_kg": float(ok.std(ddof=1)) if ok.size > 1 else None,
                     "yield_min_kg": float(ok.min()) if ok.size else None,
                     "yield_max_kg": float(ok.max()) if ok.size else None}
    faults = {int(f): int((fault == f).sum()) for f in sorted(set(fault.tolist())) if f}
    return {"batches": int(len(yields)), "rows_per_batch": int(rows_per_batch),
            "step_rows": {k: int(v) for k, v in step_rows.items()},
            "batches_per_split": {s: int((split == s).sum()) for s in store.SPLITS},
            "by_strategy": by, "faults": faults,
            "raman_paa_calibration_rmse": None if not np.isfinite(pls_rmse) else round(pls_rmse, 3)}


def _versions() -> dict:
    import numba
    import scipy

    return {"pendata": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "numba": numba.__version__, "pyarrow": pa.__version__}
