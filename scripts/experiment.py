"""The control comparison on held-out seeds: recipe, perfect-model MPC and MPCs over the zoo's world models.

Runs every policy by one protocol (``policies.evaluate.run_policy``) on the
same seeds, and writes ``results/control-v1/``: ``results.json`` (per policy:
per-seed metrics and their summary), ``README.md`` (the table, written here)
and ``trajectories.png``. The learned-model MPCs see only observations: the
true states under ``oracle``, UKF estimates of X, P, S, PAA, NH3 and viscosity
under ``estimated``. A fixed +10 % sugar feed is the sanity reference a
planner must beat to have learned more than "feed more".

    python scripts/experiment.py [--seeds 101-110] [--models fno-pensim-v1,mlp-pensim-v1,lstm-pensim-v1]
                                 [--obs oracle,estimated] [--plan-minutes 12,24] [--td3-steps 46000]
                                 [--out results/control-v1]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from operators import load_pretrained
from pendata.cli import UsageError, parse_seeds
from pendata.store import atomic_folder
from policies.baselines import (
    KNOWLEDGE,
    ConstantPolicy,
    LearnedMPCPolicy,
    MPCConfig,
    MPCPolicy,
    RecipePolicy,
    plan_stride,
)
from policies.evaluate import figure, run_policy, versus
from policies.networks import load_policy
from policies.train import AgentConfig, train_agent

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="101-110")
    ap.add_argument("--models", default="fno-pensim-v1,mlp-pensim-v1,lstm-pensim-v1",
                    help="zoo world models the learned MPCs plan over (none: no learned MPC)")
    ap.add_argument("--mpc", default="perfect", help="what the mechanistic MPCs know of the batch, any of "
                    f"{', '.join(KNOWLEDGE)} (policies.baselines.MPCPolicy)")
    ap.add_argument("--draws", type=int, default=4, help="disturbance futures a floor MPC averages")
    ap.add_argument("--mpc-start-h", type=float, default=0.0,
                    help="also run the mechanistic MPCs that follow the recipe until this hour, as a learned MPC "
                         "waits for its history window (0: only from the start)")
    ap.add_argument("--obs", default="oracle,estimated", help="observation sets for the learned-model MPCs")
    ap.add_argument("--plan-minutes", default="12,24", help="intervals the learned-model MPCs plan at")
    ap.add_argument("--td3-steps", type=int, default=AgentConfig().steps,
                    help="train a TD3 agent on this many plant batch-steps and compare it too (0: none)")
    ap.add_argument("--out", default=str(REPO / "results" / "control-v1"))
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    try:
        seeds = parse_seeds(args.seeds)
    except UsageError as exc:
        ap.error(f"--seeds: {exc}")
    cfg = MPCConfig()
    knowledge = args.mpc.split(",")
    if not knowledge or any(k not in KNOWLEDGE for k in knowledge) or "perfect" not in knowledge:
        ap.error(f"--mpc: a list of {', '.join(KNOWLEDGE)} with perfect in it (got {args.mpc!r})")
    if args.draws < 1:
        ap.error(f"--draws must be a positive integer (got {args.draws})")
    if not 0.0 <= args.mpc_start_h < 230.0:
        ap.error(f"--mpc-start-h must be hours in [0, 230) (got {args.mpc_start_h:g})")
    runs = [(RecipePolicy(), "oracle"), (ConstantPolicy({"Fs": 1.0}), "oracle")]
    mpcs = [MPCPolicy(cfg, knowledge=k, draws=args.draws) for k in knowledge]
    if args.mpc_start_h:
        mpcs += [MPCPolicy(cfg, knowledge=k, draws=args.draws, start_h=args.mpc_start_h) for k in knowledge]
    runs += [(p, p.obs or "oracle") for p in mpcs]          # the estimated levels read the env's filter
    models = [] if args.models == "none" else args.models.split(",")
    for obs in args.obs.split(","):
        for m in models:
            for minutes in args.plan_minutes.split(","):
                try:
                    stride = plan_stride(float(minutes))
                except ValueError as exc:
                    ap.error(f"--plan-minutes {exc}")
                runs.append((LearnedMPCPolicy(load_pretrained(m), cfg, name=f"mpc:{m}", stride=stride), obs))
    stage = Path(tempfile.mkdtemp(prefix=".experiment-"))
    if args.td3_steps:
        t0 = time.perf_counter()
        train_agent(AgentConfig(steps=args.td3_steps), stage / "td3-agent", log=lambda s: print(s, file=sys.stderr))
        print(f"td3 trained ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
        runs.insert(3, (load_policy(stage / "td3-agent"), "online"))
    results = []
    for policy, obs in runs:
        t0 = time.perf_counter()
        r = run_policy(policy, seeds, obs=obs)
        results.append(r)
        r["plan_minutes"] = 12.0 * getattr(policy, "stride", 1)
        print(f"{r['policy']} ({obs}, {r['plan_minutes']:g} min): {r['summary']['yield_kg']['mean']:.1f} kg "
              f"({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr, flush=True)
    rows = ["| policy | observations | plans at | yield kg | gain vs recipe kg | better on | final P g/L | X MAE g/L | "
            "P MAE g/L | P ITAE g·h/L | s/batch | model batch-steps/batch |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    records = []
    for r in results:
        s, v = r["summary"], versus(r, results[0])
        gain = "– | –" if r is results[0] else (f"{v['gain_kg']:+.1f} ± {v['gain_std_kg']:.1f} ({v['gain_pct']:+.2f} %) "
                                            f"| {v['wins']}/{v['n']}")
        learned = r["policy"].startswith("mpc:")
        rows.append(f"| {r['policy']} | {r['obs'] if learned or r['policy'] == 'td3-agent' else '-'} "
                    f"| {format(r['plan_minutes'], 'g') + ' min' if learned else '-'} "
                    f"| {s['yield_kg']['mean']:.1f} ± {s['yield_kg']['std']:.1f} "
                    f"| {gain} "
                    f"| {s['final_P_g_L']['mean']:.2f} | {s['X_MAE']['mean']:.2f} | {s['P_MAE']['mean']:.2f} "
                    f"| {s['P_ITAE']['mean']:.0f} | {r['seconds_per_batch']:.1f} | {r['model_steps_per_batch']:,.0f} |")
        records.append({**{k: v2 for k, v2 in r.items() if k not in ("traces",)}, "versus_recipe": v})
    table = "\n".join(rows) + bounds_note(results)
    print(table)
    out = Path(args.out)
    with atomic_folder(out, replace=True) as tmp:
        if args.td3_steps:
            shutil.move(str(stage / "td3-agent"), tmp / "td3-agent")
        (tmp / "results.json").write_text(json.dumps(records, indent=2))
        figure(tmp / "trajectories.png", [r for r in results if r["policy"] in ("recipe", "mpc")
                                          or r["policy"].startswith("mpc:fno") and r["obs"] == "oracle"])
        (tmp / "README.md").write_text(
            "# Control comparison (written by `scripts/experiment.py`)\n\n"
            f"Seeds {seeds[0]}–{seeds[-1]} ({len(seeds)} held-out batches, disjoint from the default dataset's seeds "
            "1–100), the environment's default deviation actions (±10 % of the recipe). Mean ± std over seeds; the "
            "gain is paired by seed. MPC settings: " + json.dumps(cfg.__dict__) + ". Targets: X 25 g/L, P 30 g/L; "
            "MAE and ITAE as the method paper defines them (t in hours).\n\n"
            "- `mpc`: CEM over clones of the plant itself (perfect model, the paper's gold-standard reference; "
            "it knows the batch's future disturbances).\n"
            + ("- `mpc-floor`: the same planner over clones that know the batch's parameters and its "
               f"disturbances so far, each candidate scored by its mean yield over {args.draws} fresh futures of "
               "IndPenSim's disturbance process: the most a model of the batch's past can know.\n"
               if "floor" in knowledge else "")
            + (f"- `...-from-{args.mpc_start_h:g}h`: the same MPC following the recipe until "
               f"{args.mpc_start_h:g} h, as a learned MPC waits for its history window.\n" if args.mpc_start_h else "")
            + ("- `mpc-nominal`: the same planner over IndPenSim's equations at the population's mean "
               "parameters without disturbances, from the plant's exact current state: a right-structure model "
               "that does not know the batch.\n" if "nominal" in knowledge else "")
            + ("- `mpc-estimated`: the same planner over IndPenSim's equations from the state and the four "
               "seeded parameters (mu_p, mu_x,max, kLa, PAA_c) as the environment's UKF estimates them from the "
               "plant's measurements (online DO2 and off-gas, the assays of X, P, PAA, NH3 and viscosity as they "
               "are reported), the other parameters nominal, no disturbances: it reads no hidden state, as an "
               "industrial NMPC with a state and parameter estimator would.\n"
               if "estimated" in knowledge else "")
            + ("- `mpc-estimated-state`: the same from the UKF's state alone, every parameter at the population's "
               "mean (no hidden state read either).\n" if "estimated-state" in knowledge else "")
            +
            "- `mpc:<model>`: the same planner scoring candidates by open-loop rollouts of a zoo world model "
            "from the observed history (a model that reads the PAA feed is fed by the plant's PAA loop run on its "
            "own PAA, `operators.surrogate.PaaLoop`); `oracle` observations hold the true states, `estimated` holds the UKF's "
            "estimates of the unmeasured ones. At 24 min the model steps over two plant intervals (history every "
            "second row, inputs averaged over each pair): the zoo models were trained at 12 and 24 min.\n"
            "- `Fs+10%`: the sugar feed 10 % above the recipe for the whole batch.\n"
            + (f"- `td3-agent`: TD3 trained here on {args.td3_steps:,} plant batch-steps of fresh seeds, online "
               "observations ([card](td3-agent/README.md)), the paper's pure-RL baseline.\n" if args.td3_steps else "")
            + "\n" + table + "\n\n"
            f"Command: `python scripts/experiment.py --seeds {args.seeds} --models {args.models} --obs {args.obs} --plan-minutes {args.plan_minutes} --td3-steps {args.td3_steps}"
            + (f" --mpc {args.mpc}" + (f" --draws {args.draws}" if "floor" in knowledge else "")
               if args.mpc != "perfect" else "")
            + (f" --mpc-start-h {args.mpc_start_h:g}" if args.mpc_start_h else "")
            + (f" --out {_shown(out)}" if out.resolve() != (REPO / "results" / "control-v1").resolve() else "") + "`; "
            f"torch {torch.__version__}, {torch.get_num_threads()} threads.\n")
    shutil.rmtree(stage, ignore_errors=True)
    print(f"wrote {out}")
    return 0


def _shown(path: Path) -> str:
    """A path as a command line in a README shows it: relative to the repository where it lies inside it."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def bounds_note(results: list[dict]) -> str:
    """What each knowledge level of the mechanistic MPC gains against the perfect model's (empty without them)."""
    by = {r["policy"]: versus(r, results[0]) for r in results[1:]}
    others = [n for n in by if n.startswith("mpc-")]
    if "mpc" not in by or not others:
        return ""
    perfect = by["mpc"]["gain_kg"]
    lines = [f"\n\nThe perfect-model MPC gains {perfect:+.1f} kg; 75 % of it is {0.75 * perfect:+.1f} kg."]
    for name in others:
        g = by[name]["gain_kg"]
        lines.append(f"`{name}` gains {g:+.1f} kg ({g / perfect * 100:.0f} % of the perfect model's, better than the "
                     f"recipe on {by[name]['wins']}/{by[name]['n']}).")
    return " ".join(lines)


if __name__ == "__main__":
    sys.exit(main())
