"""Probe how far a world model's imagined batch is off the plant's because of the PAA loop.

The control env's plant runs IndPenSim's PAA loop (a PI controller on the
measured PAA, from 10 h on): it overrides the recipe's PAA feed. The world
models were trained on the feed the plant applied. ``SurrogateEnv`` (the
warm-up's environment) and the hybrid's imagined rollouts were given the
recipe's commanded feed (plus, in imagination, the loop's mean offset over the
history window, about zero at 8 h), so the model rolled out a batch fed more
PAA than the plant gives it. They now run the loop on the model's own PAA
(``operators.surrogate.PaaLoop``).

For each seed this prints the plant's recipe yield (the env's rewards summed),
the model's yield in ``SurrogateEnv`` under the recipe table, and the same with
the PAA feed replaced by the one the plant's loop applied in that batch; and
the mean applied and commanded PAA feeds after the window; and the model's
yield with IndPenSim's PAA loop run on the model's own PAA prediction (what
an imagined rollout could do instead).

    python scripts/probe_surrogate_paa.py [--model fno-pensim-v4] [--seeds 101-104]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from operators import load_pretrained
from operators.base import MODEL_INPUTS
from operators.surrogate import SurrogateEnv
from pendata.cli import UsageError, parse_seeds
from pendata.env import ENV_ACTIONS, PenSimVectorEnv
from pendata.parallel import set_threads
from pendata.sim.engine import RECORD, Engine
from pendata.sim.recipes import Recipe


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fno-pensim-v4", help="zoo name or checkpoint folder")
    ap.add_argument("--seeds", default="101-104")
    args = ap.parse_args()
    try:
        seeds = parse_seeds(args.seeds)
        model = load_pretrained(args.model)
    except (UsageError, ValueError) as exc:
        print(f"probe_surrogate_paa: {exc}", file=sys.stderr)
        return 2
    set_threads(1)
    n = len(seeds)
    env = PenSimVectorEnv(n)
    env.reset(seed=seeds)
    eng = Engine()                                  # the env's plant, stepped under the same recipe, for its records
    eng.reset(seeds)
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    plant, rows = np.zeros(n), []
    for k in range(eng.n_steps):
        _, reward, *_ = env.step(np.zeros((n, len(ENV_ACTIONS)), np.float32))
        plant += reward
        rows.append(eng.step(np.tile(tab[k], (n, 1))))
    applied = np.stack(rows, 1)[:, :, RECORD.index("Fpaa")]      # (n, steps): the feed over each step
    cols = [MODEL_INPUTS.index(c) for c in model.config.actions]
    jp = model.config.actions.index("Fpaa") if "Fpaa" in model.config.actions else None   # None: not an input
    imagined = {}
    for name in ("commanded", "applied", "loop"):
        sur = SurrogateEnv(model, paa_control=name == "loop")   # the loop: IndPenSim's, on the model's own PAA
        sur.reset(seeds)
        k0, total = sur.k, np.zeros(n)
        while sur.k < sur.n_steps:
            u = np.tile(sur.recipe[sur.k, cols], (n, 1)).astype(np.float32)
            if name == "applied" and jp is not None:
                u[:, jp] = applied[:, sur.k]
            _, y = sur.step(u)
            total += y
        imagined[name] = total
    cmd = tab[k0:, MODEL_INPUTS.index("Fpaa")].mean()
    print(f"{args.model}, recipe batches on the env plant; yield kg (imagined from {k0 * eng.dt_h:g} h)")
    print("| seed | plant | imagined, commanded PAA feed | imagined, the plant's applied feed | imagined, the loop on "
          "the model's PAA | applied / commanded feed |")
    print("|---:|---:|---:|---:|---:|---:|")
    for i, s in enumerate(seeds):
        print(f"| {s} | {plant[i]:.1f} | "
              + " | ".join(f"{imagined[k][i]:.1f} ({imagined[k][i] / plant[i] - 1:+.1%})"
                           for k in ("commanded", "applied", "loop"))
              + f" | {applied[i, k0:].mean() / cmd:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
