"""The ``policies`` command line: evaluate control policies by one protocol."""
from __future__ import annotations

import contextlib
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from pendata import __version__
from pendata.cli import (
    EXIT_OK,
    Parser,
    UsageError,
    add_config_arguments,
    check_output,
    config_values,
    parse_seeds,
    run_cli,
)

POLICIES = ("recipe", "mpc", "mpc-floor", "mpc-nominal", "mpc-estimated", "mpc-estimated-state", "mpc:MODEL",
            "NAME (a zoo policy)", "PATH (a trained agent's checkpoint folder)")


def _make_policy(name: str, cfg, obs: str, stride: int = 1):
    """A policy by its name: recipe, mpc (perfect model), mpc-KNOWLEDGE (the mechanistic MPC knowing less of the
    batch, ``baselines.KNOWLEDGE``) or mpc:MODEL (a zoo world model or checkpoint folder)."""
    from pendata.env import OBS_SETS

    from .baselines import KNOWLEDGE, LearnedMPCPolicy, MPCPolicy, RecipePolicy

    if name == "recipe":
        return RecipePolicy()
    if name == "mpc":
        return MPCPolicy(cfg)
    if name.startswith("mpc-") and name[4:] in KNOWLEDGE[1:]:
        return MPCPolicy(cfg, knowledge=name[4:])
    if name.startswith("mpc:") and len(name) > 4:
        from operators import load_pretrained
        from operators.base import ModelError

        try:
            model = load_pretrained(name[4:])
        except ModelError as exc:
            raise UsageError(f"--policy {name!r}: {exc}") from None
        policy = LearnedMPCPolicy(model, cfg, name=name, stride=stride)
        policy.check_observations(OBS_SETS[obs])
        return policy
    from operators.zoo import POLICY, WORLD_MODEL, published

    if name in published(WORLD_MODEL):
        raise UsageError(f"--policy {name!r} is a world-model, not a policy (plan over it with mpc:{name})")
    if Path(name).is_dir() or name in published(POLICY):
        from . import load_pretrained

        return load_pretrained(name)
    raise UsageError(f"--policy {name!r}: choose from {', '.join(POLICIES)}"
                     + (f"; zoo policies: {', '.join(published(POLICY))}" if published(POLICY) else ""))


def _cmd_evaluate(args) -> int:
    from pendata.env import OBS_SETS

    from .baselines import MPCConfig, plan_stride
    from .evaluate import figure, run_policy, table, versus

    seeds = parse_seeds(args.seeds)
    names = args.policy.split(",")
    fig = Path(args.figure) if args.figure else (Path(args.json).with_suffix(".png") if args.json else None)
    for flag, path in (("--json", args.json), ("--figure", fig)):
        if path:
            check_output(path, flag)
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
        if not math.isfinite(targets[name.strip()]):
            raise UsageError(f"--track {item!r}: the target must be a finite number")
        if name.strip() not in ("X", "P", "S", "V"):
            raise UsageError(f"--track {name!r}: trackable channels are X, P, S, V")
    if "recipe" not in names:
        names = ["recipe"] + names            # the reference every figure and table compares against
    try:
        cfg = MPCConfig(inputs=inputs)
        try:
            stride = plan_stride(args.mpc_minutes)
        except ValueError as exc:
            raise UsageError(f"--mpc-minutes {exc}") from None
        policies = [_make_policy(name, cfg, args.obs, stride) for name in names]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    results = [run_policy(policy, seeds, obs=policy.obs or args.obs, targets=targets)
               for policy in policies]          # an agent reads the observation set it was trained on
    print(table(results))
    for r in results[1:]:
        v = versus(r, results[0])
        print(f"{r['policy']}: mean yield {r['summary']['yield_kg']['mean']:.1f} kg, {v['gain_kg']:+.1f} +- "
              f"{v['gain_std_kg']:.1f} kg ({v['gain_pct']:+.2f} %) vs recipe, better on {v['wins']}/{v['n']} seeds, "
              f"{r['seconds_per_batch']:.1f} s and {r['model_steps_per_batch']:,.0f} model steps per batch")
    from pendata.store import atomic_path

    with contextlib.ExitStack() as stack:       # the JSON and its figure appear together, or neither does
        if args.json:
            tmp = stack.enter_context(atomic_path(args.json))
            tmp.write_text(json.dumps([{k: v for k, v in r.items() if k != "traces"} for r in results], indent=2))
        if fig:
            figure(stack.enter_context(atomic_path(fig)), results)
    if fig:
        print(f"figure: {fig}")
    return EXIT_OK


