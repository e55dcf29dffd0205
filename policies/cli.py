"""The ``policies`` command line: evaluate control policies by one protocol."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Sequence

from pendata import __version__
from pendata.cli import UsageError, _Parser, parse_seeds, run_cli

from pendata.cli import EXIT_OK
POLICIES = ("recipe", "mpc")


def _cmd_evaluate(args) -> int:
    from pendata.env import OBS_SETS

    from .baselines import MPCConfig, MPCPolicy, RecipePolicy
    from .evaluate import figure, run_policy, table

    seeds = parse_seeds(args.seeds)
    names = args.policy.split(",")
    bad = [n for n in names if n not in POLICIES]
    if bad:
        raise UsageError(f"--policy {bad[0]!r}: choose from {', '.join(POLICIES)} (trained agents come with "
                         "the agents issue)")
    if args.obs not in OBS_SETS:
        raise UsageError(f"--obs {args.obs!r}: choose from {', '.join(OBS_SETS)}")
    inputs = tuple(args.mpc_inputs.split(","))
    targets = {}
    for item in args.track.split(","):
        name, _, value = item.partition("=")
        try:
            targets[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"--track {args.track!r}: expected channel=target pairs like X=25,P=30") from None
        if name.strip() not in ("X", "P", "S", "V"):
            raise UsageError(f"--track {name!r}: trackable channels are X, P, S, V")
    if "recipe" not in names:
        names = ["recipe"] + names            # the reference every figure and table compares against
    results = []
    for name in names:
        try:
            policy = RecipePolicy() if name == "recipe" else MPCPolicy(MPCConfig(inputs=inputs))
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        results.append(run_policy(policy, seeds, obs=args.obs, targets=targets))
    print(table(results))
    base = results[0]["summary"]["yield_kg"]["mean"]
    for r in results[1:]:
        y = r["summary"]["yield_kg"]["mean"]
        print(f"{r['policy']}: mean yield {y:.1f} kg, {y - base:+.1f} kg ({(y / base - 1) * 100:+.2f} %) vs recipe, "
              f"{r['seconds_per_batch']:.1f} s and {r['model_steps_per_batch']:,.0f} model steps per batch")
    if args.json:
        from pendata.store import atomic_path

        with atomic_path(args.json) as tmp:
            tmp.write_text(json.dumps([{k: v for k, v in r.items() if k != "traces"} for r in results], indent=2))
    fig = Path(args.figure) if args.figure else (Path(args.json).with_suffix(".png") if args.json else None)
    if fig:
        figure(fig, results)
        print(f"figure: {fig}")
    return EXIT_OK


def build_parser():
    p = _Parser(prog="policies", description="Control policies for the IndPenSim plant, judged by one protocol.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    e = sub.add_parser("evaluate", help="evaluate policies on held-out seeds",
                       description="Run policies on the same seeds through the same environment; print a table "
                                   "(mean and std over seeds of yield, final P and tracking metrics), write JSON and "
                                   "a figure of trajectories against the recipe's.")
    e.add_argument("--policy", required=True, help="recipe, mpc, or both comma-separated")
    e.add_argument("--seeds", required=True, help="seeds, e.g. 100-119")
    e.add_argument("--obs", default="online", help="observation set: online, estimated, oracle")
    e.add_argument("--mpc-inputs", default="Fs", help="inputs the MPC optimises, comma-separated (default Fs)")
    e.add_argument("--track", default="X=25,P=30",
                   help="tracked variables and their targets for MAE/MSE/ITAE/ITSE (default X=25,P=30)")
    e.add_argument("--json", help="write the results here (and the figure beside it)")
    e.add_argument("--figure", help="figure path (default: beside --json)")
    e.set_defaults(func=_cmd_evaluate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``policies``."""
    return run_cli("policies", build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
