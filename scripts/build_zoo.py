"""Train and publish the world-model zoo: the v1 single models and the v2 ensembles, under cards/.

v1 (``--families``, default fno,mlp,lstm): generates the default dataset
(``pendata generate --batches 100``, seed 0) and its 6-min (re-simulated) and
24-min (decimated) variants, trains each family with its default training
config, benchmarks it on the held-out test batches (the mechanistic
information floor beside it), evaluates it without retraining at 6 and 24 min.

v2 (``--ensembles``, default fno,mlp): an ensemble of ``--members`` (5)
models of each family, seeds 0..K-1, trained on ``--ensemble-data`` (default
1000 batches of ``--strategy mix-excite`` on ``--ensemble-plant env``: half
IndPenSim's mix, half plant trials stepping every agent input within +-10 %,
every batch on the control env's plant, the PAA loop on; generator seed 5, so
its simulator seeds are disjoint from the default dataset's and the held-out
ones: chosen on the development seeds of results/response-v1's ablation), the
spread calibrated on its validation batches, benchmarked on its own test
batches (ensemble beside members, coverage) and on the v1 test batches.

v4 (``--ensemble-version v4 --ensemble-pulses``): the same ensembles whose
members also train on interventional one-step pulse pairs
(``operators.pairs.PULSES``), which teach a model how the batch answers a
moved input (results/response-pulses-v1), the pairs that are events
(``operators.pairs.pair_events``) left out; ``--ensemble-workers 2`` trains
two members at once, the same members as one at a time. v3 is the same with
the events kept (``--ensemble-event-limit 0``): it was trained before the limit.
v5 leaves the PAA feed out of the inputs (``--ensemble-no-paa-feed``), v6 adds
``--ensemble-pair-time-bins 8``, v7 is v6 trained for ``--ensemble-epochs 20``
(v6's members were still improving at their 10th and last epoch), v8 is v6 with
the dissolved CO2 in the members' state (``--ensemble-extra-states CO2_d``: the
plant's response to aeration and back pressure passes through its inhibition
switch; results/response-ablation-v5); mlp-pensim-v5 is the MLP ensemble so trained (v8's
flags, ``--ensembles mlp --ensemble-version v5``). The LSTM
ensemble (lstm-pensim-v2: v6's config, ``--ensembles lstm --ensemble-hyper
stateful=1``) carries each member's memory through a rollout (``operators.lstm``);
lstm-pensim-v3 is the same trained for ``--ensemble-epochs 20``. v9 is v8's members
trained 3 epochs more from their own weights (``--ensemble-init fno-pensim-v8
--ensemble-epochs 3 --ensemble-lr 5e-4``) with pairs whose moves are held to the
end, over 250-step rollouts from the switch (``--ensemble-hold-steps 250
--ensemble-hold-event-limit 20``; results/response-ablation-v6).

Writes each checkpoint folder (weights, config, card, metrics.json) plus
``cards/README.md`` and ``cards/zoo.json``. Models not rebuilt in a run keep
their ``zoo.json`` entries (and their folders). Every number in the cards
comes from a run of this script.

    python scripts/build_zoo.py [--families fno,mlp,lstm] [--ensembles fno,mlp] [--members 5] [--root DIR]
                                [--out cards] [--ensemble-version v4 --ensemble-pulses --ensemble-workers 2]
                                [--ensemble-epochs 20]
"""
from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

from operators.base import STATES, ModelError, load
from operators.card import write_model_card
from operators.cli import parse_hyper
from operators.data import in_model_channels, load_trajectories
from operators.evaluate import (
    REFERENCE_NOTE,
    benchmark,
    references,
    rollout_metrics,
    simulator_steps_per_s,
    speed,
    transfer,
)
from operators.pairs import PULSES
from operators.train import TrainConfig, train, train_ensemble
from pendata.generate import GenerateConfig, generate
from pendata.variants import make_variant