def _train_config(args):
    """The AgentConfig of the command line; with --resume, the saved run's, the step budget from the line."""
    from dataclasses import asdict, replace

    from .registry import AGENTS
    from .td3 import TD3Config
    from .train import RESUMABLE, AgentConfig, resumed_config

    spec = AGENTS[args.algo]
    run = config_values(args, args.sections[None])
    if getattr(args, "online_batches", None) is not None:
        from pendata.schema import batch_steps

        if args.online_batches < 1:
            raise UsageError(f"--online-batches {args.online_batches}: must be at least 1")
        run["steps"] = args.online_batches * batch_steps(0.2)          # batch-steps at the plant's 12 min
    try:
        extra = {}
        if spec.config_field != "td3":
            extra[spec.config_field] = spec.config(**config_values(args, args.sections[spec.config_field]))
        cfg = AgentConfig(algo=args.algo, **run, td3=TD3Config(**config_values(args, args.sections["td3"])),
                          **extra)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if not args.resume:
        return cfg
    saved = resumed_config(args.out or f"{args.algo}-agent")
    if saved.algo != args.algo:
        raise UsageError(f"--resume: the run being resumed trains {saved.algo}, not {args.algo}")
    default, given, old = (asdict(c) for c in (AgentConfig(algo=args.algo, **{k: v for k, v in spec.defaults.items()}),
                                               cfg, saved))
    for section, keys in args.sections.items():
        for key in keys:
            d, g, o = ((x[section] if section else x)[key] for x in (default, given, old))
            if key not in RESUMABLE and g != d and g != o:
                raise UsageError(f"--{key.replace('_', '-')} {g}: the run being resumed has {o} (only "
                                 f"{', '.join('--' + k.replace('_', '-') for k in RESUMABLE)} may change)")
    return replace(saved, steps=cfg.steps, eval_seeds=cfg.eval_seeds, threads=cfg.threads)


def _cmd_train(args) -> int:
    from pendata.env import OBS_SETS

    from .train import train_agent

    if args.obs not in OBS_SETS:
        raise UsageError(f"--obs {args.obs!r}: choose from {', '.join(OBS_SETS)}")
    cfg = _train_config(args)
    out = Path(args.out or f"{args.algo}-agent")     # train_agent checks it before training
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    folder, rec = train_agent(cfg, out, log=log, progress=not args.quiet and sys.stderr.isatty(), resume=args.resume)
    v = rec["versus_recipe"]
    print(f"{folder}: {args.algo}, {rec['plant_steps']:,} plant steps, {rec['updates']:,} updates in "
          f"{rec['train_seconds']:.0f} s; seeds {','.join(map(str, cfg.eval_seeds))}: {rec['eval_yield_kg']:.1f} kg, "
          f"{v['gain_kg']:+.1f} kg ({v['gain_pct']:+.2f} %) vs recipe")
    return EXIT_OK


def build_parser():
    p = Parser(prog="policies", description="Control policies for the IndPenSim plant, judged by one protocol.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    e = sub.add_parser("evaluate", help="evaluate policies on held-out seeds",
                       description="Run policies on the same seeds through the same environment; print a table "
                                   "(mean and std over seeds of yield, final P and tracking metrics), write JSON and "
                                   "a figure of trajectories against the recipe's.")
    e.add_argument("--policy", required=True,
                   help="comma-separated: recipe, mpc (perfect-model MPC), mpc-floor, mpc-nominal, mpc-estimated, "
                        "mpc-estimated-state (the MPC over IndPenSim's equations knowing less of the batch; the "
                        "estimated ones plan on the UKF's estimates from the measurements alone), "
                        "mpc:MODEL (MPC over a world model: a zoo "
                        "name such as fno-pensim-v1 or a checkpoint folder; needs --obs estimated or oracle), NAME (a zoo policy) or PATH (a "
                        "trained agent's checkpoint folder from `policies train`; it reads its own observation set)")
    e.add_argument("--seeds", required=True, help="seeds, e.g. 100-119")
    e.add_argument("--obs", default="online", help="observation set: online, estimated, oracle")
    e.add_argument("--mpc-inputs", default="Fs", help="inputs the MPC optimises, comma-separated (default Fs)")
    e.add_argument("--mpc-minutes", type=float, default=12.0,
                   help="interval the mpc:MODEL planner steps its world model by, a multiple of 12 (default 12)")
    e.add_argument("--track", default="X=25,P=30",
                   help="tracked variables and their targets for MAE/MSE/ITAE/ITSE (default X=25,P=30)")
    e.add_argument("--json", help="write the results here (and the figure beside it)")
    e.add_argument("--figure", help="figure path (default: beside --json)")
    e.set_defaults(func=_cmd_evaluate)
    from .registry import AGENTS
    from .td3 import TD3Config
    from .train import AgentConfig

    t = sub.add_parser("train", help="train an agent",
                       description="Train an agent on pendata's vector environment (whole batches, fresh seeds per "
                                   "episode), evaluate it against the recipe, and write a checkpoint folder "
                                   "(config.json, model.safetensors, README.md card, the training state) that "
                                   "`policies evaluate --policy PATH` reads and `--resume` continues.")
    algos = t.add_subparsers(dest="algo", required=True, parser_class=Parser, metavar="ALGO",
                             help=", ".join(AGENTS))
    for name, spec in AGENTS.items():
        a = algos.add_parser(name, help=spec.summary, description=f"Train {spec.summary}.")
        sections = {None: add_config_arguments(a, AgentConfig, exclude=("algo",), defaults=spec.defaults),
                    "td3": add_config_arguments(a, TD3Config)}
        if spec.config_field != "td3":
            sections[spec.config_field] = add_config_arguments(a, spec.config)
        a.add_argument("--online-batches", type=int,
                       help="the online plant budget in batches (sets --steps to this many 230-h batches)")
        a.add_argument("--out", help=f"checkpoint folder (default: {name}-agent)")
        a.add_argument("--resume", action="store_true",
                       help="continue the run in --out (or the interrupted one beside it) to --steps, exactly as "
                            "one uninterrupted run would")
        a.add_argument("--quiet", action="store_true", help="no progress output")
        a.set_defaults(func=_cmd_train, sections=sections)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``policies``."""
    from .networks import PolicyError

    return run_cli("policies", build_parser(), argv, (PolicyError,))


if __name__ == "__main__":
    sys.exit(main())
