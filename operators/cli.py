"""The ``operators`` command line: train, benchmark and transfer world models."""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from pendata import __version__
from pendata.cli import EXIT_OK, Parser, check_output, run_cli

#: the dataset `pendata generate --batches 100` writes; an id without a version is its newest
DEFAULT_DATASET = "pensim/indpensim"
ROOT_HELP = "dataset root for ids (default $PENDATA_HOME, else ./datasets)"


def _root(args) -> Path | None:
    return Path(args.root) if args.root else None


def parse_hyper(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` (a number where it reads as one), as ``--hyper`` takes it."""
    key, eq, value = text.partition("=")
    if not eq or not key:
        raise ValueError(f"{text!r}: give KEY=VALUE, e.g. pad=even")
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, value


def _cmd_train(args) -> int:
    from .card import write_model_card
    from .data import load_for_model
    from .evaluate import benchmark
    from .train import TrainConfig, train, train_ensemble

    try:
        hyper = tuple(parse_hyper(h) for h in args.hyper)
    except ValueError as exc:
        raise ValueError(f"--hyper {exc}") from None
    cfg = TrainConfig(family=args.family, history_hours=args.history_hours, epochs=args.epochs, seed=args.seed,
                      rollout_steps=args.rollout_steps, input_noise=args.input_noise,
                      samples_per_epoch=args.samples_per_epoch, weight_decay=args.weight_decay, hyper=hyper,
                      threads=args.threads, response_pairs=args.response_pairs, pair_moves=args.pair_moves,
                      pair_weight=args.pair_weight, pair_yield_weight=args.pair_yield_weight,
                      pair_pulse=args.pair_pulse, pair_event_limit=args.pair_event_limit,
                      pair_time_bins=args.pair_time_bins, paa_feed=not args.no_paa_feed,
                      extra_states=tuple(c for c in args.extra_states.split(",") if c), lr=args.lr,
                      hold_steps=args.hold_steps, hold_event_limit=args.hold_event_limit, init=args.init,
                      pretrain_steps=args.pretrain_steps, onestep_windows=args.onestep_windows)
    out = Path(args.out or f"{args.family}-model")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out}: exists and is not an empty folder")
    check_output(out, "--out", folder=True)
    log = (lambda s: None) if args.quiet else (lambda s: print(s, file=sys.stderr))
    if args.members < 1:
        raise ValueError(f"--members must be at least 1 (got {args.members})")
    if args.bootstrap and args.members < 2:
        raise ValueError("--bootstrap needs --members 2 or more")
    if args.workers < 1:
        raise ValueError(f"--workers must be at least 1 (got {args.workers})")
    if args.members > 1:
        model, record = train_ensemble(args.dataset, cfg, args.members, args.bootstrap, root=_root(args), log=log,
                                       workers=args.workers)
    else:
        model, record = train(args.dataset, cfg, root=_root(args), log=log)
    test = load_for_model(args.dataset, "test", model.config, _root(args))
    metrics = benchmark(model, test, out.name, timing=False)
    from pendata.store import atomic_folder

    with atomic_folder(out) as tmp:               # an interrupted save leaves no half-written checkpoint
        model.save(tmp)
        write_model_card(tmp, model, record, metrics, name=out.name)
    print(f"checkpoint: {out.resolve()}")
    kind = args.family if args.members == 1 else f"ensemble of {args.members} {args.family}"
    print(f"{out}: {kind}, {model.n_params()} parameters, {record['epochs_run']} epochs in "
          f"{record['train_seconds']:.0f} s; test rollout nRMSE (full) X {metrics['rollout_nrmse']['full']['X']:.3f} "
          f"P {metrics['rollout_nrmse']['full']['P']:.3f} V {metrics['rollout_nrmse']['full']['V']:.3f}, "
          f"median yield error {metrics['yield_error_pct_median']:.1f} %")
    return EXIT_OK


def _table(records: list[dict]) -> str:
    lines = ["| model | params | 1-step nRMSE X/P/V | full rollout nRMSE X/P/V | yield err % (median) | "
             "steps/s b=1 | steps/s b=1024 | x PenSimPy |", "|---|---:|---|---|---:|---:|---:|---:|"]
    def num(r, key, fmt=",.0f"):
        return format(r[key], fmt) if r.get(key) is not None else "–"

    for r in records:
        o, f = r.get("one_step_nrmse"), r["rollout_nrmse"]["full"]
        one = f"{o['X']:.4f}/{o['P']:.4f}/{o['V']:.4f}" if o else "–"
        lines.append(f"| {r['model']} | {r['params']:,} | {one} | {f['X']:.3f}/{f['P']:.3f}/{f['V']:.3f} | "
                     f"{r['yield_error_pct_median']:.2f} | {num(r, 'steps_per_s_batch1')} | "
                     f"{num(r, 'steps_per_s_batch1024')} | {num(r, 'pensimpy_speedup')} |")
    return "\n".join(lines)


def _ensemble_table(r: dict) -> str:
    """An ensemble's members beside it, and the coverage of its spread by horizon."""
    e = r["ensemble"]
    lines = [f"{r['model']}: the ensemble beside its members (full-rollout nRMSE X/P/V, median yield error %)", "",
             "| model | full rollout nRMSE X/P/V | yield err % (median) |", "|---|---|---:|"]
    f = r["rollout_nrmse"]["full"]
    lines.append(f"| ensemble (mean) | {f['X']:.3f}/{f['P']:.3f}/{f['V']:.3f} | {r['yield_error_pct_median']:.2f} |")
    for k, m in enumerate(e["members"]):
        f = m["rollout_nrmse"]["full"]
        lines.append(f"| member {k} | {f['X']:.3f}/{f['P']:.3f}/{f['V']:.3f} | {m['yield_error_pct_median']:.2f} |")
    lines += ["", "coverage: fraction of true points inside the mean +- 2 spreads (calibrated; raw std in brackets)", "",
              "| horizon | X | P | V |", "|---|---:|---:|---:|"]
    for h, c in e["coverage"].items():
        raw = e["coverage_raw"][h]
        lines.append(f"| {h} | " + " | ".join(f"{c[x]:.2f} ({raw[x]:.2f})" for x in ("X", "P", "V")) + " |")
    return "\n".join(lines)


def _cmd_benchmark(args) -> int:
    from .base import STATES
    from .data import in_model_channels, load_trajectories
    from .evaluate import REFERENCE_NOTE, benchmark, references, simulator_steps_per_s
    from .zoo import load_pretrained

    if args.json:
        check_output(args.json, "--json")
    test = load_trajectories(args.dataset, "test", root=_root(args))
    names = args.models.split(",")
    models = [load_pretrained(m) for m in names]
    sim = None if args.no_timing else simulator_steps_per_s()
    records = [benchmark(model, in_model_channels(test, args.dataset, "test", model.config, _root(args)), m,
                         sim_steps_per_s=sim, timing=not args.no_timing) for model, m in zip(models, names)]
    refs = references(args.dataset, test, [c for c in records[0]["one_step_nrmse"] if c in STATES], root=_root(args),
                      known_h=models[0].config.history_hours)
    print(_table(records + refs))
    for r in records:
        if "ensemble" in r:
            print("\n" + _ensemble_table(r))
    if sim is not None:
        print(f"\nsimulator: {sim:,.0f} batch-steps/s (pendata, 100 batches, this machine)")
    if refs:
        print(REFERENCE_NOTE)
    _write_json(args.json, records + refs)
    return EXIT_OK


def _cmd_transfer(args) -> int:
    from .evaluate import transfer
    from .zoo import load_pretrained

    if args.json:
        check_output(args.json, "--json")
    model = load_pretrained(args.model)
    records = transfer(model, args.datasets.split(","), root=_root(args))
    for r in records:
        r["model"] = args.model
    print("| dataset | dt (min) | full nRMSE X/P/V | vs training rate X/P/V | yield err % (median) |")
    print("|---|---:|---|---|---:|")
    for r in records:
        f, q = r["rollout_nrmse"]["full"], r["ratio_to_training_rate"]
        print(f"| {r['dataset']} | {r['dt_h'] * 60:g} | {f['X']:.3f}/{f['P']:.3f}/{f['V']:.3f} | "
              f"{q['X']:.2f}/{q['P']:.2f}/{q['V']:.2f} | {r['yield_error_pct_median']:.2f} |")
    _write_json(args.json, records)
    return EXIT_OK


def _write_json(path, records) -> None:
    if path:
        from pendata.store import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(records, indent=2))


def build_parser() -> argparse.ArgumentParser:
    from .registry import FAMILIES
    from .train import TrainConfig

    p = Parser(prog="operators", description="World models of the IndPenSim plant: train, benchmark, transfer.")
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    t = sub.add_parser("train", help="train a world model on a dataset", description="Train a world model "
                       "(fno, mlp or lstm) on a dataset's train split, early-stopped on its validation split; "
                       "write a checkpoint folder with weights, config and a card whose test metrics the code writes.")
    t.add_argument("family", choices=list(FAMILIES), help="world-model family")
    t.add_argument("--dataset", default=DEFAULT_DATASET,
                   help="dataset id or folder; an id without -v<N> is its newest version (default: the newest "
                        f"{DEFAULT_DATASET}, what `pendata generate --batches 100` writes)")
    t.add_argument("--root", help=ROOT_HELP)
    t.add_argument("--history-hours", type=float, default=TrainConfig.history_hours,
                   help="length of the (state, action) history window the model reads (h)")
    t.add_argument("--epochs", type=int, default=TrainConfig.epochs, help="training epochs (early-stopped on validation)")
    t.add_argument("--samples-per-epoch", type=int, default=TrainConfig.samples_per_epoch,
                   help="training windows drawn per epoch")
    t.add_argument("--rollout-steps", type=int, default=TrainConfig.rollout_steps,
                   help="steps of the open-loop training loss (1: one-step)")
    t.add_argument("--input-noise", type=float, default=TrainConfig.input_noise,
                   help="history noise in training (channel stds)")
    t.add_argument("--weight-decay", type=float, default=TrainConfig.weight_decay, help="AdamW's decoupled weight decay")
    t.add_argument("--lr", type=float, default=TrainConfig.lr, help="AdamW's learning rate at the start of its "
                   "cosine schedule")
    t.add_argument("--pretrain-steps", type=int, default=TrainConfig.pretrain_steps, metavar="STEPS",
                   help="before the epochs, STEPS optimizer steps on one-step predictions (a thirtieth of a rollout "
                        "step's cost each): the jump an input's step gives the next state; 0: none")
    t.add_argument("--onestep-windows", type=int, default=TrainConfig.onestep_windows, metavar="N",
                   help="in every epoch step, also N one-step windows (their loss added with weight 1), meant to keep "
                        "the one-step answer through the rollout epochs; 0: none")
    t.add_argument("--init", default=TrainConfig.init, metavar="MODEL",
                   help="start from this checkpoint's weights (a folder or zoo name; of an ensemble, the member of "
                        "the same --seed) instead of fresh ones: the same family, hyper-parameters, channels and data")
    t.add_argument("--seed", type=int, default=TrainConfig.seed, help="seed of the initial weights and the sample order")
    t.add_argument("--hyper", action="append", default=[], metavar="KEY=VALUE",
                   help="a model hyper-parameter, repeatable (e.g. fno: width, modes, layers, pad=zero|even); "
                        "default: the family's own")
    t.add_argument("--threads", type=int, default=TrainConfig.threads, help="torch threads for training")
    t.add_argument("--extra-states", default="", metavar="CHANNELS",
                   help="dataset channels added to the model's state, comma-separated (e.g. CO2_d, the dissolved "
                        "CO2 the plant's inhibition switch reads); default none")
    t.add_argument("--response-pairs", type=int, default=TrainConfig.response_pairs, metavar="N",
                   help="also train on the plant's response: N base batches simulated on the dataset's plant, each "
                        "run again with one input moved (operators.pairs); 0: off")
    t.add_argument("--pair-moves", type=int, default=TrainConfig.pair_moves,
                   help="moved copies of each base batch (with --response-pairs)")
    t.add_argument("--pair-weight", type=float, default=TrainConfig.pair_weight,
                   help="the pairs' loss against the rollout loss (with --response-pairs)")
    t.add_argument("--pair-yield-weight", type=float, default=TrainConfig.pair_yield_weight,
                   help="within the pairs' loss, the difference in penicillin gained against the states' (weight 1)")
    t.add_argument("--pair-pulse", type=int, default=TrainConfig.pair_pulse, metavar="STEPS",
                   help="the pairs' moves last STEPS steps, their windows from the move on (with --response-pairs); "
                        "0: to the end of the batch")
    t.add_argument("--pair-event-limit", type=float, default=TrainConfig.pair_event_limit, metavar="SPREADS",
                   help="leave out the pairs whose plant difference passes SPREADS spreads: events, such as a "
                        "controller's switch the move shifted (operators.pairs.pair_events); 0: keep all")
    t.add_argument("--pair-time-bins", type=int, default=TrainConfig.pair_time_bins, metavar="N",
                   help="the pairs' loss units per N equal parts of the batch the move falls in, so an early "
                        "move's smaller response weighs as much as a late one's (with --response-pairs); 0: one "
                        "spread over all pairs")
    t.add_argument("--hold-steps", type=int, default=TrainConfig.hold_steps, metavar="STEPS",
                   help="also train on a second set of pairs whose moves are held to the end of the batch, over "
                        "STEPS-step rollouts from the switch: the sustained response (with --response-pairs); 0: off")
    t.add_argument("--hold-event-limit", type=float, default=TrainConfig.hold_event_limit, metavar="SPREADS",
                   help="as --pair-event-limit, for the held moves (with --hold-steps); 0: keep all")
    t.add_argument("--no-paa-feed", action="store_true",
                   help="leave the PAA feed out of the inputs: on the env plant the PAA loop sets it from the "
                        "PAA the production consumed, and a model given it takes it as a cause of that production")
    t.add_argument("--members", type=int, default=1,
                   help="train an ensemble of this many members (seeds --seed, --seed + 1, ...) into one folder")
    t.add_argument("--workers", type=int, default=1,
                   help="ensemble members trained at once, each in its own process with --threads threads "
                        "(the same members as one at a time)")
    t.add_argument("--bootstrap", action="store_true",
                   help="each ensemble member trains on its own resample of the training batches")
    t.add_argument("--out", help="checkpoint folder (default <family>-model)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    t.set_defaults(func=_cmd_train)
    b = sub.add_parser("benchmark", help="benchmark models on a dataset's test split",
                       description="One-step and open-loop rollout errors, final-yield errors and throughput of "
                                   "world models on a dataset's test split, beside IndPenSim's own equations.")
    b.add_argument("--dataset", default=DEFAULT_DATASET, help="dataset id or folder (default: the newest "
                   f"{DEFAULT_DATASET})")
    b.add_argument("--root", help=ROOT_HELP)
    b.add_argument("--models", required=True, help="checkpoint folders or zoo names, comma-separated")
    b.add_argument("--json", help="write the records here")
    b.add_argument("--no-timing", action="store_true", help="skip the throughput measurements")
    b.set_defaults(func=_cmd_benchmark)
    tr = sub.add_parser("transfer", help="one model's rollout error on datasets at other sampling rates",
                        description="Evaluate one model, without retraining, on datasets at other sampling rates "
                                    "(e.g. the 6- and 24-min variants of its training data).")
    tr.add_argument("--model", required=True, help="a zoo name (e.g. fno-pensim-v1) or a checkpoint folder")
    tr.add_argument("--datasets", required=True, help="dataset ids or folders, comma-separated")
    tr.add_argument("--root", help=ROOT_HELP)
    tr.add_argument("--json", help="write the records here")
    tr.set_defaults(func=_cmd_transfer)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``operators``."""
    from .base import ModelError

    return run_cli("operators", build_parser(), argv, (ModelError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
