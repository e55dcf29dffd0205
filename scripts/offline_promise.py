"""What offline agents do on the plant, and what their world model promised them.

For each trained policy folder (e.g. the ``cql --model`` COMBO runs of ``scripts/ablate_cql.py``): its
gain over the recipe on the development seeds (default 201-210; the held-out seeds 101-120 are refused),
paired by seed with a 95 % t-interval; the gain a world model predicts for it on the same seeds
(``policies.hybrid.imagined_gain``: open-loop rollouts from the simulator's first hours under the recipe,
the policy's actions against zero deviations); and where in the batch it moves each input (its mean action
per phase on the plant, 1 = +10 % of the recipe). A predicted gain the plant does not give is the model's
error the agent learned to exploit.

Writes ``results/combo-promise-v1``: ``results.json`` and ``README.md`` (written here).

    python scripts/offline_promise.py --policies NAME=FOLDER[,NAME=FOLDER...] [--model fno-pensim-v1]
                                      [--dev-seeds 201-210] [--out results/combo-promise-v1]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from pendata.cli import UsageError, parse_seeds
from pendata.env import ENV_ACTIONS
from pendata.store import atomic_folder
from policies.evaluate import recipe_run, run_policy
from policies.metrics import paired_interval

REPO = Path(__file__).resolve().parents[1]
HELD_OUT = set(range(101, 121))
sys.path.insert(0, str(REPO / "scripts"))
from data_response import PHASES_H  # noqa: E402  (the phases the data's moves are reported by)


class Recording:
    """A policy that keeps every action it takes (steps x batches x inputs)."""

    def __init__(self, policy) -> None:
        self.policy, self.actions = policy, []
        self.name, self.obs, self.model_steps = policy.name, policy.obs, 0

    def reset(self, env) -> None:
        self.policy.reset(env)
        self.actions = []

    def act(self, obs, env):
        a = self.policy.act(obs, env)
        self.actions.append(np.array(a, dtype=float))
        return a


def assess(name: str, folder: str, model, seeds: list[int], recipe: dict) -> dict:
    from policies import load_pretrained
    from policies.hybrid import imagined_gain

    pol = load_pretrained(folder)
    rec = Recording(pol)
    ev = run_policy(rec, seeds, obs=pol.obs)
    y, y0 = (np.array([b["yield_kg"] for b in r["per_batch"]]) for r in (ev, recipe))
    d = y - y0
    m, lo, hi = paired_interval(y, y0)
    acts = np.stack(rec.actions)                                # (steps, B, 6)
    t_h = ev["traces"][0]["t_h"][:acts.shape[0]]               # the time of each action's step
    phases = []
    for a, b in PHASES_H:
        sel = (t_h >= a) & (t_h < b)
        phases.append(acts[sel].mean((0, 1)).tolist())
    try:
        promise = imagined_gain(pol, model, seeds)
    except ValueError:                 # it reads channels the model does not predict (the plant's measurements)
        promise = {"gain_kg": None, "from_h": None}
    return {"name": name, "folder": str(folder), "plant_gain_kg": float(m), "plant_lo_kg": float(lo),
            "plant_hi_kg": float(hi), "wins": int((d > 0).sum()), "n": int(d.size), "per_seed_gain_kg": d.tolist(),
            "imagined_gain_kg": promise["gain_kg"], "imagined_from_h": promise["from_h"],
            "mean_action_by_phase": phases}


def readme(res: dict, command: str) -> str:
    lines = ["# What the offline agents do, and what their world model promised (written by "
             "`scripts/offline_promise.py`)", "",
             f"Development seeds {res['seeds'][0]}-{res['seeds'][-1]} ({len(res['seeds'])} batches; the held-out "
             f"seeds 101-120 are not used). World model: `{res['model']}`. Plant gain: the policy's yield minus the "
             "recipe's, paired by seed (mean, 95 % t-interval, seeds better). Promised: the gain the world model "
             "predicts for the policy" + (f" from {min(f):g} h" if (f := [p["imagined_from_h"] for p in res["policies"]
                                                                     if p["imagined_from_h"] is not None]) else "")
             + " to the batch's end (`policies.hybrid.imagined_gain`"
             + ("; – where the policy reads channels the model does not predict, e.g. the plant's measurements "
                "under `--obs online`" if any(p["imagined_gain_kg"] is None for p in res["policies"]) else "")
             + ").", "",
             "| policy | plant gain kg | 95 % interval | better on | promised gain kg |", "|---|---:|---|---:|---:|"]
    for p in res["policies"]:
        lines.append(f"| {p['name']} | {p['plant_gain_kg']:+.1f} | [{p['plant_lo_kg']:+.1f}, {p['plant_hi_kg']:+.1f}] "
                     f"| {p['wins']}/{p['n']} | "
                     + ("–" if p["imagined_gain_kg"] is None else f"{p['imagined_gain_kg']:+.1f}") + " |")
    lines += ["", "Mean action on the plant per phase of the batch (1 = +10 % of the recipe):", "",
              "| policy | phase h | " + " | ".join(ENV_ACTIONS) + " |", "|---|---|" + "---:|" * len(ENV_ACTIONS)]
    for p in res["policies"]:
        for (a, b), row in zip(PHASES_H, p["mean_action_by_phase"]):
            lines.append(f"| {p['name']} | {a:g}-{b:g} | " + " | ".join(f"{x:+.2f}" for x in row) + " |")
    lines += ["", f"Command: `{command}`", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", required=True, help="NAME=FOLDER pairs, comma-separated")
    ap.add_argument("--model", default="fno-pensim-v1", help="the world model whose promise is read")
    ap.add_argument("--dev-seeds", default="201-210", help="development seeds (not 101-120)")
    ap.add_argument("--out", default=str(REPO / "results" / "combo-promise-v1"))
    args = ap.parse_args(argv)
    try:
        seeds = parse_seeds(args.dev_seeds)
    except (ValueError, UsageError) as exc:
        ap.error(str(exc))
    if HELD_OUT & set(seeds):
        ap.error("--dev-seeds must not include the held-out seeds 101-120")
    pairs = [p.partition("=") for p in args.policies.split(",") if p]
    if not pairs or any(not eq or not n or not f for n, eq, f in pairs):
        ap.error("--policies: expected NAME=FOLDER pairs")
    missing = [f for _, _, f in pairs if not (Path(f) / "config.json").is_file()]
    if missing:
        ap.error(f"--policies: not a policy folder: {', '.join(missing)}")
    from operators import load_pretrained
    from operators.base import ModelError

    try:
        model = load_pretrained(args.model)
    except ModelError as exc:
        ap.error(f"--model {exc}")
    recipe = recipe_run(seeds)
    res = {"seeds": seeds, "model": args.model,
           "policies": [assess(n, f, model, seeds, recipe) for n, _, f in pairs]}
    command = "python scripts/offline_promise.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(res, indent=1))
        (tmp / "README.md").write_text(readme(res, command.strip()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
