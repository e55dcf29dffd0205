"""Benchmark the control environment and the baselines (issue: environment and evaluation).

Prints the time per batch-step of a 64-batch vector environment against 64
single environments stepped in a Python loop (the baseline, in the same
process), their ratio, the compiled engine's own time per batch-step (the
physics every env pays, so the ceiling of that ratio), and the perfect-model
MPC's compute per batch next to the recipe's, with the yield it gains.

    python scripts/bench_env.py [--batches 64] [--steps 200] [--mpc-seeds 3]
"""
from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from pendata.env import ACTIONS, PenSimEnv, PenSimVectorEnv
from pendata import Engine, Recipe

PENSIMPY_S_PER_STEP = 2.73 / 1150     # PenSimPy's C++ path: 1150 steps in 2.73 s (../shared/reference/pensimpy)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--mpc-seeds", type=int, default=3)
    args = ap.parse_args()
    n, steps = args.batches, args.steps
    a = np.zeros((n, len(ACTIONS)), dtype=np.float32)
    warm = PenSimVectorEnv(2)
    warm.reset(seed=[1, 2])
    warm.step(a[:2])
    single = PenSimEnv()
    single.reset(seed=1)
    single.step(a[0])

    vec = PenSimVectorEnv(n)
    vec.reset(seed=list(range(1, n + 1)))
    t0 = time.perf_counter()
    for _ in range(steps):
        vec.step(a)
    t_vec = (time.perf_counter() - t0) / (n * steps)

    envs = [PenSimEnv() for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=i + 1)
    t0 = time.perf_counter()
    for _ in range(steps):
        for e in envs:
            e.step(a[0])
    t_single = (time.perf_counter() - t0) / (n * steps)
    print(f"{n} batches x {steps} steps: vector env {t_vec * 1e6:.1f} us per batch-step, "
          f"{n} single envs in a loop {t_single * 1e6:.1f} us per batch-step: {t_single / t_vec:.1f}x")

    # the physics alone: the compiled engine stepping the same batches, no environment around it
    eng = Engine()                                    # the environments' default 12-min interval
    eng.reset(list(range(1, n + 1)))
    recipe = Recipe().table(eng.dt_h, eng.n_steps)
    u = [np.tile(recipe[k], (n, 1)) for k in range(steps)]
    t0 = time.perf_counter()
    for k in range(steps):
        eng.step(u[k])
    t_eng = (time.perf_counter() - t0) / (n * steps)
    print(f"the engine alone: {t_eng * 1e6:.1f} us per batch-step ({eng.INTEG[:, 1].mean() / steps:.0f} "
          f"right-hand-side evaluations each), so no vector env can beat {n} single envs by more than "
          f"{t_single / t_eng:.1f}x; the vector env's own overhead is {(t_vec - t_eng) * 1e6:.1f} us per batch-step")

    # what one single env pays: the physics of one batch (one thread) and the Python around it
    one = Engine()
    one.reset([1])
    t0 = time.perf_counter()
    for k in range(steps):
        one.step(u[k][:1])
    t_one = (time.perf_counter() - t0) / steps
    print(f"one single env step: {t_one * 1e6:.1f} us of physics (one batch, one thread), "
          f"{(t_single - t_one) * 1e6:.1f} us of Python; the ratio is at most "
          f"(physics + Python) / (physics of {n} batches on {numba.get_num_threads()} threads + vector env) "
          f"and tends to {(t_single - t_one) / max(t_vec - t_eng, 1e-9):.0f}x only as the physics tends to zero")
    print(f"against PenSimPy ({PENSIMPY_S_PER_STEP * 1e6:.0f} us per batch-step, C++ path): vector env "
          f"{PENSIMPY_S_PER_STEP / t_vec:.0f}x, one single env {PENSIMPY_S_PER_STEP / t_single:.0f}x")

    from policies.baselines import MPCPolicy, RecipePolicy
    from policies.evaluate import run_policy

    seeds = list(range(100, 100 + args.mpc_seeds))
    rec = run_policy(RecipePolicy(), seeds)
    mpc = run_policy(MPCPolicy(), seeds)
    gain = mpc["summary"]["yield_kg"]["mean"] - rec["summary"]["yield_kg"]["mean"]
    print(f"seeds {seeds[0]}-{seeds[-1]}: recipe {rec['summary']['yield_kg']['mean']:.1f} kg "
          f"({rec['seconds_per_batch']:.2f} s/batch), MPC {mpc['summary']['yield_kg']['mean']:.1f} kg "
          f"({mpc['seconds_per_batch']:.1f} s/batch, {mpc['model_steps_per_batch']:,.0f} model steps/batch): "
          f"{gain:+.1f} kg ({gain / rec['summary']['yield_kg']['mean'] * 100:+.2f} %)")


if __name__ == "__main__":
    main()
