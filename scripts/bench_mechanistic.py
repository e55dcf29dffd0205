"""Benchmark IndPenSim's plant in torch (``operators.mechanistic.TorchPlant``) against the compiled engine.

The torch plant is the differentiable twin of ``pendata.sim.Engine`` (the same equations, loops and guards,
fixed ETDRK4 sub-steps); what it costs is the price of its gradient. For batches of 1, 64 and 256 plants at
120 h (seed 101's recipe state, no disturbances) this prints the batch-steps per second of: the engine's
``step`` (the baseline, measured in the same process), the torch plant without autograd, and an H = 10
rollout with the backward pass of its summed yield with respect to the inputs (the hybrid agent's
model-based actor loss), each with the ratio to the engine; and the same at 3 and 12 sub-steps.

    python scripts/bench_mechanistic.py [--batches 1,64,256] [--substeps 3,6,12] [--threads 1]
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from operators.mechanistic import SUBSTEPS, TorchPlant
from pendata.env import deviation_inputs
from pendata.sim.engine import Engine
from pendata.sim.recipes import Recipe

H = 10


def _median_rate(fn, work: int, repeats: int = 3) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return work / statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64,256")
    ap.add_argument("--substeps", default=f"3,{SUBSTEPS},12")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",")]
        subs = [int(s) for s in args.substeps.split(",")]
    except ValueError:
        ap.error("--batches and --substeps are comma-separated positive integers")
    if min(batches) < 1 or min(subs) < 1 or args.threads < 1:
        ap.error("--batches, --substeps and --threads must be positive")
    torch.set_num_threads(args.threads)
    eng = Engine(12.0)
    table = Recipe().table(eng.dt_h, eng.n_steps)
    eng.reset([101])
    k0 = 600
    for k in range(k0):
        eng.step(table[k][None])
    eng.make_nominal()
    print(f"IndPenSim plant at {k0 * eng.dt_h:g} h, H = {H} steps of 12 min, torch threads {args.threads}")
    for b in batches:
        src = eng.clone(b)
        u = np.repeat(table[k0:k0 + H][None], b, axis=0)

        def engine_steps(src=src, u=u, b=b):
            e = src.clone(b)
            for j in range(H):
                e.step(u[:, j])

        base = _median_rate(engine_steps, b * H)
        print(f"batch {b}: engine {base:,.0f} batch-steps/s (baseline)")
        ut = torch.tensor(u)
        for s in subs:
            plant = TorchPlant.from_engine(src, substeps=s)

            def forward(plant=plant, ut=ut):
                p = plant.clone()
                with torch.no_grad():
                    for j in range(H):
                        p.step(ut[:, j])

            def gradient(plant=plant, ut=ut, b=b):
                p = plant.clone()
                a = torch.zeros(b, H, 6, dtype=torch.float64, requires_grad=True)
                uu = deviation_inputs(ut, a)
                total = sum(p.step(uu[:, j]).sum() for j in range(H))
                total.backward()

            f, g = _median_rate(forward, b * H), _median_rate(gradient, b * H)
            print(f"  torch, {s} sub-steps: {f:,.0f} batch-steps/s without autograd ({f / base:.2g}x the engine), "
                  f"{g:,.0f} with the gradient ({g / base:.2g}x; rollout and backward pass cost {f / g:.2f}x the "
                  "rollout alone)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