REPO = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="fno,mlp,lstm", help="v1 single models (empty: keep the published ones)")
    ap.add_argument("--ensembles", default="fno,mlp", help="v2 ensembles (empty: none)")
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--ensemble-batches", type=int, default=1000)
    ap.add_argument("--ensemble-strategy", default="mix-excite")
    ap.add_argument("--ensemble-plant", default="env",
                    help="the plant the ensembles' data runs on (env: the control env's, the PAA loop on)")
    ap.add_argument("--ensemble-threads", type=int, default=1,
                    help="torch threads per ensemble member (1: the machine is shared)")
    ap.add_argument("--ensemble-workers", type=int, default=1,
                    help="ensemble members trained at once, each in its own process (the same members)")
    ap.add_argument("--ensemble-pulses", action="store_true",
                    help="the members also train on one-step pulse pairs (operators.pairs.PULSES)")
    ap.add_argument("--ensemble-event-limit", type=float, default=PULSES["pair_event_limit"],
                    help="with --ensemble-pulses: the pairs beyond this many spreads are events, left out "
                         "(operators.pairs.pair_events); 0: kept, as fno-pensim-v3 was trained")
    ap.add_argument("--ensemble-pair-time-bins", type=int, default=0, metavar="N",
                    help="with --ensemble-pulses: the pairs' loss units per N parts of the batch the pulse falls in "
                         "(operators train --pair-time-bins); 0: one spread over all pairs")
    ap.add_argument("--ensemble-epochs", type=int, default=TrainConfig.epochs,
                    help="training epochs per ensemble member (operators train --epochs)")
    ap.add_argument("--ensemble-hyper", action="append", default=[], metavar="KEY=VALUE",
                    help="a member hyper-parameter, repeatable, as operators train --hyper (e.g. lstm: stateful=1)")
    ap.add_argument("--ensemble-no-paa-feed", action="store_true",
                    help="the members leave the PAA feed out of their inputs and predict it "
                         "(operators train --no-paa-feed)")
    ap.add_argument("--ensemble-extra-states", default="", metavar="CHANNELS",
                    help="dataset channels added to the members' state, comma-separated (operators train "
                         "--extra-states; e.g. CO2_d)")
    ap.add_argument("--ensemble-init", default="", metavar="MODEL",
                    help="each member starts from the weights of this ensemble's member of its seed (operators "
                         "train --init; e.g. fno-pensim-v8)")
    ap.add_argument("--ensemble-lr", type=float, default=TrainConfig.lr,
                    help="the members' learning rate at the start of its cosine schedule (operators train --lr)")
    ap.add_argument("--ensemble-hold-steps", type=int, default=0, metavar="STEPS",
                    help="with --ensemble-pulses: also pairs whose moves are held to the end, over STEPS-step "
                         "rollouts from the switch (operators train --hold-steps)")
    ap.add_argument("--ensemble-hold-event-limit", type=float, default=0.0, metavar="SPREADS",
                    help="with --ensemble-hold-steps: the held moves beyond this many spreads are left out "
                         "(operators train --hold-event-limit); 0: all kept")
    ap.add_argument("--ensemble-pretrain-steps", type=int, default=0, metavar="STEPS",
                    help="the members' one-step optimizer steps before their epochs (operators train "
                         "--pretrain-steps)")
    ap.add_argument("--ensembles-from-cards", action="store_true",
                    help="take the ensembles' weights and benchmark from their folders under --out (a build stopped "
                         "after writing them; training is deterministic) and only recompute their zoo entries")
    ap.add_argument("--retime", action="store_true",
                    help="with --ensembles-from-cards: measure the ensembles' throughput again (run on an idle "
                         "machine) and rewrite their cards")
    ap.add_argument("--root", help="dataset root (default: a temporary folder)")
    ap.add_argument("--out", default=str(REPO / "cards"))
    ap.add_argument("--version", default="v1")
    ap.add_argument("--ensemble-version", default="v2")
    ap.add_argument("--policies", action="store_true",
                    help="publish the seed-0 policies of --agents-results (their runs read from --agents-work, "
                         "trained there unless cached) as policy cards; no world model is built")
    ap.add_argument("--policy-methods", help="with --policies: the published methods to publish (default all: "
                                             "td3, cql, hybrid-fno, hybrid-mlp), or a variant of one as "
                                             "--agents-results names it (cql:moves=Fs:alpha=0.1); others' cards "
                                             "kept")
    ap.add_argument("--policy-version", default="v1", help="with --policies: the cards' version, e.g. "
                                                           "hybrid-fno-pensim-v2")
    ap.add_argument("--agents-results", default=str(REPO / "results" / "agents-v3" / "results.json"),
                    help="the comparison whose settings the published policies are trained with")
    ap.add_argument("--agents-work", default="agents-work", help="scripts/agents.py's run cache")
    ap.add_argument("--readme-only", action="store_true", help="rewrite README.md and every card from zoo.json and the cards' metrics.json (no training)")
    args = ap.parse_args()
    if args.policies:
        return _publish_policies(args)
    if args.readme_only:
        z = json.loads((Path(args.out) / "zoo.json").read_text())
        for r in z["models"]:               # each card again from the metrics its build recorded
            folder = Path(args.out) / r["model"]
            m = json.loads((folder / "metrics.json").read_text())
            write_model_card(folder, load(folder), m["record"], m["metrics"], transfer=m.get("transfer"),
                             references=m.get("references"), name=r["model"])
        _write_readme(Path(args.out), z["dataset"], z["models"], z["references"], z["simulator_steps_per_s"],
                      z.get("policies", []))
        return 0
    if args.retime and not args.ensembles_from_cards:
        print("build_zoo: --retime goes with --ensembles-from-cards", file=sys.stderr)
        return 2
    if args.ensemble_workers < 1:
        print(f"build_zoo: --ensemble-workers must be at least 1 (got {args.ensemble_workers})", file=sys.stderr)
        return 2
    if args.ensemble_pair_time_bins < 0 or (args.ensemble_pair_time_bins and not args.ensemble_pulses):
        print("build_zoo: --ensemble-pair-time-bins takes an integer >= 0 and goes with --ensemble-pulses",
              file=sys.stderr)
        return 2
    if args.ensemble_hold_steps and not args.ensemble_pulses:
        print("build_zoo: --ensemble-hold-steps goes with --ensemble-pulses", file=sys.stderr)
        return 2
    try:
        TrainConfig(**_fine_tuning(args), response_pairs=PULSES["response_pairs"])
    except ModelError as exc:
        print(f"build_zoo: {exc}", file=sys.stderr)
        return 2
    families = [f for f in args.families.split(",") if f]
    ensembles = [f for f in args.ensembles.split(",") if f]
    try:
        hyper = tuple(parse_hyper(h) for h in args.ensemble_hyper)
        for fam in ensembles:                   # every ensemble family takes the members' hyper-parameters
            TrainConfig(family=fam, hyper=hyper)
    except (ValueError, ModelError) as exc:
        print(f"build_zoo: --ensemble-hyper: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="zoo-data-"))

    t0 = time.perf_counter()
    ds = generate(GenerateConfig(batches=100), root).path
    if families:                    # the v1 cards' transfer to other sampling rates
        v6 = make_variant(ds, "resample", root, dt_minutes=6.0).path
        v24 = make_variant(ds, "resample", root, dt_minutes=24.0).path
        print(f"datasets in {time.perf_counter() - t0:.0f} s: {ds}, {v6}, {v24}", flush=True)
    test = load_trajectories(ds, "test")
    sim = simulator_steps_per_s()
    refs = references(ds, test, list(STATES))

    summary = []
    for fam in families:
        name = f"{fam}-pensim-{args.version}"
        model, record = train(ds, TrainConfig(family=fam), log=lambda s, f=fam: print(f"[{f}] {s}", flush=True))
        metrics = benchmark(model, test, name, sim_steps_per_s=sim)
        moved = transfer(model, [v6, ds, v24])
        stage = out / f".{name}.partial"
        shutil.rmtree(stage, ignore_errors=True)
        model.save(stage)
        write_model_card(stage, model, record, metrics, transfer=moved, references=refs, name=name)
        final = out / name
        if final.exists():
            shutil.rmtree(final)
        stage.rename(final)
        size = sum(p.stat().st_size for p in final.iterdir())
        summary.append({"model": name, "family": fam, "params": model.n_params(), "bytes": size,
                        "train_seconds": record["train_seconds"], "epochs_run": record["epochs_run"],
                        "one_step_nrmse": metrics["one_step_nrmse"], "rollout_nrmse": metrics["rollout_nrmse"],
                        "yield_error_pct": metrics["yield_error_pct"],
                        "yield_error_pct_median": metrics["yield_error_pct_median"],
                        "steps_per_s_batch1": metrics["steps_per_s_batch1"],
                        "steps_per_s_batch1024": metrics["steps_per_s_batch1024"],
                        "pensimpy_speedup": metrics["pensimpy_speedup"],
                        "transfer": [{"dt_h": r["dt_h"], "dataset": r["dataset"],
                                      "rollout_nrmse_full": r["rollout_nrmse"]["full"],
                                      "ratio_to_training_rate": r["ratio_to_training_rate"],
                                      "yield_error_pct_median": r["yield_error_pct_median"]} for r in moved]})
        print(f"{name}: {model.n_params():,} parameters, {size / 1e6:.2f} MB, trained in "
              f"{record['train_seconds']:.0f} s", flush=True)
    if ensembles:
        t1 = time.perf_counter()
        env = args.ensemble_plant == "env"
        eds = generate(GenerateConfig(batches=args.ensemble_batches, seed=5 if env else 4,
                                      strategy=args.ensemble_strategy, plant=args.ensemble_plant),
                       root, name="indpensim-excite-env" if env else "indpensim-excite", workers=1).path
        etest = load_trajectories(eds, "test")
        erefs = None if args.ensembles_from_cards else references(eds, etest, list(STATES))
        print(f"ensemble data in {time.perf_counter() - t1:.0f} s: {eds}", flush=True)
    for fam in ensembles:
        name = f"{fam}-pensim-{args.ensemble_version}"
        final = out / name
        if args.ensembles_from_cards:
            model = load(final)
            if model.config.dataset.get("fingerprint") != etest.source["fingerprint"]:
                print(f"build_zoo: {final} was not trained on {etest.source['id']}", file=sys.stderr)
                return 2
            m = json.loads((final / "metrics.json").read_text())
            record, metrics, erefs = m["record"], m["metrics"], m["references"]
            if args.retime:                 # the throughput again, on this (idle) machine; the card rewritten
                metrics |= speed(model, sim)
                stage = out / f".{name}.partial"
                shutil.rmtree(stage, ignore_errors=True)
                shutil.copytree(final, stage)
                write_model_card(stage, model, record, metrics, transfer=m.get("transfer"), references=erefs,
                                 name=name)
                shutil.rmtree(final)
                stage.rename(final)
        else:
            pulses = ({**PULSES, "pair_event_limit": args.ensemble_event_limit,
                       "pair_time_bins": args.ensemble_pair_time_bins} if args.ensemble_pulses else {})
            cfg = TrainConfig(family=fam, threads=args.ensemble_threads, paa_feed=not args.ensemble_no_paa_feed,
                              epochs=args.ensemble_epochs, hyper=hyper,
                              extra_states=tuple(c for c in args.ensemble_extra_states.split(",") if c), **pulses,
                              **_fine_tuning(args))
            model, record = train_ensemble(eds, cfg, members=args.members, workers=args.ensemble_workers,
                                           log=lambda s, f=fam: print(f"[{f} ensemble] {s}", flush=True))
            metrics = benchmark(model, in_model_channels(etest, eds, "test", model.config), name,
                                sim_steps_per_s=sim)   # its own data's held-out test batches
            stage = out / f".{name}.partial"
            shutil.rmtree(stage, ignore_errors=True)
            model.save(stage)
            write_model_card(stage, model, record, metrics, references=erefs, name=name)
            if final.exists():
                shutil.rmtree(final)
            stage.rename(final)
        default = rollout_metrics(model, in_model_channels(test, ds, "test", model.config))  # the v1 models' test
        size = sum(p.stat().st_size for p in final.iterdir())
        e = metrics["ensemble"]
        summary.append({"model": name, "family": fam, "members": model.k, "params": model.n_params(), "bytes": size,
                        "train_seconds": record["train_seconds"], "epochs_run": record["epochs_run"],
                        "training_dataset": model.config.dataset,
                        "paa_feed": bool(model.config.training.get("paa_feed", True)),
                        "extra_states": list(model.config.training.get("extra_states", [])),
                        **{k: model.config.training.get(k, 0) for k in ("response_pairs", "pair_moves", "pair_pulse",
                                                                   "pair_event_limit", "pair_time_bins",
                                                                   "hold_steps", "hold_event_limit",
                                                                   "pretrain_steps")},
                        "init": model.config.training.get("init", ""),
                        "action_rates": int(model.config.hyper.get("member.action_rates", 0)),
                        "one_step_nrmse": metrics["one_step_nrmse"], "rollout_nrmse": metrics["rollout_nrmse"],
                        "yield_error_pct": metrics["yield_error_pct"],
                        "yield_error_pct_median": metrics["yield_error_pct_median"],
                        "members_full_nrmse": [m["rollout_nrmse"]["full"] for m in e["members"]],
                        "members_yield_error_pct_median": [m["yield_error_pct_median"] for m in e["members"]],
                        "test_dataset": etest.source, "test_batches": etest.n_batches, "references": erefs,
                        "default_test_full_nrmse": default["rollout_nrmse"]["full"],
                        "default_test_yield_error_pct_median": default["yield_error_pct_median"],
                        "coverage": e["coverage"], "coverage_raw": e["coverage_raw"],
                        "spread_scale": e["spread_scale"],
                        "steps_per_s_batch1": metrics["steps_per_s_batch1"],
                        "steps_per_s_batch1024": metrics["steps_per_s_batch1024"],
                        "pensimpy_speedup": metrics["pensimpy_speedup"]})
        print(f"{name}: {model.k} members, {model.n_params():,} parameters, trained in "
              f"{record['train_seconds']:.0f} s", flush=True)
    summary = _merge(out, summary)
    dataset = {"id": test.source["id"], "fingerprint": test.source["fingerprint"]}
    policies = _published_policies(out)
    (out / "zoo.json").write_text(json.dumps({"dataset": dataset, "simulator_steps_per_s": sim, "references": refs,
                                              "models": summary, "policies": policies}, indent=2) + "\n")
    _write_readme(out, dataset, summary, refs, sim, policies)
    return 0


def _fine_tuning(args) -> dict:
    """The members' TrainConfig fields of --ensemble-init, --ensemble-lr, --ensemble-hold-steps and
    --ensemble-pretrain-steps."""
    return {"init": args.ensemble_init, "lr": args.ensemble_lr, "hold_steps": args.ensemble_hold_steps,
            "hold_event_limit": args.ensemble_hold_event_limit, "pretrain_steps": args.ensemble_pretrain_steps}


def _published_policies(out: Path) -> list[dict]:
    try:
        old = json.loads((out / "zoo.json").read_text()).get("policies", [])
    except (OSError, ValueError):
        old = []
    return [r for r in old if (out / r["model"]).is_dir()]


def _publish_policies(args) -> int:
    """The seed-0 runs of the comparison's published methods as policy cards, listed in zoo.json and README."""
    sys.path.insert(0, str(REPO / "scripts"))
    import agents

    from policies.train import AgentConfig

    out = Path(args.out)
    try:
        res = json.loads(Path(args.agents_results).read_text())
    except (OSError, ValueError) as exc:
        print(f"build_zoo: --agents-results {args.agents_results}: {exc} (run scripts/agents.py first)",
              file=sys.stderr)
        return 2
    methods = list(agents.PUBLISHED) if args.policy_methods is None else [
        m for m in args.policy_methods.split(",") if m]
    unknown = [m for m in methods if m.split(":")[0] not in agents.PUBLISHED]
    if unknown or not methods:
        print(f"build_zoo: --policy-methods: choose among {', '.join(agents.PUBLISHED)} (got "
              f"{args.policy_methods!r})", file=sys.stderr)
        return 2
    if not re.fullmatch(r"v[0-9]+", args.policy_version):
        print(f"build_zoo: --policy-version must be v followed by a number (got {args.policy_version!r})",
              file=sys.stderr)
        return 2
    missing = [m for m in methods if m not in res["configs"]]
    if missing:
        print(f"build_zoo: --agents-results holds no {', '.join(missing)} run", file=sys.stderr)
        return 2
    names = {m: agents.PUBLISHED[m.split(":")[0]].rsplit("-v", 1)[0] + f"-{args.policy_version}" for m in methods}
    if len(set(names.values())) < len(names):
        print(f"build_zoo: --policy-methods: two of {', '.join(methods)} would be the same card; publish one per "
              "published method and version", file=sys.stderr)
        return 2
    try:
        configs = {m: AgentConfig.from_dict(res["configs"][m]) for m in methods}
    except (ValueError, TypeError) as exc:
        print(f"build_zoo: --agents-results {args.agents_results}: a config it holds is not valid ({exc})",
              file=sys.stderr)
        return 2
    rows = agents.publish(configs, Path(args.agents_work), out, lambda s: print(s, flush=True), names)
    for r in rows:
        r["comparison"] = str(Path(args.agents_results).resolve().relative_to(REPO)
                              if Path(args.agents_results).resolve().is_relative_to(REPO) else args.agents_results)
    z = json.loads((out / "zoo.json").read_text())
    new = {r["model"] for r in rows}
    z["policies"] = [r for r in z.get("policies", []) if r["model"] not in new] + rows
    (out / "zoo.json").write_text(json.dumps(z, indent=2) + "\n")
    _write_readme(out, z["dataset"], z["models"], z["references"], z["simulator_steps_per_s"], z["policies"])
    return 0


def _merge(out: Path, summary: list[dict]) -> list[dict]:
    """This run's entries, with the published entries of models it did not rebuild (v1 first, then the ensembles
    by version, each in family order)."""
    try:
        old = json.loads((out / "zoo.json").read_text())["models"]
    except (OSError, ValueError, KeyError):
        old = []
    built = {r["model"] for r in summary}
    kept = [r for r in old if r["model"] not in built and (out / r["model"]).is_dir()]
    return sorted(kept + summary, key=lambda r: ("members" in r, r["model"].rsplit("-", 1)[-1] if "members" in r
                                                 else "", ["fno", "mlp", "lstm"].index(r["family"])
                                                 if r["family"] in ("fno", "mlp", "lstm") else 9))


def _write_readme(out: Path, dataset: dict, summary: list[dict], refs: list[dict], sim: float,
                  policies: list[dict] | None = None) -> None:
    lines = ["# Model zoo", "", "Written by `python scripts/build_zoo.py`; every figure below comes from a run of it "
             "(a run that rebuilds only some models keeps the others' figures from the run that built them; the "
             "simulator's speed is the latest run's).",
             "", f"Training data: `{dataset['id']}` (the default `pendata generate --batches 100`), fingerprint "
             f"`{dataset['fingerprint']}`. Metrics on its 10 held-out test batches; nRMSE = RMSE / range of the "
             "channel in the test batches; rollouts are open loop over the whole batch (230 h) from its first "
             "hours, under the logged actions.", "",
             "| model | params | trained (s) | full nRMSE X | P | V | median yield error (%) | "
             "6 min / 24 min vs 12 min (P) | batch-steps/s @1024 | x PenSimPy |",
             "|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in (r for r in summary if "members" not in r):
        f = r["rollout_nrmse"]["full"]
        ratios = {round(t["dt_h"] * 60): t["ratio_to_training_rate"]["P"] for t in r.get("transfer", [])}
        lines.append(f"| [{r['model']}]({r['model']}/README.md) | {r['params']:,} | {r['train_seconds']:.0f} | "
                     f"{f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | {r['yield_error_pct_median']:.2f} | "
                     f"{ratios.get(6, float('nan')):.2f} / {ratios.get(24, float('nan')):.2f} | "
                     f"{r['steps_per_s_batch1024']:,.0f} | {r['pensimpy_speedup']:,.0f} |")
    for ref in refs:
        f = ref["rollout_nrmse"]["full"]
        lines.append(f"| {ref['model']} | – | – | {f['X']:.4f} | {f['P']:.4f} | "
                     f"{f['V']:.4f} | {ref['yield_error_pct_median']:.2f} | – | – | – |")
    if refs:
        lines += ["", REFERENCE_NOTE]
    ens = [r for r in summary if "members" in r]
    if ens:
        versions = sorted({r["model"].rsplit("-", 1)[-1] for r in ens})
        lines += ["", f"## Ensembles ({', '.join(versions)})", "",
                  "Each an ensemble of K members (training seeds 0..K-1) trained on "
                  + ", ".join(f"`{r['training_dataset']['id']}`" for r in ens[:1])
                  + " (`--strategy mix-excite --plant env`: half IndPenSim's mix, half plant trials stepping every "
                  "agent input within +-10 %, every batch on the control env's plant, the PAA loop on), one folder "
                  "that loads as one model (`operators.load_pretrained`), its prediction the mean of the members' "
                  "rollouts, its spread their standard deviation times a per-channel factor fitted on its validation "
                  "batches. Scored on the held-out test batches of its own dataset (the plant it is for), the "
                  "mechanistic references on the same batches beside it; the members' range; coverage = fraction "
                  "of true points inside +-2 spreads (full rollout; the members' raw std in brackets); and on the v1 "
                  "models' 10 test batches above (IndPenSim's plant without the PAA loop for recipe and operator "
                  "batches, not the plant the ensemble was trained for). Throughput: batch-steps/s of the whole "
                  "ensemble (every member each step) at batch 1024, members evaluated together. Pulse pairs: the "
                  "members also trained on that many simulated base batches x one-step moves of one input "
                  "(`operators.pairs`, `--ensemble-pulses`), which teach the response to the inputs; events out: the "
                  "pairs whose plant difference passes that many spreads (a controller's switch the move shifted, "
                  "`operators.pairs.pair_events`) were left out. PAA feed: an input of the members, or predicted as "
                  "a state (`--ensemble-no-paa-feed`; on the env plant the loop sets it from the PAA that production "
                  "consumed, so under logged inputs a model that reads it is told about the batch as it rolls out).",
                  "",
                  "| model | K | pulse pairs | PAA feed | params | trained (s; epochs) | test batches | full nRMSE X | P | V | "
                  "median yield error (%) | "
                  "members' P nRMSE (min-max) | coverage X / P / V | v1 test: P nRMSE, yield error (%) | "
                  "batch-steps/s @1024 | x PenSimPy |",
                  "|---|---:|---|---|---:|---:|---|---:|---:|---:|---:|---|---|---|---:|---:|"]
        for r in ens:
            f, c, raw = r["rollout_nrmse"]["full"], r["coverage"]["full"], r["coverage_raw"]["full"]
            mp = [m["P"] for m in r["members_full_nrmse"]]
            pairs = (f"{r['response_pairs']} x {r['pair_moves']}"
                     + (f", events > {r['pair_event_limit']:g} out" if r.get("pair_event_limit") else "")
                     + (f", units per {r['pair_time_bins']} switch-time bins" if r.get("pair_time_bins") else "")
                     + (f"; held moves over {r['hold_steps']} steps" if r.get("hold_steps") else "")
                     + (f", events > {r['hold_event_limit']:g} out" if r.get("hold_event_limit") else "")
                     + (f"; from {r['init']}'s members" if r.get("init") else "")
                     + (f"; {r['pretrain_steps']} one-step steps first" if r.get("pretrain_steps") else "")
                     if r.get("response_pairs") and r.get("pair_pulse") else "–")
            feed = ("input" if r.get("paa_feed", True) else "predicted") + "".join(
                f"; {c} a state" for c in r.get("extra_states", [])) + (
                "; the actions' changes read" if r.get("action_rates") else "")
            lines.append(f"| [{r['model']}]({r['model']}/README.md) | {r['members']} | {pairs} | {feed} | "
                         f"{r['params']:,} | "
                         f"{r['train_seconds']:.0f}; {r['epochs_run']} | {r['test_batches']} of `{r['test_dataset']['id']}` | "
                         f"{f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
                         f"{r['yield_error_pct_median']:.2f} | {min(mp):.4f}-{max(mp):.4f} | "
                         + " / ".join(f"{c[x]:.2f} ({raw[x]:.2f})" for x in ("X", "P", "V"))
                         + f" | {r['default_test_full_nrmse']['P']:.4f}, {r['default_test_yield_error_pct_median']:.2f}"
                         + f" | {r['steps_per_s_batch1024']:,.0f} | {r['pensimpy_speedup']:,.0f} |")
        for ref in ens[0]["references"]:
            f = ref["rollout_nrmse"]["full"]
            lines.append(f"| {ref['model']} | – | – | – | – | – | the same | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
                         f"{ref['yield_error_pct_median']:.2f} | – | – | – | – | – |")
        lines += ["", "How each model responds to every input against the plant, and its action gradient: "
                  "[results/response-v1](../results/response-v1/README.md) (`python scripts/response.py`); an "
                  "ensemble of v3's training config and seeds (trained on another CPU, so its weights differ from "
                  "v3's in their last bits and, through training, its figures a little) beside v1 and v2: "
                  "[results/response-pulses-v1](../results/response-pulses-v1/README.md); v3 and v4 themselves: "
                  "[results/response-events-v1](../results/response-events-v1/README.md)."]
    lines += ["", "One training run per family on 10 test batches does not rank the families: "
              "[results/families-v1](../results/families-v1/README.md) (`python scripts/compare_families.py`) "
              "trains each under three seeds and compares them on 50 further held-out batches."]
    if policies:
        lines += ["", "## Policies", "",
                  "The seed-0 run of a published method in a comparison (`scripts/agents.py`, the one named in "
                  "each row), evaluated on the held-out seeds "
                  f"{policies[0]['eval_seeds'][0]}–{policies[0]['eval_seeds'][-1]} against the recipe on the same "
                  "seeds; lineage: the offline dataset or the world model (and its dataset) it was trained from. "
                  "Code: the fingerprint of the source that trained it (`policies.train.code_fingerprint`; – for the "
                  "runs trained before it was recorded). Load one with `policies.load_pretrained(NAME)`.", "",
                  "| policy | method | comparison | plant batches | yield kg | vs recipe kg (%) | better than recipe on | "
                  "trained from | code |", "|---|---|---|---:|---:|---:|---:|---|---|"]
        for r in policies:
            comp = Path(r["comparison"]).parent
            lin = r["lineage"]
            src = []
            if "offline_dataset" in lin:
                d = lin["offline_dataset"]
                src.append(f"`{d.get('id')}` ({str(d.get('fingerprint', ''))[:12]})")
            if "world_model" in lin:
                w = lin["world_model"]
                src.append(f"`{w['name']}` on `{w['dataset'].get('id')}` ({str(w['dataset'].get('fingerprint', ''))[:12]})")
            code = f"`{r['code']}`" if r.get("code") else "–"
            lines.append(f"| [{r['model']}]({r['model']}/README.md) | {r['method']} | "
                         f"[{comp.name}]({Path('..') / comp}/README.md) | {r['plant_batches']} | "
                         f"{r['yield_kg']:.1f} | {r['gain_kg']:+.1f} ({r['gain_pct']:+.2f} %) | {r['wins']}/{r['n']} | "
                         f"{', '.join(src) or 'the plant only'} | {code} |")
    lines += ["", f"Our compiled simulator on the same machine: {sim:,.0f} batch-steps/s (100 batches, 2 cores).",
              "", "Load one with `operators.load_pretrained(\"fno-pensim-v1\")`.", ""]
    (out / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
