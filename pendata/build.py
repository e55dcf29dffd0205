"""Building a dataset folder, crash-safely and resumably, from a :class:`Spec`.

A spec says what defines the content (its config, the manifest's ``config``)
and how to compute each unit of work (a few consecutive batches: their step
rows, per-batch rows and optional spectra). Units are computed in this
process, in a process pool, or as Ray tasks, and written to the build's
``parts/`` folder, each marked done last. Assembly streams the units into one
Parquet file per split (a row group per batch), writes the per-batch tables,
spectra, figure, card and manifest into ``build/``, and renames it into
place. Until that rename the only thing under the root is
``.<name>-v<N>.partial/``, which ``resume=True`` finishes.

``pendata generate`` and ``pendata variant`` are two specs over this one mechanism.
"""
from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__, schema, store
from .parallel import BackendError, check_backend, ray_map
from .strategies import STRATEGIES


class ConfigError(ValueError):
    """A build config that cannot be used; the message names the field."""


class Spec:
    """A dataset to build: override the methods below."""

    #: sentence(s) opening the card, after the title
    def describe(self) -> str:
        raise NotImplementedError

    def config(self) -> dict:
        """The content-defining config (JSON); equal configs build equal data."""
        raise NotImplementedError

    def units(self) -> list[list[int]]:
        """Batch indices of each unit of work."""
        raise NotImplementedError

    def prepare(self) -> None:
        """Once per build, in the driver, before any unit (e.g. a calibration)."""

    def compute(self, u: int) -> tuple[pa.Table, pa.Table, np.ndarray | None]:
        """Unit u: (step rows, per-batch rows with 'batch', 'strategy', 'split', 'yield_kg', spectra or None)."""
        raise NotImplementedError

    def lineage(self) -> dict | None:
        """For a variant: its parent's id and fingerprint and the transform."""
        return None

    def extra_summary(self, batches: pa.Table) -> dict:
        """Spec-specific statistics for the manifest and card."""
        return {}

    def card_sections(self, summary: dict) -> list[str]:
        """Spec-specific markdown for the card (lines)."""
        return []


@dataclass
class Outcome:
    """What a build produced."""

    id: str
    path: Path
    manifest: dict
    reused: bool = False


# ---------------------------------------------------------------- parts
def _part(parts: Path, u: int, kind: str) -> Path:
    return parts / f"unit-{u:06d}.{kind}"


def write_unit(parts: Path, u: int, steps: pa.Table, batches: pa.Table, spectra) -> None:
    """Write a unit's files atomically; its .done marker last."""
    rows = max(1, steps.num_rows // max(1, batches.num_rows))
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


def _unit_intact(parts: Path, u: int, raman: bool) -> bool:
    """Whether a unit marked done still reads whole (a resumed build redoes one that was damaged)."""
    if not _part(parts, u, "done").exists():
        return False
    try:
        for kind in ("steps.parquet", "batches.parquet"):
            pq.read_table(_part(parts, u, kind))
        if raman:
            np.load(_part(parts, u, "raman.npy"), allow_pickle=False)
    except (OSError, ValueError, EOFError, pa.ArrowException):
        _part(parts, u, "done").unlink(missing_ok=True)
        return False
    return True


def _work_local(spec: Spec, u: int, parts: str) -> int:
    steps, batches, spectra = spec.compute(u)
    write_unit(Path(parts), u, steps, batches, spectra)
    return batches.num_rows


def _init_worker(threads: int, parent: int | None = None) -> None:
    import numba

    if parent is not None:
        die_with_parent(parent)
    numba.set_num_threads(max(1, threads))


def die_with_parent(parent: int) -> None:
    """Make this process end when ``parent`` (the build) does, even by SIGKILL.

    On Linux the kernel sends a parent-death signal (prctl PR_SET_PDEATHSIG);
    elsewhere a watchdog thread polls the parent's pid. Without it a killed
    build's pool workers would live on, blocked on their task queue or still
    writing into the partial build.
    """
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            ok = libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0          # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            ok = False
        if ok:
            if os.getppid() != parent:          # the parent died before the signal was armed
                os._exit(1)
            return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="pendata-parent-watch", daemon=True).start()


