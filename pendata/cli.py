"""The ``pendata`` command line."""
from __future__ import annotations

import argparse
import contextlib
import re
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """A user mistake: printed as one line, exit code 2."""


class Failure(Exception):
    """A run that could not finish (e.g. the disk filled up): printed as one line, exit code 1."""


#: seeds per simulate call of `pendata simulate`: memory is one chunk's, whatever the number of seeds
#: (64 batches step as fast per batch as 256 and need a quarter of the memory)
SIM_CHUNK = 64
#: with spectra (a batch's are 1151 x 2200 float32, 10 MB)
SIM_CHUNK_RAMAN = 8
#: seeds in one Parquet output: the writer keeps every row group's metadata (one row group per batch,
#: ~40 kB in memory each) until it closes the file, so memory grows with the seeds; CSV does not
MAX_PARQUET_SEEDS = 10_000


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default (unless the help says it, or there is none to say)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("default" in text.lower() or default is None or default is False or default == []
                or default is argparse.SUPPRESS or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """The three CLIs' parser: a usage error is one line and exit 2; help shows every default."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # one line, exit 2 (argparse prints usage too)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def parse_seeds(text: str) -> list[int]:
    """Parse a seed list like ``1,4,10-20`` (ranges inclusive)."""
    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise UsageError(f"malformed seed list {text!r}: {part!r} is not a seed or a range a-b")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise UsageError(f"malformed seed list {text!r}: range {part} runs backwards")
        if hi - lo >= 1_000_000:
            raise UsageError(f"seed range {part} is too long (at most 1000000 seeds)")
        seeds.extend(range(lo, hi + 1))
    if len(seeds) > 1_000_000:
        raise UsageError(f"seed list {text!r} names {len(seeds)} seeds (at most 1000000)")
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            raise UsageError(f"seed list {text!r} repeats seed {seed}")
        seen.add(seed)
    if max(seeds) > 2**32 - 1 - 64:
        raise UsageError(f"seed {max(seeds)} is out of range (0 .. 4294967231)")
    return seeds


def _seeds_type(text: str) -> tuple[int, ...]:
    try:
        return tuple(parse_seeds(text))
    except UsageError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_config_arguments(parser: argparse.ArgumentParser, cls, exclude: tuple[str, ...] = (),
                         defaults: dict | None = None) -> list[str]:
    """One ``--flag`` per field of a config dataclass that has help metadata: its default, type and help.

    A field whose metadata has ``seeds`` takes a seed list (``101-103``); a field whose default is None
    takes a string, or the number its annotation names (``float | None``). ``defaults`` overrides some
    defaults (e.g. an algorithm's own). Returns the fields added; ``config_values`` reads them back. The
    dataclass stays the one place of every default.
    """
    import dataclasses

    added = []
    for f in dataclasses.fields(cls):
        if f.name in exclude or "help" not in f.metadata:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        default = (defaults or {}).get(f.name, default)
        flag = "--" + f.name.replace("_", "-")
        if f.metadata.get("seeds"):
            parser.add_argument(flag, dest=f.name, type=_seeds_type, default=tuple(default),
                                help=f"{f.metadata['help']} (default {','.join(map(str, default))})")
        elif isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default,
                                help=f.metadata["help"])
        else:
            kind = type(default) if default is not None else {"float": float, "int": int}.get(
                str(f.type).partition(" ")[0], str)
            parser.add_argument(flag, dest=f.name, type=kind, default=default, help=f.metadata["help"])
        added.append(f.name)
    return added


def config_values(args: argparse.Namespace, names: list[str]) -> dict:
    """The parsed values of the fields ``add_config_arguments`` added."""
    return {n: getattr(args, n) for n in names}


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (pyarrow's span several)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def check_output(path, flag: str, folder: bool = False) -> None:
    """Refuse an output path that cannot be written, before any work (shared by every CLI)."""
    from .store import StoreError, check_writable

    try:
        check_writable(path, folder=folder)
    except StoreError as exc:
        raise UsageError(f"{flag} {exc}") from None


def _check_workers(workers: int | None) -> None:
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: must be at least 1")


def _positive_minutes(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of minutes") from None
    return v


def _cmd_simulate(args: argparse.Namespace) -> int:
    from .sim import Recipe, RecipeError, SimulationError, simulate
    from .sim.engine import check_dt_minutes

    seeds = parse_seeds(args.seeds)
    out = Path(args.out)
    fmt = out.suffix.lower()
    if fmt not in (".parquet", ".csv"):
        raise UsageError(f"--out {out}: the file must end in .parquet or .csv")
    if fmt == ".parquet" and len(seeds) > MAX_PARQUET_SEEDS:
        raise UsageError(f"--seeds names {len(seeds)} seeds; a .parquet --out holds at most {MAX_PARQUET_SEEDS} "
                         "(one row group per batch, whose metadata the writer keeps in memory, ~40 kB each): "
                         "split the seeds over several runs, or write .csv, which streams in constant memory")
    raman_out = out.with_suffix(".raman.h5") if args.raman else None
    for path in (out, raman_out):
        if path is not None:
            check_output(path, "--out")
    try:
        check_dt_minutes(args.dt_minutes)
        recipe = Recipe.load(args.recipe) if args.recipe else None
        if not 0 <= args.fault <= 8:
            raise UsageError(f"--fault {args.fault}: faults are numbered 0 (none) to 8")
        done, yields, failed_at = _simulate_to(simulate, seeds, recipe, args, out, fmt, raman_out)
    except (SimulationError, RecipeError) as exc:
        raise UsageError(str(exc)) from None
    for seed, y, f in zip(done, yields, failed_at):
        if np.isfinite(f):
            print(f"seed {seed}: FAILED at t = {f:g} h (integration diverged; rows flagged failed)")
        else:
            print(f"seed {seed}: yield {y:.2f} kg")
    if raman_out is not None:
        print(f"raman spectra: {raman_out}")
    return EXIT_FAIL if np.isfinite(failed_at).any() else EXIT_OK


def _simulate_to(simulate, seeds, recipe, args, out: Path, fmt: str, raman_out: Path | None):
    """Simulate in chunks straight into the output (and spectra) file: memory is one chunk's, whatever the
    number of seeds; both files are written, or neither is. (seeds, yields, failure times) of every batch."""
    import h5py
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from .sim.raman import WAVENUMBERS
    from .store import atomic_paths, discard_writer, ensure_space, is_disk_full

    chunk = min(SIM_CHUNK, SIM_CHUNK_RAMAN) if raman_out is not None else SIM_CHUNK
    show = sys.stderr.isatty() and not args.quiet and len(seeds) > chunk
    done, yields, failed_at = [], [], []
    writer = h5 = None
    try:
        with atomic_paths(out, *([raman_out] if raman_out is not None else [])) as tmps:
            try:
                for i in tqdm(range(0, len(seeds), chunk), disable=not show, desc="simulating", unit="chunk"):
                    part = simulate(seeds[i:i + chunk], recipe=recipe, dt_minutes=args.dt_minutes, fault=args.fault,
                                    raman=args.raman, paa_control=not args.no_paa_control,
                                    timing="pensimpy" if args.pensimpy_timing else "exact")
                    table = part.table
                    if fmt == ".parquet":
                        writer = writer or pq.ParquetWriter(tmps[0], table.schema, compression="zstd")
                        writer.write_table(table, row_group_size=table.num_rows // len(part.seeds))
                    else:
                        writer = writer or pacsv.CSVWriter(tmps[0], table.schema)
                        writer.write_table(table)
                    if raman_out is not None:
                        spectra = part.raman
                        ensure_space(tmps[1], spectra.nbytes)     # HDF5 must never meet a full disk itself
                        if h5 is None:
                            h5 = h5py.File(tmps[1], "w")
                            h5.create_dataset("wavenumber", data=WAVENUMBERS)
                            h5.create_dataset("batch", data=np.asarray(seeds, dtype=np.int64))
                            h5.create_dataset("intensity", shape=(len(seeds), *spectra.shape[1:]), dtype=spectra.dtype,
                                              chunks=(1, *spectra.shape[1:]), compression="gzip", compression_opts=4,
                                              shuffle=True)
                            h5.attrs["layout"] = "intensity[batch, row, wavenumber]; rows as in the step table"
                        h5["intensity"][i:i + len(spectra)] = spectra
                    done.append(part.seeds)
                    yields.append(part.yields)
                    failed_at.append(part.failed_at_h)
                writer.close()
                writer = None
                if h5 is not None:
                    h5.close()
                    h5 = None
            finally:                   # after an error only: the files are dropped, quietly
                if writer is not None and fmt == ".parquet":
                    discard_writer(writer)
                elif writer is not None:
                    with contextlib.suppress(Exception):
                        writer.close()
                if h5 is not None:
                    with contextlib.suppress(Exception):
                        h5.close()
    except OSError as exc:
        if is_disk_full(exc):
            raise Failure(f"--out {out}: no space left on device; nothing was written") from None
        raise UsageError(f"--out {out}: cannot write ({exc.strerror or exc})") from None
    return np.concatenate(done), np.concatenate(yields), np.concatenate(failed_at)


def _root(args: argparse.Namespace) -> Path:
    from .store import default_root

    return Path(args.root) if getattr(args, "root", None) else default_root()


def _parse_split(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--split {text!r}: expected three fractions like 0.8,0.1,0.1") from None
    if len(vals) != 3:
        raise UsageError(f"--split {text!r}: expected three fractions (train,val,test)")
    return vals


def _build(command: str, quiet: bool, total: int | None, run):
    """Run a dataset build with a progress bar; user errors become UsageError, a lost lock exit 1."""
    import pyarrow as pa
    from tqdm import tqdm

    from . import store
    from .build import ConfigError, DiskFullError

    bar = tqdm(total=total, desc="batches", unit="batch", disable=not (sys.stderr.isatty() and not quiet))
    try:
        return run(bar)
    except (store.LockedError, DiskFullError) as exc:
        bar.close()
        print(f"pendata {command}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_FAIL
    except (ConfigError, store.StoreError) as exc:
        raise UsageError(str(exc)) from None
    except (pa.ArrowException, OSError) as exc:   # a damaged input (a parent's table) or a failed write
        raise UsageError(f"{one_line(exc)} (pendata verify names a damaged dataset file; the partial build "
                         "is kept for --resume)") from None
    except KeyboardInterrupt:
        print(f"pendata {command}: interrupted; the partial build is kept: rerun with --resume to finish it",
              file=sys.stderr)
        return 130
    finally:
        bar.close()


def _cmd_generate(args: argparse.Namespace) -> int:
    import time

    from . import store
    from .generate import ConfigError, GenerateConfig, generate
    from .parallel import BackendError, check_backend

    root = _root(args)
    try:
        config = GenerateConfig(batches=args.batches, seed=args.seed, strategy=args.strategy,
                                dt_minutes=args.dt_minutes, raman=args.raman, split=_parse_split(args.split),
                                plant=args.plant)
        store.check_name(args.name)
        store.check_root(root, create=False)
        _check_creatable(root)
    except (ConfigError, store.StoreError) as exc:
        raise UsageError(str(exc)) from None
    _check_workers(args.workers)
    try:
        check_backend(args.backend, args.address)
    except BackendError as exc:
        raise UsageError(str(exc)) from None
    t0 = time.perf_counter()
    out = _build("generate", args.quiet, config.batches,
                 lambda bar: generate(config, root, name=args.name, workers=args.workers, resume=args.resume,
                                      backend=args.backend, address=args.address, progress=bar.update,
                                      log=lambda m: None if args.quiet else print(m, file=sys.stderr)))
    if isinstance(out, int):
        return out
    elapsed = time.perf_counter() - t0
    m = out.manifest
    print(f"{out.id}{'  (already built with this config)' if out.reused else ''}")
    print(f"path: {out.path.resolve()}")
    print(f"fingerprint: {m['fingerprint']}")
    s = m["summary"]
    print(f"batches: {s['batches']} ({', '.join(f'{k} {v}' for k, v in s['batches_per_split'].items())}), "
          f"rows per batch: {s['rows_per_batch']}" + ("" if out.reused else f", built in {elapsed:.1f} s"))
    _print_yields(s)
    return EXIT_OK


def _print_yields(summary: dict) -> None:
    print("yield by strategy (kg):")
    for strat, d in summary["by_strategy"].items():
        mean = "-" if d["yield_mean_kg"] is None else f"{d['yield_mean_kg']:.1f}"
        std = "-" if d["yield_std_kg"] is None else f"{d['yield_std_kg']:.1f}"
        failed = f", {d['failed']} failed" if d["failed"] else ""
        print(f"  {strat:<9} {d['batches']:>5} batches  mean {mean:>8}  std {std:>7}{failed}")


def _check_creatable(root: Path) -> None:
    import os

    from .store import StoreError

    probe = root
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise StoreError(f"root {root} is not writable")


def _cmd_variant(args: argparse.Namespace) -> int:
    import time

    from . import store
    from .build import ConfigError
    from .variants import make_variant, parse_rate

    root = _root(args)
    chosen = [name for name, on in (("resample", args.resample is not None), ("irregular", args.irregular),
                                    ("kalman", args.kalman is not None)) if on]
    if len(chosen) != 1:
        raise UsageError("give exactly one transform: --resample RATE, --irregular or --kalman ukf|ekf"
                         if not chosen else f"give one transform at a time (got {', '.join(chosen)})")
    transform = chosen[0]
    _check_workers(args.workers)
    options: dict = {}
    try:
        if transform == "resample":
            options["dt_minutes"] = parse_rate(args.resample)
        elif transform == "irregular":
            options.update(jitter=args.jitter, dropout=args.dropout, seed=args.seed)
        else:
            options.update(method=args.kalman, smooth=args.smooth)
        if args.name:
            store.check_name(args.name)
        store.check_root(root, create=False)
        _check_creatable(root)
    except (ConfigError, store.StoreError) as exc:
        raise UsageError(str(exc)) from None
    t0 = time.perf_counter()
    out = _build("variant", args.quiet, None,
                 lambda bar: make_variant(args.source, transform, root, name=args.name, workers=args.workers,
                                          resume=args.resume, progress=bar.update, **options))
    if isinstance(out, int):
        return out
    m = out.manifest
    print(f"{out.id}{'  (already built with this config)' if out.reused else ''}")
    print(f"path: {out.path.resolve()}")
    print(f"parent: {m['parent']['id']} ({m['parent']['transform']})")
    print(f"fingerprint: {m['fingerprint']}" + ("" if out.reused else f", built in {time.perf_counter() - t0:.1f} s"))
    s = m["summary"]
    if "yield_diff_pct" in s:
        print(f"yield vs parent: median |diff| {s['yield_diff_pct']['median_abs']:.4f} %, "
              f"max {s['yield_diff_pct']['max_abs']:.4f} % ({s['resample_mode']})")
    if "kalman" in s:
        stats = s["kalman"].get("test") or s["kalman"]["all batches"]
        which = "test split" if "test" in s["kalman"] else "all batches"
        for c in ("X", "P", "S"):
            if c in stats:
                d = stats[c]
                ratio = f", {d['ratio']:.1f}x better than the held last assay" if d["ratio"] else ""
                print(f"{c}: RMSE {d['rmse']:.4g} {schema_unit(c)}{ratio}, 95 % coverage {d['coverage95']:.3f} "
                      f"({which})")
    if "mean_dt_h" in s:
        print(f"mean sampling interval {s['mean_dt_h'] * 60:.1f} min, {s['assays_per_batch']:.1f} assays per batch")
    return EXIT_OK


def schema_unit(name: str) -> str:
    from .schema import unit

    return unit(name)


def _cmd_list(args: argparse.Namespace) -> int:
    from . import store

    root = _root(args)
    try:
        store.check_root(root, create=False)
    except store.StoreError as exc:
        raise UsageError(str(exc)) from None
    found = store.entries(root)
    if not found:
        print(f"no datasets under {root}")
        return EXIT_OK
    print(f"{'id':<36} {'batches':>8} {'size MB':>9}  created")
    for e in found:
        size = store.folder_size(e.path) / 1e6
        if not e.complete:
            print(f"{e.id:<36} {'-':>8} {size:>9.1f}  (interrupted: rerun its generate or variant command with --resume)")
            continue
        try:
            m = store.read_manifest(e.path)
            print(f"{e.id:<36} {m['summary']['batches']:>8} {size:>9.1f}  {m['created_utc']}")
        except (store.StoreError, KeyError):
            print(f"{e.id:<36} {'?':>8} {size:>9.1f}  (manifest corrupt: run pendata verify)")
    return EXIT_OK


def _cmd_info(args: argparse.Namespace) -> int:
    from . import store

    try:
        folder = store.resolve(args.dataset, _root(args))
        m = store.read_manifest(folder)
    except store.StoreError as exc:
        raise UsageError(str(exc)) from None
    c = m["config"]
    s = m["summary"]
    print(m["id"])
    print(f"path: {folder.resolve()}")
    print(f"created: {m['created_utc']}  by {c['generator']}")
    print(f"fingerprint: {m['fingerprint']}")
    if m.get("parent"):            # a variant: its parent and the transform's own settings
        print(f"parent: {m['parent']['id']} ({m['parent']['transform']})")
        skip = ("generator", "parent_fingerprint", "parent_id", "transform")
        print("config: " + ", ".join(f"{k} {v}" for k, v in c.items() if k not in skip and not isinstance(v, dict)))
    else:
        print(f"config: batches {c['batches']}, strategy {c['strategy']}, seed {c['seed']}, "
              f"dt {c['dt_minutes']:g} min, raman {c['raman']}, split {','.join(f'{v:g}' for v in c['split'])}, "
              f"plant {c.get('plant', 'indpensim')}")
    print(f"batches: {s['batches']} ({', '.join(f'{k} {v}' for k, v in s['batches_per_split'].items())}), "
          f"rows per batch: {s['rows_per_batch']}, size {store.folder_size(folder) / 1e6:.1f} MB")
    _print_yields(s)
    if s.get("faults"):
        print("faults: " + ", ".join(f"mode {k}: {v}" for k, v in s["faults"].items()))
    return EXIT_OK


def _cmd_verify(args: argparse.Namespace) -> int:
    from . import store

    try:
        folder = store.resolve(args.dataset, _root(args))
    except store.StoreError as exc:
        raise UsageError(str(exc)) from None
    try:
        m = store.verify(folder)
    except store.StoreError as exc:
        print(f"pendata verify: FAILED: {exc}", file=sys.stderr)
        return EXIT_FAIL
    print(f"{m['id']}: OK ({len(m['files'])} files match the manifest; content fingerprint {m['fingerprint']} "
          "recomputed from them)")
    return EXIT_OK


def _cmd_export(args: argparse.Namespace) -> int:
    from . import store
    from .export import ExportError, export

    try:
        res = export(args.dataset, args.format, obs=args.obs, split=args.split, out=args.out, root=args.root,
                     overwrite=args.overwrite)
    except (ExportError, store.StoreError) as exc:
        raise UsageError(str(exc)) from None
    tr = res.transitions
    print(res.name)
    print(f"path: {res.path.resolve()}")
    print(f"source: {tr.source['id']} (fingerprint {tr.source['fingerprint']})")
    print(tr.summary())
    print(f"{res.bytes / 1e6:.1f} MB written in {res.seconds:.1f} s")
    if args.format == "minari":
        print(f"load: MINARI_DATASETS_PATH={res.path.parents[2].resolve()} python -c \"import minari; "
              f"d = minari.load_dataset('{res.name}')\"")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pendata`` command."""
    from . import __version__

    p = Parser(prog="pendata", description="IndPenSim penicillin plant: simulate batches, build datasets.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    s = sub.add_parser("simulate", help="simulate batches and write one row per control step",
                       description="Simulate IndPenSim batches (one per seed) and write one row per control "
                                   "step and batch to a Parquet or CSV file; print each batch's yield.")
    s.add_argument("--seeds", required=True, help="seeds: list and ranges, e.g. 1,4,10-20")
    s.add_argument("--out", required=True, help="output file, .parquet or .csv")
    s.add_argument("--recipe", help="recipe JSON (PenSimPy profile shape); channels left out keep the default")
    s.add_argument("--dt-minutes", type=_positive_minutes, default=12.0,
                   help="control interval in minutes; must divide 230 h (default 12)")
    s.add_argument("--fault", type=int, default=0, help="fault mode 0-8 (PenSimPy numbering; default 0 none)")
    s.add_argument("--raman", action="store_true", help="also write simulated Raman spectra beside --out (rows.parquet: rows.raman.h5)")
    s.add_argument("--no-paa-control", action="store_true",
                   help="take Fpaa from the recipe instead of IndPenSim's PAA loop (on by default, as in PenSimPy)")
    s.add_argument("--pensimpy-timing", action="store_true",
                   help="reproduce PenSimPy's step lengths (its float-arange defect), to compare with its files")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)

    root_help = "dataset root (default $PENDATA_HOME, else ./datasets)"
    g = sub.add_parser("generate", help="build a versioned batch dataset",
                       description="Simulate batches and build a versioned dataset folder (Parquet per split, "
                                   "per-batch table, card, manifest) under the root; print its id, path and "
                                   "yields by strategy. A config already built under the name is reported, not "
                                   "rebuilt; a new config gets the next version.")
    g.add_argument("--batches", type=int, default=100, help="number of batches (default 100)")
    g.add_argument("--out", dest="root", help=root_help)
    g.add_argument("--name", default="indpensim", help="dataset name; the id is pensim/<name>-v<N> (default indpensim)")
    g.add_argument("--seed", type=int, default=0, help="dataset seed 0-3999; seed 0 uses simulator seeds 1..N")
    g.add_argument("--strategy", default="mix", help="mix (IndPenSim's 30/30/30/10), recipe, operator, apc, fault")
    g.add_argument("--dt-minutes", type=_positive_minutes, default=12.0, help="control interval (default 12)")
    g.add_argument("--raman", action="store_true", help="also generate Raman spectra (raman.h5); APC batches "
                   "then control PAA from a PLS estimate")
    g.add_argument("--workers", type=int, default=None, help="worker processes (default: one per CPU for large jobs, one for small ones)")
    g.add_argument("--split", default="0.8,0.1,0.1", help="train,val,test fractions by batch (default 0.8,0.1,0.1)")
    g.add_argument("--plant", default="indpensim", choices=["indpensim", "env"],
                   help="indpensim: IndPenSim's set, the PAA loop on APC batches only; env: every batch on the "
                        "control env's plant (PAA loop on), for offline RL on the deployed dynamics")
    g.add_argument("--resume", action="store_true", help="finish an interrupted build of the same config")
    g.add_argument("--backend", default="local", choices=["local", "ray"], help="local processes or Ray tasks")
    g.add_argument("--address", default=None, help="Ray cluster address (with --backend ray)")
    g.add_argument("--quiet", action="store_true", help="no progress bar or notes")
    g.set_defaults(func=_cmd_generate)

    v = sub.add_parser("variant", help="derive a dataset variant (resample, irregular, Kalman estimates)",
                       description="Derive a variant of a dataset: --resample to another control interval, "
                                   "--irregular sampling with noise and late assays, or --kalman state "
                                   "estimates. The variant is a dataset of its own, naming its parent.")
    v.add_argument("source", help="parent dataset: id (pensim/<name>[-v<N>], resolved under --out) or folder")
    v.add_argument("--out", dest="root", help=root_help)
    v.add_argument("--name", help="variant name (default <parent name>-<transform>)")
    v.add_argument("--resample", metavar="RATE", help="another sampling rate, e.g. 6min, 24min, 60min")
    v.add_argument("--irregular", action="store_true", help="jittered, noisy online samples; uneven late assays")
    v.add_argument("--jitter", type=float, default=0.3, help="irregular: +- fraction of the interval (default 0.3)")
    v.add_argument("--dropout", type=float, default=0.05, help="irregular: fraction of samples lost (default 0.05)")
    v.add_argument("--seed", type=int, default=0, help="irregular: seed of timing and noise (default 0)")
    v.add_argument("--kalman", choices=["ukf", "ekf"], help="state estimates of X, P, S, PAA, NH3, viscosity")
    v.add_argument("--smooth", action="store_true", help="kalman: add RTS-smoothed estimates")
    v.add_argument("--workers", type=int, default=None, help="worker processes")
    v.add_argument("--resume", action="store_true", help="finish an interrupted build of the same variant")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_variant)

    ex = sub.add_parser("export", help="export a dataset's transitions for offline RL (Minari, npz)",
                        description="Write a verified dataset's transitions (pendata.transitions: the env's "
                                    "observations, deviation actions, rewards in kg, terminations) as a Minari "
                                    "dataset (one episode per batch, pendata/PenSim-v0's spaces and spec) or as "
                                    "D4RL-style npz arrays; the export appears complete or not at all.")
    ex.add_argument("dataset", help="id (pensim/<name>[-v<N>]) or folder")
    ex.add_argument("--format", required=True, choices=["minari", "npz"], help="minari (extra [minari]) or npz")
    ex.add_argument("--obs", default="online", choices=["online", "estimated", "oracle"],
                    help="observation set (estimated needs a `pendata variant --kalman ukf` dataset)")
    ex.add_argument("--split", choices=["train", "validation", "test"], help="one split (default: all)")
    ex.add_argument("--out", help="minari: a Minari datasets root (default $MINARI_DATASETS_PATH, else "
                                  "~/.minari/datasets); npz: a folder (default: the current one)")
    ex.add_argument("--root", help=root_help)
    ex.add_argument("--overwrite", action="store_true", help="replace an existing export of the same name")
    ex.set_defaults(func=_cmd_export)

    ls = sub.add_parser("list", help="list the datasets under a root", description="List dataset ids, "
                        "batch counts, sizes and creation times under a root.")
    ls.add_argument("--root", help=root_help)
    ls.set_defaults(func=_cmd_list)
    inf = sub.add_parser("info", help="summarise a dataset", description="Print a dataset's card summary.")
    inf.add_argument("dataset", help="id (pensim/<name>[-v<N>]) or folder")
    inf.add_argument("--root", help=root_help)
    inf.set_defaults(func=_cmd_info)
    ver = sub.add_parser("verify", help="re-hash a dataset's files against its manifest",
                         description="Re-hash every file of a dataset against its manifest and recompute the "
                                     "content fingerprint from the files; name the first mismatch and exit 1.")
    ver.add_argument("dataset", help="id (pensim/<name>[-v<N>]) or folder")
    ver.add_argument("--root", help=root_help)
    ver.set_defaults(func=_cmd_verify)
    return p


def run_cli(prog: str, parser: argparse.ArgumentParser, argv: Sequence[str] | None,
            user_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Parse, run the chosen command, and turn user errors into one line and exit 2 (shared by every CLI)."""
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except Failure as exc:
        print(f"{prog} {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_FAIL
    except (UsageError, *user_errors) as exc:
        print(f"{prog} {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{prog} {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return EXIT_OK
    except OSError as exc:   # the file system refused (full disk, a path that changed under the run)
        print(f"{prog} {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_FAIL


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``pendata``."""
    return run_cli("pendata", build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
