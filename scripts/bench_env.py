"""Benchmark the control environment and the baselines (issue: environment and evaluation).

Prints the time per batch-step of a 64-batch vector environment against 64
single environments stepped in a Python loop (the baseline, in the same
process), their ratio, the compiled engine's own time per batch-step (the
physics every env pays, so the ceiling of that ratio), and the perfect-model
MPC's compute per batch next to the recipe's, with the yield it gains.

    python scripts/bench_env.py [--batches 64] [--steps 200] [--mpc-seeds 3] [--repeats 3]
"""
from __future__ import annotations

import argparse
import time

import numba
import numpy as np

from pendata import Engine, Recipe
from pendata.env import ENV_ACTIONS, PenSimEnv, PenSimVectorEnv

PENSIMPY_S_PER_STEP = 2.73 / 1150     # PenSimPy's C++ path: 1150 steps in 2.73 s (../shared/reference/pensimpy)


def _one(seed: int) -> Engine:
    eng = Engine()
    eng.reset([seed])
    return eng


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--mpc-seeds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3, help="timings are the median of this many runs")
    ap.add_argument("--target", type=float, default=50.0, help="the speed-up asked of the vector env (default 50)")
    args = ap.parse_args()
    n, steps = args.batches, args.steps
    a = np.zeros((n, len(ENV_ACTIONS)), dtype=np.float32)
    warm = PenSimVectorEnv(2)
    warm.reset(seed=[1, 2])
    warm.step(a[:2])
    single = PenSimEnv()
    single.reset(seed=1)
    single.step(a[0])

    def median_time(setup, run, reps):
        """Median over reps of run()'s wall time, each from a fresh setup() (the same batches every time)."""
        times = []
        for _ in range(reps):
            state = setup()
            t0 = time.perf_counter()
            run(state)
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    seeds = list(range(1, n + 1))

    def vec_setup():
        vec = PenSimVectorEnv(n)
        vec.reset(seed=seeds)
        return vec

    def vec_run(vec):
        for _ in range(steps):
            vec.step(a)

    def single_setup():
        envs = [PenSimEnv() for _ in range(n)]
        for i, e in enumerate(envs):
            e.reset(seed=seeds[i])
        return envs

    def single_run(envs):
        for _ in range(steps):
            for e in envs:
                e.step(a[0])

    plant = Engine()                                             # the environments' default 12-min interval
    recipe = Recipe().table(plant.dt_h, plant.n_steps)
    u = [np.tile(recipe[k], (n, 1)) for k in range(steps)]

    def engine_setup(batches=n):
        eng = Engine()
        eng.reset(seeds[:batches])
        return eng

    def engine_run(eng):
        for k in range(steps):
            eng.step(u[k][:eng.Y.shape[0]])

    reps = args.repeats
    t_vec = median_time(vec_setup, vec_run, reps) / (n * steps)
    t_single = median_time(single_setup, single_run, reps) / (n * steps)
    print(f"{n} batches x {steps} steps (median of {reps}): vector env {t_vec * 1e6:.1f} us per batch-step, "
          f"{n} single envs in a loop {t_single * 1e6:.1f} us per batch-step: {t_single / t_vec:.1f}x")

    # the physics alone: the compiled engine stepping the same batches, no environment around it
    probe = engine_setup()
    engine_run(probe)
    evals = probe.INTEG[:, 1].mean() / steps
    t_eng = median_time(engine_setup, engine_run, reps) / (n * steps)
    print(f"the engine alone: {t_eng * 1e6:.1f} us per batch-step ({evals:.0f} "
          f"right-hand-side evaluations each), so no vector env can beat {n} single envs by more than "
          f"{t_single / t_eng:.1f}x; the vector env's own overhead is {(t_vec - t_eng) * 1e6:.1f} us per batch-step")

    # what one single env pays: the physics of its batches one at a time (one thread) and the Python around it
    t_one = np.median([median_time(lambda s=s: _one(s), engine_run, 1) / steps for s in seeds[:8]])
    py_single, py_vec = t_single - t_one, max(t_vec - t_eng, 0.0)
    print(f"one single env step: {t_one * 1e6:.1f} us of physics (one batch, one thread; median of seeds 1-8), "
          f"{py_single * 1e6:.1f} us of Python; the ratio is (physics + Python of a single env) / (physics of "
          f"{n} batches on {numba.get_num_threads()} threads + the vector env's {py_vec * 1e6:.1f} us)")
    # physics f times cheaper, Python unchanged: (py_single + t_one / f) / (t_eng / f + py_vec) >= target
    goal = args.target
    if py_single - goal * py_vec <= 0:
        need = f"at no physics cost, not even free physics (the Python alone gives {py_single / py_vec:.0f}x)"
    else:
        f = (goal * t_eng - t_one) / (py_single - goal * py_vec)
        need = f"with physics {f:.0f}x cheaper than today's" if f > 1 else "today"
    print(f"{goal:g}x would be reached {need}")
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
