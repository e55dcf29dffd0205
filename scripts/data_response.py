"""What a dataset's logged batches say about how each input moves the yield, beside what the plant says.

Model-free offline RL (``cql``) learns an input's worth from the returns of the
batches that moved it. This script asks how well a dataset's batches pin that
down at batch level: within each strategy whose batches move the inputs by
design (operator, excite; a fault batch's inputs move with its fault, which
sets its outcome too), the batch's return (the sum of its transitions'
rewards, kg) regressed on its batch-mean actions (the env's encoding, 1 = +10 %
of the recipe), least squares with an intercept; each coefficient is the
yield change the data credits to an input held +10 % over a whole batch, with
its 95 % t-interval. Beside it, the plant's own answer: each input held at
+10 % for the whole batch against the recipe on the development seeds
(default 201-210; the held-out seeds 101-120 are refused), paired by seed.

And where in the batch the data moves the inputs: per phase, the share of a
dataset's transitions (without those the env's actions cannot make, as
``--drop-clipped`` trains on) with any input off the recipe, beside the
plant's gain from the sugar feed at +10 % up to the end of each phase only.

Writes ``results/data-response-v1``: ``results.json`` and ``README.md``
(written here).

    python scripts/data_response.py [--datasets pensim/indpensim,pensim/indpensim-large] [--root DIR]
                                    [--dev-seeds 201-210] [--out results/data-response-v1]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import pendata
from pendata.cli import UsageError, parse_seeds
from pendata.env import ENV_ACTIONS
from pendata.store import StoreError, atomic_folder
from policies.baselines import ConstantPolicy
from policies.evaluate import recipe_run, run_policy
from policies.metrics import paired_interval

REPO = Path(__file__).resolve().parents[1]
HELD_OUT = set(range(101, 121))
#: the strategies whose batches move the inputs by design (IndPenSim's operator batches, plant trials)
MOVING = ("operator", "excite")
#: phases of the batch (h): IndPenSim's operator batches hold their feeds from 95 h and step them from 120 h
PHASES_H = ((0.0, 50.0), (50.0, 95.0), (95.0, 150.0), (150.0, 230.0))


def batch_regression(tr) -> dict:
    """Per strategy of ``MOVING`` in the data: each input's coefficient (kg per +10 % over the batch)."""
    from scipy import stats

    strategy = np.asarray(tr.episode_info["strategy"])
    ret = np.array([tr.rewards[tr.episode_slice(i)].sum() for i in range(len(tr.episode_ids))])
    act = np.array([tr.actions[tr.episode_slice(i)].mean(0) if tr.episode_lengths[i] else np.zeros(len(ENV_ACTIONS))
                    for i in range(len(tr.episode_ids))])
    out = {}
    for s in sorted(set(strategy) & set(MOVING)):
        m = strategy == s
        if m.sum() <= len(ENV_ACTIONS) + 1:
            continue
        X = np.c_[np.ones(m.sum()), act[m]]
        coef, *_ = np.linalg.lstsq(X, ret[m], rcond=None)
        dof = int(m.sum() - X.shape[1])
        resid = ret[m] - X @ coef
        cov = (resid @ resid / dof) * np.linalg.pinv(X.T @ X)
        se = np.sqrt(np.diag(cov))
        h = stats.t.ppf(0.975, dof) * se
        out[s] = {"batches": int(m.sum()), "return_mean_kg": float(ret[m].mean()), "return_std_kg": float(ret[m].std()),
                  "action_std": {a: float(v) for a, v in zip(ENV_ACTIONS, act[m].std(0))},
                  "inputs": {a: {"kg": float(coef[j + 1]), "se": float(se[j + 1]), "lo": float(coef[j + 1] - h[j + 1]),
                                 "hi": float(coef[j + 1] + h[j + 1])} for j, a in enumerate(ENV_ACTIONS)}}
    return out


def plant_effects(seeds: list[int], base: list[float]) -> dict:
    """Each input at +10 % for the whole batch against the recipe's yields ``base`` on ``seeds``: paired mean and
    95 % interval."""
    out = {}
    for a in ENV_ACTIONS:
        y = [b["yield_kg"] for b in run_policy(ConstantPolicy({a: 1.0}), seeds, obs="online")["per_batch"]]
        m, lo, hi = paired_interval(y, base)
        out[a] = {"kg": m, "lo": lo, "hi": hi}
    return out


def moved_by_phase(tr) -> list[float]:
    """Per phase of ``PHASES_H``: the share of the transitions the env's actions can make with an input moved."""
    keep = ~tr.clipped_step
    t = tr.step[keep] * tr.dt_minutes / 60.0
    moved = np.abs(tr.actions[keep]).max(1) > 0
    return [float(moved[(t >= lo) & (t < hi)].mean()) for lo, hi in PHASES_H]


class SugarUntil(ConstantPolicy):
    """The sugar feed at +10 % until ``until_h``, the recipe after."""

    def __init__(self, until_h: float) -> None:
        super().__init__({"Fs": 1.0})
        self.until_h = float(until_h)

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        return super().act(obs, env) * np.float32(env.t_h < self.until_h - 1e-9)


