"""Benchmark ``pendata generate`` (issue: datasets performance).

Each build runs as the real command in a fresh process (warm numba cache) and
reports wall time and peak memory (max RSS of the process and its workers).
The baseline, run in the same script, is the bare simulation of the same
batches (``pendata.simulate``) with no table, file, card or manifest: the
ratio says what building a dataset costs on top of simulating it.

    python scripts/bench_generate.py [--large 1000] [--raman 20] [--skip-large]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

_CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from pendata.cli import main
rc = main(sys.argv[1:])
wall = time.perf_counter() - t0
self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
kids_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({"rc": rc, "wall": wall, "rss_mb": max(self_kb, kids_kb) / 1024}), file=sys.stderr)
"""


def _generate(root: Path, *args: str) -> dict:
    r = subprocess.run([sys.executable, "-c", _CHILD, "generate", "--out", str(root), "--quiet", *args],
                       capture_output=True, text=True, check=True)
    return json.loads(r.stderr.strip().splitlines()[-1])


def _simulate_only(n: int) -> float:
    code = ("import time, pendata; pendata.simulate([1]); t = time.perf_counter(); "
            f"[pendata.simulate(range(i, min(i + 50, {n}) + 1)) for i in range(1, {n} + 1, 50)]; "
            "print(time.perf_counter() - t)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(r.stdout.strip())


def _size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--large", type=int, default=1000, help="batches of the large build (default 1000)")
    ap.add_argument("--raman", type=int, default=20, help="batches of the --raman build (default 20)")
    ap.add_argument("--skip-large", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _generate(tmp / "warm", "--batches", "2")   # load the compiled kernel once
        print(f"{'build':<34} {'wall s':>8} {'s/batch':>8} {'peak MiB':>9} {'size MB':>8} {'vs simulate':>12}")
        cases = [("100 batches (default)", 100, []), ("100 batches, --workers 2", 100, ["--workers", "2"])]
        if not args.skip_large:
            cases.append((f"{args.large} batches (default workers)", args.large, []))
        sims = {}
        for label, n, extra in cases:
            out = _generate(tmp / label.replace(" ", "_").replace(",", ""), "--batches", str(n), *extra)
            if n not in sims:
                sims[n] = _simulate_only(n)
            folder = next((tmp / label.replace(" ", "_").replace(",", "")).glob("indpensim-v*"))
            print(f"{label:<34} {out['wall']:>8.2f} {out['wall'] / n:>8.3f} {out['rss_mb']:>9.0f} "
                  f"{_size_mb(folder):>8.1f} {out['wall'] / sims[n]:>11.2f}x")
        for n, t in sims.items():
            print(f"{'baseline: simulate only, ' + str(n):<34} {t:>8.2f} {t / n:>8.3f}")
        n = args.raman
        out = _generate(tmp / "raman", "--batches", str(n), "--raman")
        folder = next((tmp / "raman").glob("indpensim-v*"))
        h5 = folder / "raman.h5"
        print(f"\n--raman, {n} batches: {out['wall']:.1f} s ({out['wall'] / n:.2f} s/batch), peak "
              f"{out['rss_mb']:.0f} MiB; raman.h5 {h5.stat().st_size / 1e6:.0f} MB "
              f"({h5.stat().st_size / 1e6 / n:.1f} MB/batch, raw float32 "
              f"{n * 1151 * 2200 * 4 / 1e6 / n:.1f} MB/batch); whole folder {_size_mb(folder):.0f} MB")


if __name__ == "__main__":
    main()