class DiskFullError(store.StoreError):
    """The file system filled up during a build; the message says what was kept and how to resume."""


@contextlib.contextmanager
def _interrupt_guard():
    """Yield a check that raises KeyboardInterrupt if Ctrl-C came, even one Python swallowed.

    A SIGINT whose KeyboardInterrupt lands in a weakref callback or a ``__del__``
    is only printed as "Exception ignored" and the run goes on (to exit 0). Here
    the handler also records it, and the build calls the check between units and
    before it publishes, so a swallowed interrupt still stops it there.
    """
    hit = []

    def check() -> None:
        if hit:
            raise KeyboardInterrupt

    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield check                                  # someone else handles SIGINT: leave it to them
        return

    def handler(signum, frame):
        hit.append(signum)
        raise KeyboardInterrupt

    def unraisable(info, previous=sys.unraisablehook):
        if not (isinstance(info.exc_value, KeyboardInterrupt) and hit):   # re-raised by check(), not lost
            previous(info)

    previous_hook = sys.unraisablehook
    signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = unraisable
    try:
        yield check
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.unraisablehook = previous_hook


# ---------------------------------------------------------------- the build
def _next_version(root: Path, name: str, config: dict) -> tuple[int, store.Entry | None, Path | None]:
    """(version, complete entry with this config or None, partial folder with this config or None)."""
    versions = [0]
    same_complete = None
    same_partial = None
    for e in store.entries(root):
        if e.name != name:
            continue
        try:
            cfg = (store.read_manifest(e.path).get("config") if e.complete
                   else json.loads((e.path / "config.json").read_text()))
        except (store.StoreError, OSError, json.JSONDecodeError, UnicodeDecodeError):
            if not e.complete:
                if not any((e.path / "parts").glob("unit-*.done")):
                    # killed before its config was in place: it holds no work; reuse its version
                    shutil.rmtree(e.path, ignore_errors=True)
                    continue
                raise store.StoreError(f"{e.path}: an interrupted build whose config.json is unreadable; "
                                       "delete that folder") from None
            versions.append(e.version)
            continue
        versions.append(e.version)
        if cfg == config:
            if e.complete:
                same_complete = e
            else:
                same_partial = e
    if same_partial is not None:
        return same_partial.version, same_complete, same_partial.path
    return max(versions) + 1, same_complete, None


def build(spec: Spec, root: Path, name: str, workers: int | None = None, resume: bool = False,
          backend: str = "local", address: str | None = None, progress: Callable[[int], None] | None = None,
          log: Callable[[str], None] = lambda s: None) -> Outcome:
    """Build (or find) the dataset of ``spec`` under ``root`` as ``pensim/<name>-v<N>``."""
    store.check_name(name)
    store.check_root(root, create=False)
    try:
        check_backend(backend)
    except BackendError as exc:
        raise ConfigError(str(exc)) from None
    store.check_root(root, create=True)
    config = spec.config()
    with store.name_lock(root, name), _interrupt_guard() as interrupted:
        for left in store.leftovers(root, name):     # a finished build killed before its clean-up
            shutil.rmtree(left, ignore_errors=True)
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
        folder = work / "build"
        try:
            parts.mkdir(parents=True, exist_ok=True)
            with store.atomic_path(work / "config.json") as tmp:   # never an empty config.json
                tmp.write_text(json.dumps(config, sort_keys=True))
            units = spec.units()
            spec.prepare()
            raman = any(parts.glob("unit-*.raman.npy"))       # spectra were being written: every unit has them
            todo = [u for u in range(len(units)) if not _unit_intact(parts, u, raman)]
            done_batches = sum(len(units[u]) for u in range(len(units)) if u not in todo)
            if done_batches and progress:
                progress(done_batches)
            if resume and done_batches:
                log(f"resuming {did}: {done_batches} of {sum(map(len, units))} batches already done")
            t0 = time.perf_counter()

            def unit_done(n: int) -> None:
                interrupted()
                if progress:
                    progress(n)

            _run_units(spec, units, todo, parts, workers, backend, address, unit_done)
            log(f"units computed in {time.perf_counter() - t0:.1f} s")
            interrupted()
            if folder.exists():
                shutil.rmtree(folder)
            manifest = _assemble(spec, len(units), parts, folder, did, name, version)
            interrupted()
            final = root / f"{name}-v{version}"
            os.rename(folder, final)
        except OSError as exc:
            if not store.is_disk_full(exc):
                raise
            shutil.rmtree(folder, ignore_errors=True)         # the half-assembled copy: free its space
            kept = store.folder_size(work) / 1e6 if work.exists() else 0.0
            raise DiskFullError(f"no space left on device under {root} while building {did}; the partial build "
                                f"is kept at {work} ({kept:.1f} MB of finished units): free some space and "
                                "rerun with --resume to finish it") from None
        store.fsync_dir(root)
        shutil.rmtree(work, ignore_errors=True)
        return Outcome(did, final, manifest)