def sugar_until(seeds: list[int], base: list[float]) -> list[dict]:
    """The sugar feed at +10 % from the start to the end of each phase (the recipe after), against the recipe's
    yields ``base``."""
    out = []
    for _, hi in PHASES_H:
        y = [b["yield_kg"] for b in run_policy(SugarUntil(hi), seeds, obs="online")["per_batch"]]
        m, lo_, hi_ = paired_interval(y, base)
        out.append({"until_h": hi, "kg": m, "lo": lo_, "hi": hi_})
    return out


def readme(res: dict, argv: list[str]) -> str:
    plant = res["plant"]
    lines = ["# What the datasets' batches say about each input (written by `scripts/data_response.py`)", "",
             "Each cell: the yield change (kg) a dataset's batches credit to one input held at +10 % of the recipe "
             "over a whole batch, with its 95 % interval: within one strategy, the batches' returns (sums of their "
             "transitions' rewards) regressed on their batch-mean actions (the env's encoding, train split), least "
             "squares with an intercept. Plant: the input at +10 % over the whole batch against the recipe on the "
             f"development seeds {res['dev_seeds'][0]}-{res['dev_seeds'][-1]}, paired by seed.", "",
             "| dataset | strategy | batches | return kg | " + " | ".join(ENV_ACTIONS) + " |",
             "|---|---|---:|---:|" + "---|" * len(ENV_ACTIONS),
             "| plant (+10 %) | – | – | – | " + " | ".join(
                 f"{plant[a]['kg']:+.1f} [{plant[a]['lo']:+.1f}, {plant[a]['hi']:+.1f}]" for a in ENV_ACTIONS) + " |"]
    reading = []
    for d in res["datasets"]:
        for s, r in d["strategies"].items():
            cells = []
            for a in ENV_ACTIONS:
                c = r["inputs"][a]
                cells.append(f"{c['kg']:+.0f} [{c['lo']:+.0f}, {c['hi']:+.0f}]")
            lines.append(f"| `{d['id']}` | {s} | {r['batches']} | {r['return_mean_kg']:.0f} ± {r['return_std_kg']:.0f} | "
                         + " | ".join(cells) + " |")
            fs = r["inputs"]["Fs"]
            told = fs["lo"] > 0 or fs["hi"] < 0
            reading.append(f"- `{d['id']}`, {s} batches ({r['batches']}): the sugar feed's credit "
                           f"{fs['kg']:+.0f} kg per +10 %, interval {fs['hi'] - fs['lo']:.0f} kg wide; "
                           + ("its sign is told" + (" and agrees with the plant's" if np.sign(fs['kg']) ==
                                                    np.sign(plant['Fs']['kg']) else " and is the plant's opposite")
                              if told else "its sign is not told")
                           + f" (the plant's: {plant['Fs']['kg']:+.1f} kg; the credit {fs['kg'] / plant['Fs']['kg']:.1f} times it).")
    lines += ["", "## Where the data moves the inputs, and where the plant pays", "",
              "Share of each dataset's transitions (train split, without those the env's actions cannot make) with "
              "an input off the recipe, by phase of the batch; last row: the plant's gain from the sugar feed at "
              "+10 % from the start to the end of the phase (the recipe after), paired by seed.", "",
              "| | " + " | ".join(f"{lo:g}-{hi:g} h" for lo, hi in PHASES_H) + " |",
              "|---|" + "---:|" * len(PHASES_H)]
    for d in res["datasets"]:
        lines.append(f"| `{d['id']}` | " + " | ".join(f"{100 * v:.1f} %" for v in d["moved_by_phase"]) + " |")
    lines.append("| plant: Fs +10 % to the phase's end, kg | " + " | ".join(
        f"{c['kg']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}]" for c in res["sugar_until"]) + " |")
    lines += ["", "## Reading", "", *reading, "",
              "A coefficient is what a model-free learner could read from the batches' outcomes alone; a learner "
              "that models the steps (a world model) reads the inputs' effect on the states within each batch "
              "instead, where the batch-to-batch spread does not enter.", "",
              f"Command: `python scripts/data_response.py {' '.join(argv)}`."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--datasets", default="pensim/indpensim", help="comma-separated dataset ids or folders")
    ap.add_argument("--root", help="dataset root (default $PENDATA_HOME, else ./datasets)")
    ap.add_argument("--dev-seeds", default="201-210", help="seeds the plant's effects are measured on")
    ap.add_argument("--out", default=str(REPO / "results" / "data-response-v1"))
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.dev_seeds)
        if HELD_OUT & set(seeds):
            raise UsageError("--dev-seeds: the held-out seeds 101-120 are for final evaluations only")
        datasets = []
        for ds in [d.strip() for d in args.datasets.split(",") if d.strip()]:
            tr = pendata.transitions(ds, split="train", root=Path(args.root) if args.root else None)
            datasets.append({"id": tr.source["id"], "fingerprint": tr.source["fingerprint"],
                             "strategies": batch_regression(tr), "moved_by_phase": moved_by_phase(tr)})
    except (UsageError, StoreError, ValueError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    base = [b["yield_kg"] for b in recipe_run(seeds)["per_batch"]]
    res = {"dev_seeds": seeds, "plant": plant_effects(seeds, base), "sugar_until": sugar_until(seeds, base),
           "datasets": datasets}
    out = Path(args.out)
    with atomic_folder(out, replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(res, indent=1))
        (tmp / "README.md").write_text(readme(res, argv))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
