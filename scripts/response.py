"""The response of world models to every manipulated input, and their action gradients, against the plant's.

Writes ``results/response-v1/`` (``README.md``, ``results.json``), every figure
computed here:

- **Response** (``operators.response``): held-out recipe and operator batches
  (``--seeds``, each seed as a batch of both strategies; never trained or tuned
  on) run on the simulator under their own inputs and with each of Fs, Foil,
  Fg, pressure, discharge and Fw x0.9 and x1.1 from 8, 50 and 120 h; each model
  reads the plant's window up to the switch and rolls out under the same
  inputs. Per input: the plant's mean yield change over 10 h, 50 h and to the
  end of the batch, the model's, sign agreement, the ratio predicted/true and,
  for ensembles, the spread of the members' mean changes.
- **Gradient**: d(sum_{k<H} r_k)/d a of each model by autograd through its
  rollout against central finite differences of the plant on engine clones
  (H = 10 and 50 steps), as cosine similarity and magnitude ratio per batch.
- **What the response error comes from** (``--ablation``): models (``--ablation-family``) trained under
  several training seeds on different data (the default 100 batches; 1000
  batches of the same mix; 1000 batches of which half are ``excite`` plant
  trials, every agent input stepped at random within +-10 %; the same on the
  control env's plant, ``--plant env``; ``excite1000-r128`` and ``excite1000env-r128`` on
  request: training rollouts of 128 steps instead of 32; ``excite1000env-noclock``: no culture-time input;
  the training variants of ``TRAINING``: interventional pairs, pulses, the sugar's scale), scored on
  separate development seeds (``--dev-seeds``), the only seeds any choice was
  made on. ``--ablation-ensemble`` also scores each variant's models as one ensemble.

Trained models, datasets and evaluations are cached under ``--root`` and reused
by a rerun with the same root. Each records the code that made it
(``pendata.store.source_fingerprint``); one other code made is made again,
unless ``--keep-stale`` (the published zoo members the ablation reuses are
taken as they are).

    python scripts/response.py [--models fno-pensim-v1,...] [--seeds 101-110] [--dev-seeds 201-210]
                               [--ablation default,mix1000,excite1000,excite1000env] [--root DIR] [--out results/response-v1]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from operators import load_pretrained
from operators.base import STATES, load
from operators.data import in_model_channels, load_for_model, load_trajectories
from operators.evaluate import REFERENCE_NOTE, ensemble_metrics, references, rollout_metrics
from operators.pairs import PULSES
from operators.response import (
    INPUTS,
    MECHANISTIC,
    TORCH_ESTIMATED,
    MechanisticModel,
    ModelResponder,
    PlantModel,
    ResponseConfig,
    cosine,
    equation_gradient_check,
    gradient_check,
    held_out_plans,
    plant_runs,
    response,
    step_gains,
)
from operators.surrogate import PAA_FEED_VERSION, reads_paa_feed
from operators.train import CODE_PACKAGES as TRAIN_CODE
from operators.train import TrainConfig, same_training, train
from pendata.generate import GenerateConfig, generate
from pendata.parallel import set_threads
from pendata.store import atomic_folder, source_fingerprint
from policies.metrics import paired_interval

REPO = Path(__file__).resolve().parent.parent
#: the data variants of the ablation: the generator config of each (seeds disjoint from the held-out ones)
DATA = {"default": GenerateConfig(batches=100),
        "mix1000": GenerateConfig(batches=1000, seed=2),
        "excite1000": GenerateConfig(batches=1000, seed=4, strategy="mix-excite"),
        "excite1000env": GenerateConfig(batches=1000, seed=5, strategy="mix-excite", plant="env")}
#: the dataset names (the zoo's build uses the same, so a shared root shares the data)
NAMES = {"default": "indpensim", "mix1000": "indpensim-mix", "excite1000": "indpensim-excite",
         "excite1000env": "indpensim-excite-env"}
#: the pulse pairs as results/response-ablation-v2 and fno-pensim-v3 trained them: before the event limit
_PULSES_V2 = {**PULSES, "pair_event_limit": 0.0}
#: fno-pensim-v8's members: the pulses without the PAA feed input, their loss units per eighth of the batch, the
#: dissolved CO2 in the state
_V8 = {**PULSES, "paa_feed": False, "pair_time_bins": 8, "extra_states": ("CO2_d",)}
#: going on from fno-pensim-v8's member of the same training seed for 3 epochs at a quarter of its learning rate
_MORE3 = {"init": "fno-pensim-v8", "epochs": 3, "lr": 5e-4}
#: v8-arates-pre4000's model of the same seed trained 3 epochs more with the 250-step held moves, as v8-hold250
#: trains v8's ("@VARIANT": the ablation's own model of that variant and seed); the base of the variants after it
_PRE4000_HOLD250 = {**_V8, "hyper": (("action_rates", 1),), **_MORE3, "init": "@v8-arates-pre4000",
                    "hold_steps": 250, "hold_event_limit": 20.0}
#: variants that change the training, not the data: (data variant, TrainConfig fields)
TRAINING = {"excite1000-r128": ("excite1000", {"rollout_steps": 128}),
            "excite1000env-r128": ("excite1000env", {"rollout_steps": 128}),
            "excite1000env-noclock": ("excite1000env", {"hyper": (("clock", 0),)}),
            # interventional pairs (operators.pairs): 400 base batches x 8 moved copies on the env's plant
            "excite1000env-pairs": ("excite1000env", {"response_pairs": 400, "pair_moves": 8, "pair_weight": 5.0}),
            # the same with the pairs' difference in penicillin gained weighted as much as the states' together
            "excite1000env-pairs-yield": ("excite1000env", {"response_pairs": 400, "pair_moves": 8, "pair_weight": 5.0,
                                                            "pair_yield_weight": 1.0}),
            # the sugar read, predicted and scored as asinh(S / 0.5 mg/L) (operators.base.COMMON)
            "excite1000env-sugar": ("excite1000env", {"hyper": (("sugar_scale", 5e-4),)}),
            # one-step pulses instead of sustained moves, their windows from the pulse on (operators.pairs), the
            # pairs' events kept, as results/response-ablation-v2 trained them
            "excite1000env-pulses": ("excite1000env", _PULSES_V2),
            # the same with one setting moved: pair weight 20, 20 epochs, the yield term x5, 16 pulses per batch
            "excite1000env-pulses-w20": ("excite1000env", {**_PULSES_V2, "pair_weight": 20.0}),
            "excite1000env-pulses-e20": ("excite1000env", {**_PULSES_V2, "epochs": 20}),
            "excite1000env-pulses-y5": ("excite1000env", {**_PULSES_V2, "pair_yield_weight": 5.0}),
            "excite1000env-pulses-m16": ("excite1000env", {**_PULSES_V2, "pair_moves": 16}),
            "excite1000env-pulses-sugar": ("excite1000env", {**_PULSES_V2, "hyper": (("sugar_scale", 5e-4),)}),
            # PULSES itself: the events left out (operators.pairs.pair_events), as fno-pensim-v4 trains
            "excite1000env-pulses-events": ("excite1000env", PULSES),
            # fno-pensim-v5's members: PULSES without the PAA feed input
            "excite1000env-pulses-nofeed": ("excite1000env", {**PULSES, "paa_feed": False}),
            # the same with the pairs' loss units per eighth of the batch the pulse falls in (operators.pairs)
            "excite1000env-pulses-nofeed-bins8": ("excite1000env", {**PULSES, "paa_feed": False,
                                                                    "pair_time_bins": 8}),
            # fno-pensim-v6's members without the material balances (the MLP's and the LSTM's default, whose
            # ensembles answer Fg more than v6 does in results/response-families-v1)
            "excite1000env-pulses-nofeed-bins8-nobal": ("excite1000env", {**PULSES, "paa_feed": False,
                                                                          "pair_time_bins": 8,
                                                                          "hyper": (("balances", 0),)}),
            # fno-pensim-v6's members with the dissolved CO2 in their state (TrainConfig.extra_states): the plant's
            # response to Fg and pressure passes through its inhibition switch
            "excite1000env-pulses-nofeed-bins8-co2d": ("excite1000env", _V8),
            # fno-pensim-v8's member of the same seed trained 3 epochs more at a quarter of the learning rate, with
            # (hold250) and without (more3) pairs whose moves are held to the end, trained over 250 steps (50 h)
            # from the switch (TrainConfig.hold_steps): the sustained response the 32-step windows do not reach
            "v8-hold250": ("excite1000env", {**_V8, **_MORE3, "hold_steps": 250, "hold_event_limit": 20.0}),
            # the same with every held move kept: the dissolved CO2's inhibition answers a held move by as many
            # spreads as an event (TrainConfig.hold_event_limit)
            "v8-hold250-all": ("excite1000env", {**_V8, **_MORE3, "hold_steps": 250}),
            "v8-more3": ("excite1000env", {**_V8, **_MORE3}),
            # fno-pensim-v8's members from fresh weights with each point's action changes as inputs (the common
            # hyper-parameter action_rates) and 4000 one-step optimizer steps before the epochs
            # (TrainConfig.pretrain_steps): the jump an input's step gives the next state, which v8's 320 rollout
            # steps leave unlearned (its one-step answer to a cut in aeration is about none of the plant's)
            "v8-arates-pre4000": ("excite1000env", {**_V8, "hyper": (("action_rates", 1),), "pretrain_steps": 4000}),
            # its models of the same seed trained 3 epochs more with the 250-step held moves (_PRE4000_HOLD250)
            "v8-arates-pre4000-hold250": ("excite1000env", _PRE4000_HOLD250),
            # the same with 1024 one-step windows in every epoch step (TrainConfig.onestep_windows), meant to keep the
            # one-step jumps the pretraining taught through the three epochs on held moves
            "v8-arates-pre4000-hold250-os1024": ("excite1000env", {**_PRE4000_HOLD250, "onestep_windows": 1024}),
            # the moves held over 500 steps (100 h) from the switch: the end-of-batch response, where the cells'
            # errors are largest, two times further out (the switches before 130 h)
            "v8-arates-pre4000-hold500": ("excite1000env", {**_PRE4000_HOLD250, "hold_steps": 500}),
            # every held move kept (as v8-hold250-all): the limit leaves out the held moves whose yield changes
            # most, those that reach the dissolved CO2's inhibition switch
            "v8-arates-pre4000-hold250-all": ("excite1000env", {**_PRE4000_HOLD250, "hold_event_limit": 0.0})}
GRAD_SWITCH_H = (50.0, 120.0, 180.0)
#: compare_families' external set: 50 batches of the default mix, simulator seeds disjoint from every other here
EXTERNAL = GenerateConfig(batches=50, seed=1)
#: the same batches on the control env's plant (the PAA loop on), the plant agents act on
EXTERNAL_ENV = GenerateConfig(batches=50, seed=1, plant="env")
#: the ablation's own accuracy check on the env's plant (development data, disjoint from the held-out sets)
DEV_ENV = GenerateConfig(batches=20, seed=7, plant="env")
GRAD_STEPS = (10, 50)
#: the ablation's gradient check: the first this many development seeds, each as a recipe and an operator batch
DEV_GRAD_SEEDS = 5


def seed_list(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def _fingerprint(folder: Path) -> str:
    return hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()[:16]


#: the packages whose source an evaluation depends on; ``--keep-stale`` reads back what other code cached
EVAL_CODE = ("pendata", "operators", "policies")
KEEP_STALE = False


def _cached(root: Path, kind: str, key: dict, compute):
    """A JSON result cached under root/evals by its key, with the code that computed it: a result other code
    computed (or one cached before the code was recorded) is computed again unless ``KEEP_STALE``."""
    path = root / "evals" / f"{kind}-{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]}.json"
    code = source_fingerprint(*EVAL_CODE)
    if path.exists():
        got = json.loads(path.read_text())
        recorded = isinstance(got, dict) and set(got) == {"code", "value"}
        if KEEP_STALE or (recorded and got["code"] == code):
            return got["value"] if recorded else got
    out = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"code": code, "value": out}))
    tmp.rename(path)
    return out


def trained_model(root: Path, variant: str, family: str, seed: int) -> tuple[Path, float]:
    """An FNO (or other family) of the default training config on a data variant, trained once and cached."""
    folder = root / "models" / f"{variant}-{family}-s{seed}"
    if (folder / "record.json").exists():
        rec = json.loads((folder / "record.json").read_text())
        if KEEP_STALE or rec.get("zoo") or rec.get("code") == source_fingerprint(*TRAIN_CODE):
            return folder, rec["train_seconds"]
    data, fields = TRAINING.get(variant, (variant, {}))
    if fields.get("init", "").startswith("@"):       # from the ablation's own model of that variant and seed
        fields = {**fields, "init": str(trained_model(root, fields["init"][1:], family, seed)[0])}
    ds = generate(DATA[data], root / "datasets", name=NAMES[data], workers=1).path
    cfg = TrainConfig(family=family, seed=seed, threads=1, **fields)
    model, record = _zoo_member(ds, cfg)
    if model is not None:
        record = {**record, "zoo": True}          # a published member, reused as it is
    else:
        model, record = train(ds, cfg, log=lambda s: print(f"[{variant} {family} s{seed}] {s}", file=sys.stderr,
                                                           flush=True))
    with atomic_folder(folder, replace=True) as tmp:
        model.save(tmp)
        (tmp / "record.json").write_text(json.dumps(record, indent=2) + "\n")
    return folder, record["train_seconds"]


#: the ``seed`` of an ablation row that is the ensemble of the variant's training seeds
ENSEMBLE_SEED = "ensemble"


def ablation_ensemble(root: Path, variant: str, family: str, seeds: list[int]) -> tuple[Path, float]:
    """The models of ``trained_model`` under ``seeds`` as one ensemble, its spread calibrated on the variant's
    validation batches (what ``operators train --members K --threads 1`` trains: the same members), cached."""
    from operators.ensemble import Ensemble
    from operators.evaluate import spread_calibration

    if len(seeds) < 2:
        raise ValueError("an ensemble needs at least two training seeds")
    folder = root / "models" / f"{variant}-{family}-ensemble-{'-'.join(map(str, seeds))}"
    trained = [trained_model(root, variant, family, s) for s in seeds]
    secs = float(sum(t for _, t in trained))
    if (folder / "record.json").exists() and (
            KEEP_STALE or json.loads((folder / "record.json").read_text()).get("code") == source_fingerprint(*TRAIN_CODE)):
        return folder, secs
    members = [load(f) for f, _ in trained]
    data, _ = TRAINING.get(variant, (variant, {}))
    val = load_for_model(generate(DATA[data], root / "datasets", name=NAMES[data], workers=1).path, "validation",
                         members[0].config)
    scale = spread_calibration(Ensemble.from_members(members), val)
    ens = Ensemble.from_members(members, spread_scale=scale)
    with atomic_folder(folder, replace=True) as tmp:
        ens.save(tmp)
        (tmp / "record.json").write_text(json.dumps({"train_seconds": secs, "seeds": seeds,
                                                     "code": source_fingerprint(*TRAIN_CODE)}, indent=2) + "\n")
    return folder, secs


def _accuracy(model, tr, loop: bool = False) -> dict:
    """Full-rollout nRMSE and yield errors; for an ensemble also its members' and its coverage by horizon.
    ``loop``: the PAA feed of the plant's loop on the model's own PAA (``operators.evaluate.full_rollouts``)."""
    out = rollout_metrics(model, tr, loop)
    if hasattr(model, "member_rollouts"):
        out["ensemble"] = ensemble_metrics(model, tr, loop)
    return out


def _zoo_member(ds: Path, cfg: TrainConfig):
    """A zoo ensemble's member (``cards/<family>-pensim-v*``) trained with exactly ``cfg`` on ``ds`` (same
    data, same config), if any.

    Returns (model, its training record) or (None, None): the ensembles' members are the runs this
    script would train, so the ablation reuses them instead of training them again.
    """
    source = load_trajectories(ds, "validation").source
    for folder in sorted((REPO / "cards").glob(f"{cfg.family}-pensim-v*")):
        try:
            ens = load(folder)
            record = json.loads((folder / "metrics.json").read_text())["record"]
        except (ValueError, OSError, KeyError):
            continue
        if not hasattr(ens, "members") or ens.config.dataset != source:
            continue
        for k, m in enumerate(ens.members):
            if same_training(m.config.training, cfg):
                return m, record["members"][k]
    return None, None


def _summary(cells: list[dict]) -> dict:
    """Counts over a response record's cells: passing cells overall and by (switch, horizon)."""
    by = {}
    for c in cells:
        k = f"{c['switch_h']:g} h / {'end' if c['horizon_h'] is None else format(c['horizon_h'], 'g') + ' h'}"
        by.setdefault(k, [0, 0])
        by[k][0] += int(c["pass"])
        by[k][1] += 1
    return {"pass": sum(int(c["pass"]) for c in cells), "cells": len(cells), "by_window": by}


