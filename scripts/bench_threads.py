"""Two single-thread agent jobs side by side: the simulator kernels' threads left at every CPU, or set with torch's.

An agent job (``policies train``, a ``scripts/agents.py`` run, an evaluation)
gives torch one thread and steps the plant, whose numba kernels share
torch's OpenMP runtime. Left at every CPU, each of the plant's parallel steps
wakes an OpenMP worker that then spins between steps: a core per job. This
runs ``--jobs`` such jobs at once (the plant's steps of ``--envs`` batches with
a TD3 update after every step, as ``policies train`` interleaves them), once
with the kernels at every CPU (as before ``pendata.parallel.set_threads``)
and once with them at the job's one thread, and prints each job's wall and
CPU seconds and the ratios. The plant's rows are the same either way
(checked).

    python scripts/bench_threads.py [--jobs 2] [--steps 300] [--envs 2]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time


def _job(limit: bool, steps: int, envs: int) -> tuple[float, float, float]:
    import numba
    import numpy as np
    import torch

    from pendata.env import ENV_ACTIONS, PenSimVectorEnv
    from pendata.parallel import set_threads
    from policies.buffer import ReplayBuffer
    from policies.td3 import TD3, TD3Config

    if limit:
        set_threads(1)
    else:
        torch.set_num_threads(1)
        numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    env = PenSimVectorEnv(envs, obs="estimated")
    obs, _ = env.reset(seed=list(range(1, envs + 1)))
    agent = TD3(obs.shape[1], len(ENV_ACTIONS), TD3Config(), seed=0)
    buf = ReplayBuffer(obs.shape[1], len(ENV_ACTIONS), steps * envs)
    rng = np.random.default_rng(0)
    act = np.zeros((envs, len(ENV_ACTIONS)), dtype=np.float32)
    t0, c0 = time.perf_counter(), os.times()
    for _ in range(steps):
        nxt, rew, term, trunc, _ = env.step(act)
        buf.add(obs, act, rew, nxt, term)
        obs = nxt
        agent.update(buf.sample(min(256, buf.size), rng))
    c1 = os.times()
    return time.perf_counter() - t0, (c1.user + c1.system) - (c0.user + c0.system), float(obs.sum())


def _side_by_side(limit: bool, jobs: int, steps: int, envs: int) -> list[tuple[float, float, float]]:
    with mp.get_context("spawn").Pool(jobs) as pool:
        return pool.starmap(_job, [(limit, steps, envs)] * jobs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2, help="jobs at once (default 2: this machine's cores)")
    ap.add_argument("--steps", type=int, default=300, help="plant steps per job")
    ap.add_argument("--envs", type=int, default=2, help="batches each job steps together")
    args = ap.parse_args()
    if min(args.jobs, args.steps, args.envs) < 1:
        print("bench_threads: --jobs, --steps and --envs must be at least 1", file=sys.stderr)
        return 2
    print(f"{args.jobs} jobs at once on {os.cpu_count()} CPUs, each {args.steps} plant steps of {args.envs} "
          "batches with a TD3 update after each")
    res = {}
    for limit, label in ((False, "kernels at every CPU (before)"), (True, "kernels at the job's 1 thread")):
        r = _side_by_side(limit, args.jobs, args.steps, args.envs)
        res[limit] = r
        wall = max(x[0] for x in r)
        cpu = sum(x[1] for x in r) / len(r)
        print(f"  {label}: slowest job {wall:.2f} s wall, {cpu:.2f} CPU s per job")
    if {x[2] for x in res[False]} != {x[2] for x in res[True]}:
        print("bench_threads: the plant's observations differ with the kernels' threads", file=sys.stderr)
        return 1
    w0, w1 = max(x[0] for x in res[False]), max(x[0] for x in res[True])
    c0, c1 = sum(x[1] for x in res[False]), sum(x[1] for x in res[True])
    print(f"speed-up (wall): {w0 / w1:.2f}x; CPU seconds: {c0 / c1:.2f}x fewer; observations identical")
    return 0


if __name__ == "__main__":
    sys.exit(main())
