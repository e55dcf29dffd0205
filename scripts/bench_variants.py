"""Benchmark ``pendata variant`` (issue: dataset variants performance).

Builds the default 100-batch dataset, then times, as real commands in fresh
processes: the 6-min and 24-min resamples, the irregular variant, and UKF
(and EKF) estimation over all 100 batches of the irregular variant; prints
wall time, per-batch cost and the estimates' accuracy against the naive
estimate (the last delayed assay held). The baseline in the same run is the
plain generation of the parent.

    python scripts/bench_variants.py [--batches 100] [--skip-ekf]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _cli(*args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pendata.cli", *args, "--quiet"], check=True, capture_output=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=100)
    ap.add_argument("--skip-ekf", action="store_true")
    args = ap.parse_args()
    n = args.batches
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t_gen = _cli("generate", "--batches", str(n), "--out", tmp)
        print(f"{'build':<36} {'wall s':>8} {'s/batch':>8} {'vs generate':>12}")
        print(f"{'generate (baseline)':<36} {t_gen:>8.1f} {t_gen / n:>8.3f} {1:>11.2f}x")
        jobs = [("resample 6min", ["--resample", "6min"]), ("resample 24min", ["--resample", "24min"]),
                ("irregular", ["--irregular"])]
        for label, extra in jobs:
            t = _cli("variant", "pensim/indpensim-v1", "--out", tmp, *extra)
            print(f"{label:<36} {t:>8.1f} {t / n:>8.3f} {t / t_gen:>11.2f}x")
        methods = ["ukf"] + ([] if args.skip_ekf else ["ekf"])
        for method in methods:
            for source in ("pensim/indpensim-v1", "pensim/indpensim-irregular-v1"):
                t = _cli("variant", source, "--out", tmp, "--kalman", method)
                print(f"{method.upper() + ' on ' + source.split('/')[1]:<36} {t:>8.1f} {t / n:>8.3f} "
                      f"{t / t_gen:>11.2f}x")
        print("\naccuracy (pooled over all batches; rows after each batch's first assay)")
        print(f"{'variant':<44} {'ch':<4} {'RMSE':>8} {'naive':>8} {'ratio':>6} {'cov95':>6}")
        for folder in sorted(root.glob("*-ukf-v1")) + sorted(root.glob("*-ekf-v1")):
            s = json.loads((folder / "manifest.json").read_text())["summary"]["kalman"]["all batches"]
            for c in ("X", "P", "S", "PAA"):
                d = s[c]
                naive = "-" if d["naive_rmse"] is None else f"{d['naive_rmse']:.3f}"
                ratio = "-" if d["ratio"] is None else f"{d['ratio']:.2f}"
                print(f"{folder.name:<44} {c:<4} {d['rmse']:>8.3f} {naive:>8} {ratio:>6} {d['coverage95']:>6.3f}")
        for folder in sorted(root.glob("*min-v1")):
            y = json.loads((folder / "manifest.json").read_text())["summary"]["yield_diff_pct"]
            print(f"{folder.name}: yield vs parent median |diff| {y['median_abs']:.4f} %, max {y['max_abs']:.4f} %")


if __name__ == "__main__":
    main()