def _cell(rec: dict, name: str, factor: float, switch: float, horizon) -> dict:
    return next(c for c in rec["cells"] if c["input"] == name and c["factor"] == factor and c["switch_h"] == switch
                and c["horizon_h"] == horizon)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="fno-pensim-v1,mlp-pensim-v1,lstm-pensim-v1,fno-pensim-v2,mlp-pensim-v2",
                    help="zoo names or checkpoint folders, a folder as NAME=FOLDER to name it (missing zoo names "
                         "are skipped)")
    ap.add_argument("--seeds", default="101-110", help="held-out seeds (each as a recipe and an operator batch)")
    ap.add_argument("--grad-seeds", default="101-105", help="held-out seeds of the gradient check (both strategies)")
    ap.add_argument("--dev-seeds", default="201-210", help="development seeds of the ablation")
    ap.add_argument("--ablation", default="default,mix1000,excite1000,excite1000env",
                    help="data or training variants (empty: none); VARIANT@0-4 trains that one under its own seeds")
    ap.add_argument("--ablation-seeds", default="0,1", help="training seeds per variant")
    ap.add_argument("--ablation-family", default="fno", help="the family the ablation trains (default config)")
    ap.add_argument("--ablation-ensemble", action="store_true",
                    help="also score each variant's models under --ablation-seeds as one ensemble")
    ap.add_argument("--threads", type=int, default=1,
                    help="the simulator kernels' threads (the plant's runs, the equations); torch keeps 1, as every "
                         "figure here was measured (run alone on the machine: its CPU count)")
    ap.add_argument("--root", default=str(Path("/tmp") / "response-root"))
    ap.add_argument("--keep-stale", action="store_true",
                    help="read back the models and evaluations other code cached under --root instead of redoing them")
    ap.add_argument("--out", default=str(REPO / "results" / "response-v1"))
    ap.add_argument("--ablation-only", action="store_true",
                    help="only the ablation (no zoo models): printed, and written to --ablation-out if given")
    ap.add_argument("--ablation-out", help="with --ablation-only: a folder for the ablation's README.md and "
                                           "results.json (e.g. results/response-ablation-v1)")
    args = ap.parse_args()
    global KEEP_STALE
    KEEP_STALE = args.keep_stale
    set_threads(1, kernels=args.threads)
    root = Path(args.root)
    try:
        seeds, dev, gseeds = seed_list(args.seeds), seed_list(args.dev_seeds), seed_list(args.grad_seeds)
        tseeds = [int(s) for s in args.ablation_seeds.split(",")]
        # VARIANT@SEEDS: that variant under its own training seeds (a range, or seeds joined by +)
        vseeds = {v: seed_list(s.replace("+", ",")) if s else tseeds
                  for v, _, s in (x.partition("@") for x in args.ablation.split(",") if x)}
    except ValueError:
        ap.error("seed lists are comma-separated integers or ranges such as 101-110 (VARIANT@0-4 or @0+2 in "
                 "--ablation)")
    variants = list(vseeds)
    bad = [v for v in variants if v not in DATA and v not in TRAINING]
    if bad:
        ap.error(f"--ablation: unknown variant(s) {', '.join(bad)} (choose {', '.join([*DATA, *TRAINING])})")
    if args.ablation_out and not args.ablation_only:
        ap.error("--ablation-out goes with --ablation-only")
    if args.ablation_ensemble and not any(len(set(s)) > 1 for s in vseeds.values()):
        ap.error("--ablation-ensemble needs a variant with at least two training seeds")
    if set(seeds) & set(dev):
        ap.error("--seeds and --dev-seeds must be disjoint")
    cfg = ResponseConfig()
    t0 = time.perf_counter()

    # ---- the ablation, on development seeds
    ablation = []
    if variants:
        dev_runs = plant_runs(held_out_plans(dev), cfg)
        default_ds = generate(DATA["default"], root / "datasets", name=NAMES["default"]).path
        default_test = load_trajectories(default_ds, "test")
        dev_ds = generate(DEV_ENV, root / "datasets", name="indpensim-dev-env").path
        dev_env = load_trajectories(dev_ds, None)

        def score(v: str, seed, folder: Path, secs: float) -> None:
            fp = _fingerprint(folder)
            model = load(folder)
            rec = _cached(root, "response", {"model": fp, "seeds": dev, "cfg": cfg.to_dict(),
                                             "feed": PAA_FEED_VERSION},
                          lambda m=model: response(ModelResponder(m, dev_runs), dev_runs))
            acc = _cached(root, "rollout", {"model": fp, "data": default_test.source},
                          lambda m=model: rollout_metrics(m, in_model_channels(default_test, default_ds, "test",
                                                                               m.config)))
            acc_env = _cached(root, "rollout", {"model": fp, "data": dev_env.source},
                              lambda m=model: rollout_metrics(m, in_model_channels(dev_env, dev_ds, None, m.config)))
            # the H = 10 action gradient on the first development seeds (both strategies)
            gdev = _cached(root, "gradient-dev", {"model": fp, "seeds": dev[:DEV_GRAD_SEEDS],
                                                  "switch": GRAD_SWITCH_H, "steps": [10],
                                                  "feed": PAA_FEED_VERSION},
                           lambda m=model: gradient_check({"m": m}, held_out_plans(dev[:DEV_GRAD_SEEDS]),
                                                          GRAD_SWITCH_H, (10,)))
            steps = _cached(root, "steps", {"model": fp, "data": dev_env.source},
                            lambda m=model: step_gains(m, in_model_channels(dev_env, dev_ds, None, m.config)))
            ablation.append({"variant": v, "family": args.ablation_family, "seed": seed, "train_seconds": secs,
                             "step_gains": steps,
                             "dev_env_full_nrmse": acc_env["rollout_nrmse"]["full"],
                             "dev_env_yield_error_pct_median": acc_env["yield_error_pct_median"],
                             "response": rec,
                             "gradient_cosine_h10": {str(c["switch_h"]): c["models"]["m"]["cosine_median"]
                                                     for c in gdev["cells"]},
                             "gradient_h10": {str(c["switch_h"]): _per_input(c) for c in gdev["cells"]},
                             "summary": _summary(rec["cells"]), "test_full_nrmse": acc["rollout_nrmse"]["full"],
                             "test_yield_error_pct_median": acc["yield_error_pct_median"]})
            print(f"ablation {v} s{seed}: {ablation[-1]['summary']['pass']}/{ablation[-1]['summary']['cells']} "
                  f"cells pass ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

        for v in variants:
            for s in vseeds[v]:
                score(v, s, *trained_model(root, v, args.ablation_family, s))
            if args.ablation_ensemble and len(set(vseeds[v])) > 1:    # as one ensemble, as `--members` trains it
                score(v, ENSEMBLE_SEED, *ablation_ensemble(root, v, args.ablation_family, vseeds[v]))
    if args.ablation_only:
        text = "\n".join(_ablation_lines(ablation, variants, dev))
        print(text)
        if args.ablation_out:
            cmd = " ".join(sys.argv[1:])
            head = ["# What the response error comes from (written by `scripts/response.py --ablation-only`)", "",
                    f"Command: `python scripts/response.py {cmd}`; torch {torch.__version__}.", ""]
            summary = ["", "Mean over the training seeds (and, for the gradient, over the three switch times):", ""]
            for v, rs in _groups(ablation, variants):
                cos = [c for a in rs for c in a["gradient_cosine_h10"].values()]
                summary.append(f"- {v}: {np.mean([a['summary']['pass'] for a in rs]):.1f} cells of 108 pass; "
                               f"H = 10 gradient median cosine {np.mean(cos):.2f} (0.8 asked)")
            with atomic_folder(Path(args.ablation_out), replace=True) as tmp:
                (tmp / "README.md").write_text("\n".join(head) + "\n" + text + "\n".join(summary) + "\n")
                (tmp / "results.json").write_text(json.dumps(
                    {"config": cfg.to_dict(), "dev_seeds": dev,
                     "ablation": _ablation_records(ablation)}, indent=1) + "\n")
            print(f"wrote {args.ablation_out}", file=sys.stderr)
        return 0

    # ---- the models, on held-out seeds
    runs = plant_runs(held_out_plans(seeds), cfg)
    plant_rec = response(PlantModel(runs), runs)
    # the bounds of the response criterion: IndPenSim's equations knowing less of the batch than the plant
    equations = {k: _cached(root, "equations", {"seeds": seeds, "cfg": cfg.to_dict(), "knowledge": k,
                                                "draws": EQUATION_DRAWS},
                            lambda k=k: response(MechanisticModel(runs, k, draws=EQUATION_DRAWS), runs))
                 for k in MECHANISTIC}
    passed = ", ".join(f"{k} {_summary(r['cells'])['pass']}/{len(r['cells'])}" for k, r in equations.items())
    print(f"equations: {passed} cells pass ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    models, records, folders = {}, {}, {}
    for spec in args.models.split(","):
        name, _, where = spec.rpartition("=")          # NAME=FOLDER: a checkpoint folder under a name
        name = name or where
        try:
            models[name] = load_pretrained(where)
        except ValueError as exc:
            print(f"skipping {name}: {exc}", file=sys.stderr)
            continue
        folders[name] = Path(where) if Path(where).is_dir() else REPO / "cards" / where
    for name, model in models.items():
        fp = _fingerprint(folders[name])
        records[name] = _cached(root, "response", {"model": fp, "seeds": seeds, "cfg": cfg.to_dict(),
                                                    "feed": PAA_FEED_VERSION},
                                lambda m=model: response(ModelResponder(m, runs), runs))
        print(f"{name}: {_summary(records[name]['cells'])['pass']} cells pass ({time.perf_counter() - t0:.0f} s)",
              file=sys.stderr, flush=True)
    # open-loop accuracy and the ensembles' coverage on 50 held-out batches (compare_families' external set)
    sets = {}
    for key, gcfg, dname in (("indpensim", EXTERNAL, "indpensim-external"),
                             ("env", EXTERNAL_ENV, "indpensim-external-env")):
        ext_ds = generate(gcfg, root / "datasets", name=dname).path
        ext = load_trajectories(ext_ds, None)
        acc = {}
        for name, model in models.items():
            fp = _fingerprint(folders[name])
            acc[name] = _cached(root, "accuracy", {"model": fp, "data": ext.source},
                                lambda m=model, e=ext, d=ext_ds: _accuracy(m, in_model_channels(e, d, None, m.config)))
        refs = _cached(root, "references", {"data": ext.source},
                       lambda d=ext_ds, e=ext: references(d, e, list(STATES), split=None))
        sets[key] = {"tr": ext, "accuracy": acc, "references": refs, "loop": {}}
        if key == "env":    # the jump an input's step gives the next state, on the plant agents act on
            sets[key]["steps"] = {name: _cached(root, "steps", {"model": _fingerprint(folders[name]), "data": ext.source},
                                                lambda m=model, e=ext, d=ext_ds: step_gains(
                                                    m, in_model_channels(e, d, None, m.config)))
                                  for name, model in models.items()}
        if key == "env":    # a model reading the PAA feed, closed on its own PAA as in control (not the logged feed)
            for name, model in models.items():
                if reads_paa_feed(model.config):
                    sets[key]["loop"][name] = _cached(
                        root, "accuracy-loop", {"model": _fingerprint(folders[name]), "data": ext.source,
                                                "feed": PAA_FEED_VERSION},
                        lambda m=model, e=ext, d=ext_ds: _accuracy(m, in_model_channels(e, d, None, m.config), True))
    gplans = held_out_plans(gseeds)
    grads = _cached(root, "gradient", {"models": {n: _fingerprint(folders[n])
                                                  for n in models}, "seeds": gseeds, "switch": GRAD_SWITCH_H,
                                       "steps": GRAD_STEPS, "feed": PAA_FEED_VERSION},
                    lambda: gradient_check(models, gplans, GRAD_SWITCH_H, GRAD_STEPS))
    # the bounds of the gradient measure: the equations knowing less of the batch, by the plant's finite differences
    eq_grads = _cached(root, "gradient-equations", {"seeds": gseeds, "switch": GRAD_SWITCH_H, "steps": GRAD_STEPS,
                                                    "draws": GRAD_DRAWS, "levels": [*MECHANISTIC, TORCH_ESTIMATED]},
                       lambda: equation_gradient_check(gplans, GRAD_SWITCH_H, GRAD_STEPS, draws=GRAD_DRAWS))
    for c, e in zip(grads["cells"], eq_grads["cells"]):
        assert (c["steps"], c["switch_h"]) == (e["steps"], e["switch_h"])
        c["equations"] = e["equations"]
    print(f"gradient bounds ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    text = _readme(args, cfg, seeds, gseeds, dev, runs, plant_rec, records, grads, ablation, variants, models, sets,
                   equations)
    print(text)
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(
            {"config": cfg.to_dict(), "seeds": seeds, "dev_seeds": dev, "grad_seeds": gseeds,
             "plant_as_model": {"summary": _summary(plant_rec["cells"])},
             "equations": {k: {"summary": _summary(r["cells"]), "cells": r["cells"]} for k, r in equations.items()},
             "models": {n: {"summary": _summary(r["cells"]), "cells": r["cells"]} for n, r in records.items()},
             "gradient": grads,
             "accuracy": {k: {"dataset": v["tr"].source, "models": v["accuracy"], "references": v["references"]}
                          for k, v in sets.items()},
             "step_gains": {"dataset": sets["env"]["tr"].source, "models": sets["env"]["steps"]},
             "ablation": _ablation_records(ablation)}, indent=1) + "\n")
        (tmp / "README.md").write_text(text)
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


def _ablation_records(ablation: list[dict]) -> list[dict]:
    """The ablation's rows as results.json keeps them: the response record replaced by its cells."""
    return [{k: v for k, v in a.items() if k != "response"} | {"cells": a["response"]["cells"]} for a in ablation]


def _groups(ablation: list[dict], variants: list[str]) -> list[tuple[str, list[dict]]]:
    """The ablation's rows by variant: each variant's training seeds, then (if scored) their ensemble."""
    out = []
    for v in variants:
        out.append((v, [a for a in ablation if a["variant"] == v and a["seed"] != ENSEMBLE_SEED]))
        ens = [a for a in ablation if a["variant"] == v and a["seed"] == ENSEMBLE_SEED]
        if ens:
            out.append((f"{v}, ensemble of its seeds", ens))
    return out


def _per_input(cell: dict) -> dict:
    """A gradient cell's per-input gradients (summed over the horizon; median over the batches) of the plant and
    the model, and the model's median norm ratio."""
    m = cell["models"]["m"]
    return {"plant": np.median(cell["plant_per_input"], axis=0).tolist(),
            "model": np.median(m["per_input"], axis=0).tolist(), "magnitude_ratio": m["magnitude_ratio_median"]}


def _gradient_input_lines(ablation: list[dict], variants: list[str]) -> list[str]:
    """The ablation's H = 10 gradients input by input, beside the plant's."""
    if not ablation or "gradient_h10" not in ablation[0]:
        return []
    L = ["### The H = 10 gradient input by input", "",
         "d(sum of the next 10 gains)/d a per input, summed over the 10 steps (kg per unit deviation, a unit being "
         "the env's +-10 % of the recipe), median over the development batches; a variant's mean over its training "
         "seeds; *norm ratio*: the median ratio of the model's gradient norm to the plant's.", "",
         "| switch | | " + " | ".join(INPUTS) + " | norm ratio |", "|---|---|" + "---:|" * (len(INPUTS) + 1)]
    for s in GRAD_SWITCH_H:
        key = str(s)
        L.append(f"| {s:g} h | plant | " + " | ".join(f"{x:+.3f}" for x in ablation[0]["gradient_h10"][key]["plant"])
                 + " | 1 |")
        for v, rs in _groups(ablation, variants):
            g = [a["gradient_h10"][key] for a in rs]
            L.append(f"| {s:g} h | {v} | " + " | ".join(f"{x:+.3f}" for x in np.mean([r["model"] for r in g], axis=0))
                     + f" | {np.mean([r['magnitude_ratio'] for r in g]):.2f} |")
    return L + [""]


def _fmt(v: float, spec: str = "+.0f") -> str:
    return "–" if v is None or not np.isfinite(v) else format(v, spec)


def _variant_text(v: str) -> str:
    data, fields = TRAINING.get(v, (v, {}))
    d = DATA[data]
    text = (f"`{v}`: {d.batches} batches, strategy `{d.strategy}`, generator seed {d.seed}"
            + (", on the control env's plant (`--plant env`, the PAA loop on)" if d.plant == "env" else ""))
    return text + "".join(f", training {k}={val}" for k, val in fields.items())


def _ablation_lines(ablation: list[dict], variants: list[str], dev: list[int]) -> list[str]:
    if not ablation:
        return []
    fam = ablation[0]["family"]
    seeds = [[a["seed"] for a in ablation if a["variant"] == v and a["seed"] != ENSEMBLE_SEED] for v in variants]
    L = [f"## What the response error comes from ({fam.upper()}, development seeds)", "",
         f"{fam.upper()}s of the default training config (`operators train {fam}`) under training seeds "
         + (f"{', '.join(map(str, seeds[0]))} on each data variant: " if all(s == seeds[0] for s in seeds)
            else "(listed per variant) on each data variant: ")
         + "; ".join(_variant_text(v) + ("" if all(s == seeds[0] for s in seeds) else f", seeds {', '.join(map(str, s))}")
                     for v, s in zip(variants, seeds))
         + f". Scored on development seeds {dev[0]}–{dev[-1]} (a recipe and an operator batch each), which no "
         "other section uses. Cells pass as in the acceptance: within +-25 kg where the plant's mean effect is "
         "below 25 kg, else sign right on >= 90 % of batches and the mean within +-25 % of the plant's. The gradient: "
         f"as the section on it, on development seeds {dev[0]}–{dev[min(DEV_GRAD_SEEDS, len(dev)) - 1]}. Open-loop "
         "accuracy (mean over the seeds) on the default dataset's 10 test batches and on 20 development batches of "
         f"the env's plant (`pendata generate --batches {DEV_ENV.batches} --seed {DEV_ENV.seed} --plant env`) "
         "beside it."
         + (" A row *ensemble of its seeds*: those models as one ensemble (the members' mean, the spread calibrated "
            "on the variant's validation batches), the ensemble `operators train --members K --threads 1` trains."
            if any(a["seed"] == ENSEMBLE_SEED for a in ablation) else ""), "",
         "| data | cells passing (of 108), per training seed | mean abs. error of the cells' mean change, 10 h / "
         "end of batch (kg) | Fs x1.1 8 h->end: model kg (plant) | Fg x1.1 8 h->end | pressure x1.1 8 h->end | "
         "Foil x1.1 8 h->end | gradient H = 10: median cosine at 50 / 120 / 180 h | default test split: full nRMSE P, "
         "median yield error % | env plant (20 development batches): full nRMSE P, median yield error % | "
         "one-step jump on them, the model's over the data's (`step_gains`): Fg → CO2 off-gas, pressure → DO2 |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for v, rs in _groups(ablation, variants):
        passes = ", ".join(str(a["summary"]["pass"]) for a in rs)

        def col(name, rs=rs):
            cs = [_cell(a["response"], name, 1.1, 8.0, None) for a in rs]
            return (", ".join(_fmt(c["model_mean_kg"]) for c in cs) + f" ({_fmt(cs[0]['plant_mean_kg'])})")
        p = [a["test_full_nrmse"]["P"] for a in rs]
        y = [a["test_yield_error_pct_median"] for a in rs]
        pe = [a["dev_env_full_nrmse"]["P"] for a in rs]
        ye = [a["dev_env_yield_error_pct_median"] for a in rs]
        def mae(h, rs=rs):
            return [np.mean([abs(c["model_mean_kg"] - c["plant_mean_kg"]) for c in a["response"]["cells"]
                             if c["horizon_h"] == h]) for a in rs]
        err = ", ".join(f"{x:.1f} / {y:.0f}" for x, y in zip(mae(10.0), mae(None)))
        grad = ", ".join(" / ".join(f"{a['gradient_cosine_h10'][str(s)]:.2f}" for s in GRAD_SWITCH_H) for a in rs)
        jump = "; ".join(", ".join(_step_ratio(a.get("step_gains", {}).get(k)) for k in ("Fg->CO2outgas", "pressure->DO2"))
                         for a in rs)
        L.append(f"| {v} | {passes} | {err} | {col('Fs')} | {col('Fg')} | {col('pressure')} | {col('Foil')} | {grad} | "
                 f"{np.mean(p):.4f}, {np.mean(y):.2f} | {np.mean(pe):.4f}, {np.mean(ye):.2f} | {jump} |")
    return L + [""] + _gradient_input_lines(ablation, variants)


def _step_ratio(g) -> str:
    """A ``step_gains`` entry's ratio, the model's slope over the data's ("–" where there is none)."""
    return "–" if g is None or g["ratio"] is None else f"{g['ratio']:.2f}"


def _step_text(g) -> str:
    """A ``step_gains`` entry as a table cell: the model's slope / the data's (their ratio)."""
    if g is None or g["ratio"] is None:
        return "–"
    return f"{g['model']:+.3f} / {g['data']:+.3f} ({_step_ratio(g)})"


def _step_lines(tr, steps: dict) -> list[str]:
    """The jump an input's step gives the next state, per model (``operators.response.step_gains``)."""
    pairs = list(next(iter(steps.values())))
    n = {k: next((g["n"] for g in (m[k] for m in steps.values()) if g), 0) for k in pairs}
    L = [f"## The jump an input's step gives the next state ({tr.n_batches} batches of `{tr.source['id']}`)", "",
         "At every point where one input steps by more than 2 % of its level and no other input moves, the "
         "least-squares slope of a state's relative change over the next 12 min on the input's relative step "
         "(`operators.response.step_gains`): the model's one-step prediction from the batch's own window / the "
         "data's, and their ratio (1: the model answers the step as the plant does); steps counted in brackets.", "",
         "| model | " + " | ".join(f"{k.replace('->', ' → ')} ({n[k]})" for k in pairs) + " |",
         "|---|" + "---|" * len(pairs)]
    for name, g in steps.items():
        L.append(f"| {name} | " + " | ".join(_step_text(g[k]) for k in pairs) + " |")
    return L + [""]


def _equation_lines(cfg, equations: dict) -> list[str]:
    """The response criterion met by IndPenSim's own equations knowing less of the batch than the plant."""
    L = ["## The response criterion against what a model can know", "",
         "IndPenSim's own equations in the place of a model (`operators.response.MechanisticModel`), from the "
         "plant's exact state at the switch: *nominal*, the population's mean parameters and no disturbances (a "
         "right-structure model that does not know the batch); *floor*, the batch's own parameters and its "
         f"disturbances up to the switch, averaged over {EQUATION_DRAWS} fresh futures of the disturbance process "
         "(the most a model of the batch's past can know). A cell these miss asks more than that knowledge gives. "
         + ("*estimated* reads no hidden state: the state and the four seeded parameters (mu_p, mu_x,max, kLa, "
            "PAA_c) as the control environment's UKF estimates them from the plant's measurements up to the switch "
            "(`pendata.env.filter_rows`), the rest nominal, no disturbances: a right-structure model identified in "
            "context, what a world model with IndPenSim's structure could reach from the data. "
            if "estimated" in equations else "")
         + "Switch at 8 h, to the end of the batch:", "",
         "| input | factor | plant kg | " + " | ".join(f"{k} kg (sign, ratio) | pass" for k in equations) + " |",
         "|---|---:|---:|" + "---|---|" * len(equations)]
    for name in INPUTS:
        for f in cfg.factors:
            cs = {k: _cell(r, name, f, cfg.switch_h[0], None) for k, r in equations.items()}
            c0 = next(iter(cs.values()))
            L.append(f"| {name} | x{f:g} | {_fmt(c0['plant_mean_kg'])} | " + " | ".join(
                f"{_fmt(c['model_mean_kg'])} ({_fmt(100 * c['sign_agreement'], '.0f')} %, "
                f"{_fmt(c['ratio_median'], '.2f')}) | {'**pass**' if c['pass'] else 'fail'}" for c in cs.values())
                + " |")
    L.append("")
    return L


#: the open-loop rows of a model that reads the PAA feed, closed on its own PAA (``operators.evaluate.full_rollouts``)
LOOP_LABEL = "with the PAA loop on its own PAA"
LOOP_NOTE = (f"*{LOOP_LABEL}*: a model that reads the PAA feed rolls out with the feed of the plant's PAA loop run on "
             "its own predicted PAA (`operators.surrogate.PaaLoop`), as it runs in every imagined batch of control, "
             "instead of the logged feed. On this plant the logged feed is the loop's answer to the batch's true PAA, "
             "which no imagined batch has; a model that predicts the feed (no PAA feed input) reads the same rows "
             "either way.")


def _no_worse(a: dict, base: dict) -> str:
    """``a``'s full-rollout X, P, V and median yield error against ``base``'s: met, or the channels worse, with the
    paired difference of the absolute yield error over the batches (percentage points, mean and 95 % t-interval;
    no "|" in a table cell)."""
    f, b = a["rollout_nrmse"]["full"], base["rollout_nrmse"]["full"]
    worse = [c for c in ("X", "P", "V") if f[c] > b[c]]
    if a["yield_error_pct_median"] > base["yield_error_pct_median"]:
        m, lo, hi = paired_interval(np.abs(a["yield_error_pct"]), np.abs(base["yield_error_pct"]))
        worse.append(f"yield; abs. error {m:+.2f} [{lo:+.2f}, {hi:+.2f}] pp")
    return "met" if not worse else f"not met (worse: {', '.join(worse)})"


def _acceptance_lines(cfg, names, records, grads, sets, equations=None) -> list[str]:
    """Issue 17's acceptance figures, per model, computed from the sections above; the response rows also for
    the equations knowing less of the batch (``equations``), the bound of what a model of its past can meet."""
    def yes(ok):
        return "met" if ok else "not met"

    equations = equations or {}
    eq = {r["model"]: r for r in equations.values()}           # "equations (nominal)", ...
    records = {**records, **eq}

    L = ["## Acceptance figures (issue 17), per model", "",
         "Response: the cells of the switch at 8 h to the end of the batch, both factors, per input (the criterion "
         "of the first section). Gradient: the median cosine at H = 10 (>= 0.8 asked). Coverage: full-rollout P points "
         "inside +-2 spreads on the 50 held-out batches of each plant (>= 80 % asked). Accuracy: full-rollout X, P, V "
         "nRMSE and median yield error on them no worse than fno-pensim-v1's. The last columns are IndPenSim's "
         "equations knowing less of the batch than the plant (the section above): what they do not meet asks more "
         "than a model of the batch's past can know.", "",
         "| criterion | " + " | ".join([*names, *eq]) + " |", "|---|" + "---|" * (len(names) + len(eq))]
    for name in INPUTS:
        row = f"| response {name} (8 h -> end) |"
        for n in [*names, *eq]:
            cs = [_cell(records[n], name, f, cfg.switch_h[0], None) for f in cfg.factors]
            row += f" {yes(all(c['pass'] for c in cs))} ({', '.join(_fmt(c['model_mean_kg']) for c in cs)} kg) |"
        L.append(row)
    row = "| response, every switch, to the end |"
    for n in [*names, *eq]:
        cs = [c for c in records[n]["cells"] if c["horizon_h"] is None]
        row += f" {sum(c['pass'] for c in cs)}/{len(cs)} cells |"
    L.append(row)
    row = "| response, every cell |"
    for n in [*names, *eq]:
        row += f" {sum(c['pass'] for c in records[n]['cells'])}/{len(records[n]['cells'])} cells |"
    L.append(row)
    rest = " – |" * len(eq)       # the equations: not world models, no coverage or open-loop row here
    for c in (c for c in grads["cells"] if c["steps"] == 10):
        row = f"| gradient H = 10 at {c['switch_h']:g} h: median cosine |"
        for v in [c["models"][n]["cosine_median"] for n in names] + [
                c.get("equations", {}).get(k, {}).get("cosine_median", float("nan")) for k in equations]:
            row += " – |" if np.isnan(v) else f" {yes(v >= 0.8)} ({v:.2f}) |"
        L.append(row)
    for key, st in sets.items():
        accuracy, label = st["accuracy"], "env plant" if key == "env" else "default plant"
        row = f"| coverage of full-rollout P ({label}) |"
        for n in names:
            e = accuracy[n].get("ensemble")
            row += (" – |" if e is None else
                    f" {yes(e['coverage']['full']['P'] >= 0.8)} ({e['coverage']['full']['P']:.2f}) |")
        L.append(row + rest)
        base = accuracy.get("fno-pensim-v1")
        if base:
            row = f"| open loop no worse than fno-pensim-v1 ({label}; X, P, V, yield) |"
            L.append(row + "".join(f" {_no_worse(accuracy[n], base)} |" for n in names) + rest)
        base = st["loop"].get("fno-pensim-v1")
        if base:
            row = f"| open loop no worse than fno-pensim-v1 {LOOP_LABEL} ({label}; X, P, V, yield) |"
            L.append(row + "".join(f" {_no_worse(st['loop'].get(n, accuracy[n]), base)} |" for n in names) + rest)
    mpc = control_rows()
    row = (f"| MPC over the model, oracle, 12 min, seeds {MPC_SEEDS} (>= the perfect-model MPC's gain - 25 %; "
           f"{', '.join(f'`{p.parent.relative_to(REPO)}`' for p in CONTROL_RESULTS)}) |")
    for n in names:
        r = mpc.get(n)
        row += (" not measured |" if r is None else
                f" {yes(r['gain_kg'] >= 0.75 * r['perfect_gain_kg'])} ({r['gain_kg']:+.1f} kg, perfect-model MPC "
                f"{r['perfect_gain_kg']:+.1f}) |")
    g = bound_gains()
    for k in equations:
        name = f"mpc-{k}"
        row += (" not measured |" if name not in g else
                f" {yes(g[name] >= 0.75 * g['mpc'])} ({g[name]:+.1f} kg, perfect-model MPC {g['mpc']:+.1f}) |")
    L += [row, ""]
    bound = bounds_text()
    if bound:
        L += [bound, ""]
    return L


#: disturbance futures the floor equations average in the response measure, and in the gradient measure
EQUATION_DRAWS = 16
GRAD_DRAWS = 4


def _gradient_bound_lines(grads, eqn) -> list[str]:
    """What the equations' columns of the gradient table say, from its cells."""
    if not eqn:
        return []
    lo = {k: min(c["equations"][k]["cosine_median"] for c in grads["cells"] if c["steps"] == 10) for k in eqn}
    agree, apart = 0, []                     # per batch and cell: the twin's per-input gradient against the FD's
    for c in grads["cells"]:
        for b, (gt, ge) in enumerate(zip(c["equations"][TORCH_ESTIMATED]["per_input"],
                                         c["equations"]["estimated"]["per_input"])):
            if cosine(np.asarray(gt), np.asarray(ge)) >= 0.99:
                agree += 1
                continue
            j = int(np.argmax(np.abs(np.subtract(gt, ge))))
            apart.append(f"seed {grads['seeds'][b]} {grads['strategies'][b]}, {c['switch_h']:g} h, H = {c['steps']}: "
                         f"{INPUTS[j]} {ge[j]:+.1f} by differences, {gt[j]:+.1f} by autograd")
    L = ["The *equations* columns are IndPenSim's equations in the place of a model, knowing what the response "
         "section's levels know, their gradients by the same central differences on clones of the equations "
         f"(*floor*: the mean gradient over {GRAD_DRAWS} fresh futures of the disturbances, the same future for the "
         "+ and - clone): the gradient a world model of that knowledge could give. The *torch autograd* column is "
         "`operators.mechanistic.TorchPlant`, the same equations, loops and guards written in torch, from the same "
         "UKF estimate, its gradient by autograd: a differentiable world model that reads only the plant's "
         "measurements.", "",
         "- The lowest median cosine at H = 10 over the switches: " + ", ".join(f"{k} {v:.2f}" for k, v in lo.items())
         + " (>= 0.8 asked).",
         f"- The torch plant's per-input gradients (summed over the horizon) against the estimated equations' "
         f"differences from the same estimate: cosine >= 0.99 on {agree} of {agree + len(apart)} batch-cells"
         + (f"; apart: {'; '.join(apart)} (kg per unit deviation). There a step of eps crosses a threshold of "
            "the plant that the derivative at the batch's own inputs does not see: the difference is the plant's, "
            "not the twin's (the twin's rollout follows the engine's)" if apart else "") + ".", ""]
    return L
#: the mechanistic MPC at each level of knowledge of the batch (scripts/experiment.py --mpc); every file has the
#: perfect-model MPC's row, the same on the same seeds
BOUNDS_RESULTS = (REPO / "results" / "control-bounds-v1" / "results.json",
                  REPO / "results" / "control-estimated-v1" / "results.json")


def bound_gains() -> dict:
    """The mechanistic MPCs' gains over the recipe on seeds 101-110 by policy name ({} where not run)."""
    out = {}
    for path in BOUNDS_RESULTS:
        if path.exists():
            out.update({r["policy"]: r["versus_recipe"]["gain_kg"] for r in json.loads(path.read_text())
                        if r["seeds"] == list(range(101, 111)) and "versus_recipe" in r})
    return out


def bounds_text() -> str:
    """What the MPC target asks against what a model could know: the same planner over IndPenSim's own
    equations knowing the batch's past only, or nothing of the batch, or what its measurements tell
    (``BOUNDS_RESULTS``)."""
    g = bound_gains()
    if not {"mpc", "mpc-floor", "mpc-nominal"} <= set(g):
        return ""
    where = ", ".join(f"`{p.parent.relative_to(REPO)}`" for p in BOUNDS_RESULTS if p.exists())
    return (f"The MPC target against what a model can know ({where}, the same "
            f"planner over IndPenSim's own equations): from the plant's exact state, knowing the batch's future "
            f"disturbances (the perfect model) it gains {g['mpc']:+.1f} kg; knowing only its parameters and its "
            f"disturbances so far (fresh futures averaged) {g['mpc-floor']:+.1f} kg; knowing nothing of the batch "
            f"(population-mean parameters, no disturbances) {g['mpc-nominal']:+.1f} kg. The target "
            f"({0.75 * g['mpc']:+.1f} kg) is "
            + ("within" if 0.75 * g["mpc"] <= g["mpc-floor"] else "above") + " what a model of the batch's past "
            f"can give; a world model whose "
            f"MPC gains less than {g['mpc-nominal']:+.1f} kg plans worse than the right equations knowing nothing "
            "of the batch, so what it lacks is the response, not information."
            + (f" From the measurements alone (`mpc-estimated`: the state and four parameters as the environment's "
               f"UKF estimates them, no hidden state read) the same equations gain {g['mpc-estimated']:+.1f} kg: "
               "the target is " + ("within" if 0.75 * g["mpc"] <= g["mpc-estimated"] else "above")
               + " what the right structure identified in context by this filter gives." if "mpc-estimated" in g
               else "")
            + (f" From the filter's state with the population's mean parameters (`mpc-estimated-state`) they gain "
               f"{g['mpc-estimated-state']:+.1f} kg, which " + ("meets" if 0.75 * g["mpc"] <= g["mpc-estimated-state"]
                                                              else "falls short of") + " the target"
               + (f"; following the recipe until 8 h, as an MPC over a world model waits for its window, "
                  f"{g['mpc-estimated-state-from-8h']:+.1f} kg, which "
                  + ("meets" if 0.75 * g["mpc"] <= g["mpc-estimated-state-from-8h"] else "falls short of")
                  + " it" if "mpc-estimated-state-from-8h" in g else "") + "."
               if "mpc-estimated-state" in g else ""))


#: the control comparisons (scripts/experiment.py) whose MPC rows the acceptance table quotes; a later file's
#: row of a model replaces an earlier one's (control-loop-v1: fno-pensim-v4 fed through the PAA loop, as every
#: imagined batch now is)
CONTROL_RESULTS = (REPO / "results" / "control-v1" / "results.json",
                   REPO / "results" / "control-ensemble-v1" / "results.json",
                   REPO / "results" / "control-loop-v1" / "results.json",
                   REPO / "results" / "control-nofeed-v1" / "results.json",
                   REPO / "results" / "control-bins-v1" / "results.json",
                   REPO / "results" / "control-epochs-v1" / "results.json",
                   REPO / "results" / "control-families-v1" / "results.json",
                   REPO / "results" / "control-lstm-epochs-v1" / "results.json")
MPC_SEEDS = "101–110"


def control_rows() -> dict:
    """Each zoo model's MPC gain over the recipe (oracle observations, 12-min planning, seeds 101-110) and the
    perfect-model MPC's in the same run, from the committed control comparisons; {} where none has it."""
    out = {}
    for path in CONTROL_RESULTS:
        if not path.exists():
            continue
        rows = json.loads(path.read_text())
        if rows[0]["seeds"] != list(range(101, 111)):
            continue
        perfect = next((r for r in rows if r["policy"] == "mpc"), None)
        for r in rows:
            if (perfect and r["policy"].startswith("mpc:") and r["obs"] == "oracle"
                    and float(r["plan_minutes"]) == 12.0):
                out[r["policy"][4:]] = {"gain_kg": r["versus_recipe"]["gain_kg"],
                                        "perfect_gain_kg": perfect["versus_recipe"]["gain_kg"]}
    return out


def _model_text(model) -> str:
    """What a checkpoint says it is: family (members), training data, non-default training fields."""
    c = model.config
    kind = (f"an ensemble of {c.hyper['members']} {c.hyper['family']} models" if "members" in c.hyper
            else f"one {c.family} model")
    default = asdict(TrainConfig(family=c.training.get("family", c.family)))
    moved = {k: v for k, v in c.training.items()
             if k not in ("seed", "threads", "family") and k in default and json.dumps(v) != json.dumps(default[k])}
    return (f"{kind} trained on `{c.dataset.get('id', '?')}`"
            + (", training " + ", ".join(f"{k}={v}" for k, v in sorted(moved.items())) if moved else ""))


def _readme(args, cfg, seeds, gseeds, dev, runs, plant_rec, records, grads, ablation, variants, models, sets,
            equations) -> str:
    names = list(records)
    n_b = len(runs.plans)
    L = ["# Response to every input, and the action gradient (written by `scripts/response.py`)", "",
         f"Held-out batches: seeds {seeds[0]}–{seeds[-1]}, each as a `recipe` and an `operator` batch "
         f"({n_b} batches; `pendata.strategies`), on "
         + ("the control environment's plant (`plant=env`: IndPenSim's PAA loop on, as `pendata/PenSim-v0`, where "
            "agents and planners act; a model that reads the PAA feed is given the feed of the plant's PAA loop run "
            "on its own PAA, `operators.surrogate.PaaLoop`, as every imagined batch is)" if cfg.plant == "env" else
            "the plant each strategy is generated on (`plant=dataset`: recipe and operator batches without the PAA "
            "loop)") + ". Each batch runs under its own "
         "inputs and with one input scaled by 0.9 or 1.1 from the switch time on (within its bounds; the plant's "
         "loops react). A model reads the plant's history window up to the switch and rolls out under "
         "the same commanded inputs; the yield change is IndPenSim's bookkeeping (V, P, discharge) over the "
         "horizon after the switch. *Sign* counts the batches whose plant change is at least "
         f"{cfg.min_change_kg:g} kg; *ratio* is predicted/true on those (median [quartiles]); *spread* is the "
         "standard deviation of the ensemble members' mean changes. A cell passes as the acceptance asks: where "
         f"the plant's mean effect is below {cfg.near_zero_kg:g} kg the model's is within +-{cfg.near_zero_kg:g} kg, "
         "elsewhere sign right on >= 90 % of batches, mean within +-25 % of the plant's and (ensembles) spread <= "
         "25 % of the mean.", "",
         f"The plant scored as its own model (`operators.response.PlantModel`, the same scoring code): "
         f"{_summary(plant_rec['cells'])['pass']}/{len(plant_rec['cells'])} cells pass, sign 100 %, ratio 1.", "",
         "The models, as their checkpoints record them (training: the fields that differ from `operators train`'s "
         "defaults):", ""] + [f"- {n}: {_model_text(models[n])}" for n in names] + [""]
    # the acceptance window: switch 8 h, to the end of the batch
    for switch in cfg.switch_h:
        L += [f"## Switch at {switch:g} h, yield change to the end of the batch (kg, mean over {n_b} batches)", "",
              "| input | plant | " + " | ".join(names) + " |", "|---|---:|" + "---|" * len(names)]
        for name in INPUTS:
            for f in cfg.factors:
                pc = _cell(plant_rec, name, f, switch, None)
                row = f"| {name} x{f:g} | {_fmt(pc['plant_mean_kg'])} |"
                for n in names:
                    c = _cell(records[n], name, f, switch, None)
                    sign = "–" if not np.isfinite(c["sign_agreement"]) else f"{c['sign_agreement'] * 100:.0f} %"
                    spread = f", ±{c['member_spread_kg']:.0f}" if c["members"] > 1 else ""
                    row += (f" {_fmt(c['model_mean_kg'])}{spread} (sign {sign}, ratio {_fmt(c['ratio_median'], '.2f')}"
                            f" [{_fmt(c['ratio_q25'], '.2f')}, {_fmt(c['ratio_q75'], '.2f')}]) "
                            f"{'**pass**' if c['pass'] else 'fail'} |")
                L.append(row)
        L.append("")
    L += ["## Cells passing, by switch time and horizon", "",
          "| model | all | " + " | ".join(_summary(plant_rec["cells"])["by_window"]) + " |",
          "|---|---:|" + "---:|" * len(_summary(plant_rec["cells"])["by_window"])]
    every = {"plant": plant_rec, **{r["model"]: r for r in equations.values()}, **records}
    for n, rec in every.items():
        s = _summary(rec["cells"])
        L.append(f"| {n} | {s['pass']}/{s['cells']} | " + " | ".join(f"{a}/{b}" for a, b in s["by_window"].values())
                 + " |")
    L.append("")
    L += _equation_lines(cfg, equations)
    # gradients
    eqn = list(grads["cells"][0].get("equations", {}))
    L += ["## The action gradient of imagined yield", "",
          f"d(sum_(k<H) r_k)/d a over an H-step rollout from the plant's state at the switch (actions: deviations "
          f"in [-1, 1], `pendata.env.deviation_inputs`; zero is the batch's own inputs), seeds {gseeds[0]}–"
          f"{gseeds[-1]} as recipe and operator batches. The model's by autograd through its rollout; the plant's "
          f"by central differences (eps = {grads['eps']:g}) on engine clones of the same state. Median over batches "
          "of the cosine similarity of the two (H x 6) gradients and of the ratio of their norms; *plant repro.*: the "
          "plant's eps gradient against its 2 eps gradient (how well a finite difference of the plant is defined). "
          "Before about 30 h no penicillin is made, so the gradient is zero for plant and models; the switches "
          "start at 50 h.", "",
          "| H (steps) | switch | plant repro. | " + " | ".join(
              f"{n} cos / ratio" for n in [*names, *(k if k == TORCH_ESTIMATED else f"equations ({k})" for k in eqn)])
          + " |",
          "|---:|---:|---:|" + "---:|" * (len(names) + len(eqn))]
    for c in grads["cells"]:
        row = f"| {c['steps']} | {c['switch_h']:g} h | {c['plant_repro_cosine_median']:.3f} |"
        for m in [c["models"][n] for n in names] + [c["equations"][k] for k in eqn]:
            row += f" {m['cosine_median']:.2f} / {m['magnitude_ratio_median']:.2f} |"
        L.append(row)
    L += ["", *_gradient_bound_lines(grads, eqn)]
    for key, st in sets.items():
        ext, accuracy, refs = st["tr"], st["accuracy"], st["references"]
        where = ("on the control env's plant (`--plant env`, the PAA loop on)" if key == "env" else
                 "on IndPenSim's plant as `pendata generate` makes it by default (recipe and operator batches "
                 "without the PAA loop)")
        L += [f"## Open-loop accuracy and calibration on {ext.n_batches} held-out batches, {where}", "",
              f"All {ext.n_batches} batches of `{ext.source['id']}` (`pendata generate --batches {ext.n_batches} "
              f"--seed 1{' --plant env' if key == 'env' else ''}`; the external set of results/families-v1"
              f"{' on the env plant' if key == 'env' else ''}), full open-loop rollouts from the first 8 h under the "
              "logged inputs; nRMSE = RMSE / range of the channel. Ensembles: their members' range, and the coverage "
              "of their spread (fraction of true points after the window inside the members' mean +- 2 spreads; the "
              "spread calibrated on the training data's validation batches, the raw std in brackets).", "",
              "| model | full nRMSE X | P | V | median yield error (%) | members' P nRMSE | coverage P 1 h / 10 h / "
              "full |", "|---|---:|---:|---:|---:|---|---|"]
        rows = [(n, accuracy[n]) for n in names] + [(f"{n}, {LOOP_LABEL}", a) for n, a in st["loop"].items()]
        for n, a in rows:
            f = a["rollout_nrmse"]["full"]
            mem, cov = "–", "–"
            if "ensemble" in a:
                mp = [m["rollout_nrmse"]["full"]["P"] for m in a["ensemble"]["members"]]
                mem = f"{min(mp):.4f}–{max(mp):.4f}"
                c, r = a["ensemble"]["coverage"], a["ensemble"]["coverage_raw"]
                cov = " / ".join(f"{c[h]['P']:.2f} ({r[h]['P']:.2f})" for h in ("1h", "10h", "full"))
            L.append(f"| {n} | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | {a['yield_error_pct_median']:.2f} | "
                     f"{mem} | {cov} |")
        for ref in refs:
            f = ref["rollout_nrmse"]["full"]
            L.append(f"| {ref['model']} | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
                     f"{ref['yield_error_pct_median']:.2f} | – | – |")
        L.append("")
        if st["loop"]:
            L += [LOOP_NOTE, ""]
    L += [REFERENCE_NOTE, ""]
    L += _step_lines(sets["env"]["tr"], sets["env"]["steps"])
    L += _ablation_lines(ablation, variants, dev)
    L += _acceptance_lines(cfg, names, records, grads, sets, equations)
    out = Path(args.out).resolve()
    shown = out.relative_to(REPO) if out.is_relative_to(REPO) else out
    L += [f"Command: `python scripts/response.py --models {args.models} --seeds {args.seeds} --grad-seeds "
          f"{args.grad_seeds} --dev-seeds {args.dev_seeds} --ablation {args.ablation or chr(34) * 2} "
          f"--ablation-seeds {args.ablation_seeds}" + (f" --threads {args.threads}" if args.threads != 1 else "")
          + (f" --out {shown}" if out != (REPO / "results" / "response-v1").resolve() else "")
          + f"`; torch {torch.__version__}.", ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
