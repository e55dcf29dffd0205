"""The ``pendata`` command line."""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """A user mistake: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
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
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist")
    try:
        check_dt_minutes(args.dt_minutes)
        recipe = Recipe.load(args.recipe) if args.recipe else None
        if not 0 <= args.fault <= 8:
            raise UsageError(f"--fault {args.fault}: faults are numbered 0 (none) to 8")
        result = _simulate_chunked(simulate, seeds, recipe, args)
    except (SimulationError, RecipeError) as exc:
        raise UsageError(str(exc)) from None
    _write_rows(result.table, out, fmt, rows_per_batch=result.table.num_rows // len(seeds))
    if result.raman is not None:
        _write_raman(out.with_suffix(".raman.h5"), result.seeds, result.raman)
    for seed, y, f in zip(result.seeds, result.yields, result.failed_at_h):
        if np.isfinite(f):
            print(f"seed {seed}: FAILED at t = {f:g} h (integration diverged; rows flagged failed)")
        else:
            print(f"seed {seed}: yield {y:.2f} kg")
    if result.raman is not None:
        print(f"raman spectra: {out.with_suffix('.raman.h5')}")
    return EXIT_FAIL if len(result.failed) else EXIT_OK


def _simulate_chunked(simulate, seeds, recipe, args):
    """Simulate in chunks (bounded memory, progress on a terminal); one result."""
    import pyarrow as pa
    from tqdm import tqdm

    from .sim.simulate import SimResult

    chunk = 256
    parts = []
    show = sys.stderr.isatty() and not args.quiet and len(seeds) > chunk
    for i in tqdm(range(0, len(seeds), chunk), disable=not show, desc="simulating", unit="chunk"):
        parts.append(simulate(seeds[i:i + chunk], recipe=recipe, dt_minutes=args.dt_minutes, fault=args.fault,
                              raman=args.raman, paa_control=not args.no_paa_control,
                              timing="pensimpy" if args.pensimpy_timing else "exact"))
    if len(parts) == 1:
        return parts[0]
    return SimResult(np.concatenate([p.seeds for p in parts]), np.concatenate([p.yields for p in parts]),
                     np.concatenate([p.failed_at_h for p in parts]), pa.concat_tables([p.table for p in parts]),
                     None if parts[0].raman is None else np.concatenate([p.raman for p in parts]))


def _write_rows(table, out: Path, fmt: str, rows_per_batch: int) -> None:
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    from .store import atomic_path

    try:
        with atomic_path(out) as tmp:
            if fmt == ".parquet":
                pq.write_table(table, tmp, row_group_size=rows_per_batch, compression="zstd")
            else:
                pacsv.write_csv(table, tmp)
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write ({exc.strerror or exc})") from None


def _write_raman(path: Path, seeds: np.ndarray, spectra: np.ndarray) -> None:
    import h5py

    from .sim.raman import WAVENUMBERS
    from .store import atomic_path

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            h5.create_dataset("wavenumber", data=WAVENUMBERS)
            h5.create_dataset("batch", data=seeds)
            h5.create_dataset("intensity", data=spectra, chunks=(1, spectra.shape[1], spectra.shape[2]),
                              compression="gzip", compression_opts=4, shuffle=True)
            h5.attrs["layout"] = "intensity[batch, row, wavenumber]; rows as in the step table"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``pendata`` command."""
    from . import __version__

    p = _Parser(prog="pendata", description="IndPenSim penicillin plant: simulate batches, build datasets.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="simulate batches and write one row per control step",
                       description="Simulate IndPenSim batches (one per seed) and write one row per control "
                                   "step and batch to a Parquet or CSV file; print each batch's yield.")
    s.add_argument("--seeds", required=True, help="seeds: list and ranges, e.g. 1,4,10-20")
    s.add_argument("--out", required=True, help="output file, .parquet or .csv")
    s.add_argument("--recipe", help="recipe JSON (PenSimPy profile shape); channels left out keep the default")
    s.add_argument("--dt-minutes", type=_positive_minutes, default=12.0,
                   help="control interval in minutes; must divide 230 h (default 12)")
    s.add_argument("--fault", type=int, default=0, help="fault mode 0-8 (PenSimPy numbering; default 0 none)")
    s.add_argument("--raman", action="store_true", help="also write simulated Raman spectra to <out>.raman.h5")
    s.add_argument("--no-paa-control", action="store_true",
                   help="take Fpaa from the recipe instead of IndPenSim's PAA loop (on by default, as in PenSimPy)")
    s.add_argument("--pensimpy-timing", action="store_true",
                   help="reproduce PenSimPy's step lengths (its float-arange defect), to compare with its files")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_simulate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``pendata``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as exc:
        print(f"pendata {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"pendata {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