def _run_units(spec: Spec, units, todo: list[int], parts: Path, workers: int | None, backend: str,
               address: str | None, progress) -> None:
    if not todo:
        return
    if backend == "ray":
        _run_units_ray(spec, units, todo, parts, address, progress)
        return
    n_cpu = os.cpu_count() or 1
    # a spawned worker costs about a second to start; below ~4 units per worker one process wins
    workers = min(workers or max(1, min(n_cpu, len(todo) // 4)), len(todo))
    if workers <= 1:
        for u in todo:
            n = _work_local(spec, u, str(parts))
            if progress:
                progress(n)
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                             initargs=(max(1, n_cpu // workers), os.getpid())) as pool:
        pending = {pool.submit(_work_local, spec, u, str(parts)) for u in todo}
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    n = f.result()
                    if progress:
                        progress(n)
        except BaseException:
            # a failed unit (a full disk) or an interrupt: start no further unit; those running finish
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _ray_unit(spec: Spec, u: int):
    steps, batches, spectra = spec.compute(u)
    return _ipc(steps), _ipc(batches), spectra


def _ipc(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue().to_pybytes()


def _from_ipc(data: bytes) -> pa.Table:
    return pa.ipc.open_stream(pa.py_buffer(data)).read_all()


def _run_units_ray(spec: Spec, units, todo, parts, address, progress) -> None:
    for i, (steps_b, batches_b, spectra) in ray_map(_ray_unit, [(spec, u) for u in todo], address):
        write_unit(parts, todo[i], _from_ipc(steps_b), _from_ipc(batches_b), spectra)
        if progress:
            progress(len(units[todo[i]]))


# ---------------------------------------------------------------- assembly
def _assemble(spec: Spec, n_units: int, parts: Path, folder: Path, did: str, name: str, version: int) -> dict:
    from .card import figure_batches, write_card, write_figure

    (folder / "data").mkdir(parents=True)
    units = range(n_units)
    batches = pa.concat_tables([pq.read_table(_part(parts, u, "batches.parquet")) for u in units],
                               promote_options="default")
    split_col = np.asarray(batches.column("split").to_pylist())
    ids = np.asarray(batches.column("batch"))
    fp = store.Fingerprint()
    files = []
    rows_per_batch: list[int] = []
    typical = figure_batches(batches)
    figure_rows: dict[int, pa.Table] = {}
    split_of = dict(zip(ids.tolist(), split_col.tolist()))
    writers: dict[str, pq.ParquetWriter] = {}
    step_rows = dict.fromkeys(store.SPLITS, 0)
    closed: list[str] = []
    try:
        for u in units:
            steps = pq.read_table(_part(parts, u, "steps.parquet"))
            bcol = np.asarray(steps.column("batch"))
            for b in dict.fromkeys(bcol.tolist()):
                rows = steps.filter(pa.array(bcol == b))
                rows_per_batch.append(rows.num_rows)
                split = split_of[b]
                if split not in writers:
                    writers[split] = pq.ParquetWriter(folder / "data" / f"steps-{split}.parquet", rows.schema,
                                                      compression="zstd")
                writers[split].write_table(rows, row_group_size=rows.num_rows)
                fp.add_table(f"steps/{b}", rows)
                step_rows[split] += rows.num_rows
                if b in typical:
                    figure_rows[b] = rows
        for split in store.SPLITS:
            if split in writers:
                writers[split].close()
                del writers[split]
                closed.append(split)
    finally:
        for w in writers.values():      # only on an error: closed here, not (with a traceback) by the GC
            store.discard_writer(w)
    for split in store.SPLITS:
        if split in closed:
            files.append(f"data/steps-{split}.parquet")
        part = batches.filter(pa.array(split_col == split))
        if part.num_rows:
            pq.write_table(part, folder / "data" / f"batches-{split}.parquet")
            files.append(f"data/batches-{split}.parquet")
        fp.add_table(f"batches/{split}", part)
    if _part(parts, 0, "raman.npy").exists():
        files.append(_write_raman(folder / "raman.h5", n_units, parts, ids, split_col, fp))
    write_figure(folder / "trajectories.png", figure_rows, batches)
    files.append("trajectories.png")
    fingerprint = fp.hexdigest()
    summary = _summary(batches, step_rows, rows_per_batch)
    summary.update(spec.extra_summary(batches))
    write_card(folder / "README.md", did, spec, summary, fingerprint, files)
    files.append("README.md")
    manifest = {
        "id": did, "name": name, "version": version,
        "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": spec.config(),
        "seeds": [int(s) for s in ids],
        "splits": {s: [int(b) for b in ids[split_col == s]] for s in store.SPLITS},
        "package_versions": _versions(),
        "schema": [{"name": c.name, "unit": c.unit, "kind": c.kind} for c in schema.CHANNELS],
        "summary": summary,
        "fingerprint": fingerprint,
        "files": store.file_table(folder, files),
    }
    if spec.lineage() is not None:
        manifest["parent"] = spec.lineage()
    store.write_manifest(folder, manifest)
    store.fsync_tree(folder)
    return manifest


def _write_raman(path: Path, n_units: int, parts: Path, ids, split_col, fp) -> str:
    import h5py

    from .sim.raman import N_WAVENUMBERS, WAVENUMBERS

    first = np.load(_part(parts, 0, "raman.npy"), allow_pickle=False, mmap_mode="r")
    rows = first.shape[1]
    with h5py.File(path, "w") as h5:
        h5.create_dataset("wavenumber", data=WAVENUMBERS)
        h5.create_dataset("batch", data=ids)
        h5.create_dataset("split", data=np.array(split_col, dtype="S10"))
        inten = h5.create_dataset("intensity", shape=(len(ids), rows, N_WAVENUMBERS), dtype=np.float32,
                                  chunks=(1, min(rows, 128), N_WAVENUMBERS),
                                  compression="gzip", compression_opts=1, shuffle=True)
        h5.attrs["layout"] = "intensity[batch, row, wavenumber]: rows as in the step tables, batches as in 'batch'"
        h5.attrs["unit"] = "counts (simulated)"
        i = 0
        for u in range(n_units):
            spec = np.load(_part(parts, u, "raman.npy"), allow_pickle=False)
            store.ensure_space(path, spec.nbytes)        # HDF5 must never meet a full disk itself
            inten[i:i + spec.shape[0]] = spec
            for j in range(spec.shape[0]):
                fp.add_array(f"raman/{ids[i + j]}", spec[j])
            i += spec.shape[0]
    return path.name


def _summary(batches: pa.Table, step_rows: dict, rows_per_batch: list[int]) -> dict:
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
    lengths = sorted(set(rows_per_batch))
    return {"batches": int(len(yields)),
            "rows_per_batch": int(lengths[0]) if len(lengths) == 1 else [int(lengths[0]), int(lengths[-1])],
            "step_rows": {k: int(v) for k, v in step_rows.items()},
            "batches_per_split": {s: int((split == s).sum()) for s in store.SPLITS},
            "by_strategy": by, "faults": faults}


def _versions() -> dict:
    import numba
    import scipy

    return {"pendata": __version__, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "numba": numba.__version__, "pyarrow": pa.__version__}
