"""Benchmark the batched simulator (issue: simulator performance).

Prints, for 1, 10 and 100 default-recipe batches: wall time per batch and
batches/s of the default integrator (adaptive ETDRK4) and of the baseline run
in the same process (IndPenSim's fixed-step RK4 at 0.005 h, in the same
compiled kernel), their ratio, and the speed-up over PenSimPy's published
per-batch times; RHS evaluations per 12-min step; the yield error of both
integrators against a tight scipy LSODA integration of the same right-hand
side; peak memory for 100 batches; and the cold start with compilation.

    python scripts/bench_sim.py [--lsoda-seeds 3] [--skip-cold]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from pendata import Engine, Recipe, simulate
from pendata.sim.engine import RECORD
from pendata.sim.reference import run_lsoda

PENSIMPY_CPP_S = 2.73      # per batch, C++ path (../shared/reference/pensimpy/README.md)
PENSIMPY_PY_S = 24.2       # per batch, Python path


def _engine_run(seeds, method):
    eng = Engine(method=method)
    eng.reset(seeds)
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    utab = np.broadcast_to(tab, (len(seeds),) + tab.shape)
    t0 = time.perf_counter()
    rec = eng.run(utab)
    return time.perf_counter() - t0, rec, eng


def _best_of(fn, repeat):
    best = None
    for _ in range(repeat):
        out = fn()
        if best is None or out[0] < best[0]:
            best = out
    return best


def _child(code: str, env=None) -> tuple[float, str]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return time.perf_counter() - t0, r.stdout.strip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lsoda-seeds", type=int, default=3, help="seeds checked against LSODA (about 3 s each)")
    ap.add_argument("--skip-cold", action="store_true", help="skip the cold-start (compilation) measurement")
    args = ap.parse_args()
    import numba

    print(f"threads: {numba.get_num_threads()}  (numba {numba.__version__})")
    _engine_run([1], "etdrk4")
    _engine_run([1], "rk4")

    print("\nthroughput (Engine.run, default recipe, 12-min steps)")
    print(f"{'batches':>8} {'ETDRK4 s/batch':>15} {'batches/s':>10} {'RK4 s/batch':>12} {'ETD vs RK4':>11} "
          f"{'vs PenSimPy C++':>16} {'vs PenSimPy Py':>15}")
    for n in (1, 10, 100):
        seeds = list(range(1, n + 1))
        repeat = 5 if n < 100 else 3
        t_etd, _, eng = _best_of(lambda s=seeds: _engine_run(s, "etdrk4"), repeat)
        t_rk4, _, _ = _best_of(lambda s=seeds: _engine_run(s, "rk4"), max(1, repeat - 2))
        print(f"{n:>8} {t_etd / n:>15.4f} {n / t_etd:>10.1f} {t_rk4 / n:>12.4f} {t_rk4 / t_etd:>10.2f}x "
              f"{PENSIMPY_CPP_S * n / t_etd:>15.0f}x {PENSIMPY_PY_S * n / t_etd:>14.0f}x")
    nfe = eng.INTEG[:, 1].mean() / eng.n_steps
    print(f"RHS evaluations per 12-min step: ETDRK4 {nfe:.1f} (mean over 100 batches), RK4 160")

    t0 = time.perf_counter()
    simulate(range(1, 101))
    t_full = time.perf_counter() - t0
    print(f"simulate() 100 batches incl. the Arrow table and assays: {t_full:.2f} s")

    print(f"\nintegration error against scipy LSODA (rtol 1e-10) of the same model, seeds 1-{args.lsoda_seeds}")
    print(f"{'seed':>5} {'LSODA kg':>12} {'ETDRK4 err %':>13} {'RK4 err %':>10}")
    tab = Recipe().table(0.2, 1150)
    yi = RECORD.index("yield_kg")
    errs = []
    for seed in range(1, args.lsoda_seeds + 1):
        ref = run_lsoda(seed, tab, rtol=1e-10)[:, yi].sum()
        e = simulate([seed]).yields[0]
        r = simulate([seed], method="rk4").yields[0]
        errs.append((e / ref - 1) * 100)
        print(f"{seed:>5} {ref:>12.4f} {errs[-1]:>+13.5f} {(r / ref - 1) * 100:>+10.5f}")

    code = ("import resource, pendata; r = pendata.simulate(range(1, 101)); "
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    _, rss = _child(code)
    print(f"\npeak memory, 100 batches via simulate() in a fresh process: {int(rss) / 1024:.0f} MiB")
    if not args.skip_cold:
        with tempfile.TemporaryDirectory() as cache:
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            t_cold, _ = _child("import pendata; pendata.simulate(range(1, 101))", env)
            t_warm, _ = _child("import pendata; pendata.simulate(range(1, 101))", env)
        print(f"100 batches in a fresh process: cold (compiling) {t_cold:.1f} s, warm (cached kernel) {t_warm:.1f} s")


if __name__ == "__main__":
    main()
