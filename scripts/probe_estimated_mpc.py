"""Where the measurement-only MPC loses against the floor: the filter's state, its parameters, or the disturbances.

The mechanistic MPC (``policies.baselines.MPCPolicy``) over clones that mix what
they know: the plant's exact state or the UKF's (``PlantView.estimated_plant``),
the population's mean parameters, the UKF's or the batch's true ones, and for
the disturbances none, the current one decaying as IndPenSim's filtered noise
does in the mean, or fresh futures averaged. Development seeds only (default
201-210): the held-out seeds 101-120 are refused, since the knowledge level
chosen here (``estimated-state``) is then run on them.

    python scripts/probe_estimated_mpc.py                       # every variant, about 35 min on two cores
    python scripts/probe_estimated_mpc.py --variants ukf-state+mean,ukf-state+ukf
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from pendata.cli import UsageError, parse_seeds
from pendata.sim.disturbances import DIST_POLE, NOMINAL_BASE, redraw_disturbances
from policies.baselines import MPCConfig, MPCPolicy, RecipePolicy
from policies.evaluate import run_policy, versus

HELD_OUT = set(range(101, 121))
FUTURES = 4
_STREAM = 0x4655


def _clone(env, copies: int, i: int, k: int, state: str, params: str, dist: str):
    """``copies`` (x FUTURES for dist="futures") clones of batch i's plant knowing what the variant says."""
    draws = FUTURES if dist == "futures" else 1
    truth = env.clone_plant(1, batch=i)
    y, ukf_base = env.filter_state(i)
    base = {"mean": NOMINAL_BASE, "ukf": ukf_base, "true": truth.BASE[0].copy()}[params]
    sim = env.clone_plant(copies * draws, batch=i)
    sim.make_estimated(y if state == "ukf" else truth.Y[0], base)
    j0 = max(k - 1, 0)
    if dist == "decaying":                 # IndPenSim's disturbances are one filtered noise: its mean future decays
        n = sim.DIST.shape[1] - j0
        sim.DIST[:, j0:] = truth.DIST[:, j0:j0 + 1] * (DIST_POLE ** np.arange(n))[None, :, None]
        sim.DIST[:, :j0] = truth.DIST[:, :j0]
    elif dist == "futures":                # fresh futures of the process from zero, the same for every candidate
        rng = np.random.default_rng([0, int(env.seeds[i]), k, _STREAM])
        fut = redraw_disturbances(np.zeros((draws,) + sim.DIST.shape[1:]), k - 1, rng)
        sim.DIST[:] = np.tile(fut, (copies, 1, 1))
    return sim


class ProbeMPC(MPCPolicy):
    """The mechanistic MPC over clones of one variant (state, parameters, disturbances)."""

    def __init__(self, state: str, params: str, dist: str = "none") -> None:
        super().__init__(MPCConfig(), knowledge="estimated")
        self.variant = (state, params, dist)
        self.draws = FUTURES if dist == "futures" else 1
        self.name = f"{state}-state+{params}" + ("" if dist == "none" else f"+{dist}")

    def _clone(self, env, copies: int, i: int, k: int):
        return _clone(env, copies, i, k, *self.variant)


VARIANTS = {
    "exact-state+mean": ("exact", "mean"), "exact-state+ukf": ("exact", "ukf"),
    "ukf-state+mean": ("ukf", "mean"), "ukf-state+ukf": ("ukf", "ukf"), "ukf-state+true": ("ukf", "true"),
    "ukf-state+true+decaying": ("ukf", "true", "decaying"), "ukf-state+mean+futures": ("ukf", "mean", "futures"),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="201-210", help="development seeds (not 101-120)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"any of {', '.join(VARIANTS)}")
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.seeds)
    except UsageError as exc:
        ap.error(f"--seeds: {exc}")
    if HELD_OUT & set(seeds):
        ap.error("--seeds: the held-out seeds 101-120 are not for probing (use development seeds, e.g. 201-210)")
    names = args.variants.split(",")
    bad = [n for n in names if n not in VARIANTS]
    if bad:
        ap.error(f"--variants: unknown {', '.join(bad)} (choose {', '.join(VARIANTS)})")
    recipe = run_policy(RecipePolicy(), seeds, obs="oracle")
    print(f"seeds {args.seeds}, recipe {recipe['summary']['yield_kg']['mean']:.1f} kg\n")
    print("| clones know | gain vs recipe kg | better on | s |\n|---|---:|---:|---:|")
    for name in names:
        t0 = time.perf_counter()
        v = versus(run_policy(ProbeMPC(*VARIANTS[name]), seeds, obs="estimated"), recipe)
        print(f"| {name} | {v['gain_kg']:+.1f} ± {v['gain_std_kg']:.1f} | {v['wins']}/{v['n']} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
