"""Seed-replicated comparison of the world-model families (FNO, MLP, LSTM) on many held-out batches.

The zoo's cards compare one training run per family on the default dataset's
10 test batches; two runs of one family can differ by as much as two
families do. This script trains every family under several seeds with its
default training config (``operators train`` defaults, on the default
100-batch dataset), evaluates every run by full-batch open-loop rollouts on
a second, disjoint dataset (``pendata generate --seed 1``, its batches all
held out) and on the default test split, and writes
``results/families-v1/``: ``results.json`` (every run's metrics and
per-batch errors) and ``README.md`` (the tables, written here):

- per family, mean ± std over seeds of full-rollout nRMSE of X, P, V and of
  the median final-yield error, next to IndPenSim's own equations replaying
  the same batches (``operators.evaluate.references``: with mean parameters,
  and the floor, with each batch's true parameters and its disturbances
  over the history window);
- a paired comparison by batch (each family's per-batch error averaged over
  its seeds; FNO minus the other family, mean with a 95 % t-interval over
  batches, and on how many batches the FNO is better);
- how the error grows with the rollout horizon (pointwise nRMSE at given
  culture times), which separates short-horizon accuracy from drift;
- each run's predicted yield change for a sugar feed 10 % above the recipe
  against the plant's (``operators.evaluate.action_response``): what an MPC
  or a model-based actor loss relies on.

The datasets and the trained checkpoints are kept under ``--root`` (``datasets/``,
``models/<spec>-s<seed>-e<epochs>``)
and reused by a rerun with the same root.

    python scripts/compare_families.py [--families fno,mlp,lstm] [--seeds 0,1,2] [--external-batches 50]
                                       [--root DIR] [--out results/families-v1]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from operators.base import STATES, ModelError, load
from operators.cli import parse_hyper
from operators.data import load_trajectories
from operators.evaluate import (
    REFERENCE_NOTE,
    action_response,
    channel_range,
    full_rollouts,
    n_history,
    references,
    yield_errors,
)
from operators.registry import FAMILIES
from operators.train import TrainConfig, same_training, train
from pendata.generate import GenerateConfig, generate
from pendata.parallel import BACKENDS, BackendError, check_backend, run_jobs, set_threads
from pendata.store import atomic_folder

REPO = Path(__file__).resolve().parent.parent
KEY = ("X", "P", "V")
#: culture times (h) of the horizon profile
PROFILE_H = (24, 48, 96, 144, 192, 230)
#: recipe batches for the action-response check (the control comparison's held-out seeds)
RESPONSE_SEEDS = tuple(range(101, 111))


def per_batch(pred: np.ndarray, tr, n_hist: int, names) -> dict:
    """Per-batch full-rollout nRMSE of the key channels, pointwise nRMSE at PROFILE_H, yield errors."""
    rng_ = channel_range(tr)
    idx = [list(names).index(c) for c in KEY]
    err = (pred[:, n_hist:, idx] - tr.states[:, n_hist:, idx]) / rng_[idx]
    full = np.sqrt(np.mean(err ** 2, axis=1))                                   # (B, 3)
    prof = {}
    for h in PROFILE_H:
        k = min(int(round(h / tr.dt_h)), tr.t.shape[1] - 1)
        e = (pred[:, k, idx] - tr.states[:, k, idx]) / rng_[idx]
        prof[str(h)] = dict(zip(KEY, np.sqrt(np.mean(e ** 2, axis=0)).tolist()))
    ye = yield_errors(pred, tr, names)
    pooled = np.sqrt(np.mean(err.reshape(-1, len(KEY)) ** 2, axis=0))
    return {"full_nrmse": dict(zip(KEY, pooled.tolist())),
            "batch_full_nrmse": {c: full[:, j].tolist() for j, c in enumerate(KEY)},
            "profile_nrmse": prof, **ye}


def evaluate(model, sets: dict) -> dict:
    out = {}
    for name, tr in sets.items():
        with torch.no_grad():
            pred = full_rollouts(model, tr)
        out[name] = per_batch(pred, tr, n_history(model, tr), model.config.states)
    return out


def parse_spec(spec: str) -> dict:
    """``fno`` or ``fno:pad=zero:epochs=20`` -> TrainConfig fields (other keys go to ``hyper``)."""
    family, *pairs = spec.split(":")
    fields, hyper = {"family": family}, []
    names = {f.name for f in dataclasses.fields(TrainConfig)} - {"family", "hyper", "seed"}
    for pair in pairs:
        key, value = parse_hyper(pair)
        if key in names:
            fields[key] = value
        else:
            hyper.append((key, value))
    return {**fields, "hyper": tuple(hyper)}


def trained(spec: str, seed: int, ds: Path, models: Path, epochs: int | None = None) -> tuple[object, float]:
    """A model of `spec` trained under `seed` (reused from `models` if a run left it there)."""
    cfg = TrainConfig(**{**parse_spec(spec), "seed": seed, **({"epochs": epochs} if epochs else {})})
    folder = models / f"{spec.replace(':', '_').replace('=', '-')}-s{seed}-e{cfg.epochs}"
    if (folder / "record.json").exists():
        try:
            model = load(folder)
            if _same_run(model, cfg):
                return model, json.loads((folder / "record.json").read_text())["train_seconds"]
        except (ModelError, ValueError, KeyError):
            pass
    model, record = train(ds, cfg, log=lambda s: print(f"[{spec} s{seed}] {s}", file=sys.stderr, flush=True))
    with atomic_folder(folder, replace=True) as tmp:
        model.save(tmp)
        (tmp / "record.json").write_text(json.dumps(record, indent=2) + "\n")
    return model, record["train_seconds"]


def family_job(fam: str, seed: int, ds: Path, models: Path, epochs: int | None, sets: dict, threads: int) -> dict:
    """One (family, seed) run: trained (or read back from ``models``), evaluated on ``sets`` and by its
    sugar-feed response; a job of ``pendata.parallel.run_jobs`` (local or a Ray task), its evaluation on
    ``threads`` torch threads wherever it runs."""
    set_threads(threads)
    model, secs = trained(fam, seed, ds, models, epochs)
    return {"family": fam, "seed": seed, "params": model.n_params(), "train_seconds": secs,
            **evaluate(model, sets), "action_response": action_response(model, RESPONSE_SEEDS)}


def _same_run(model, cfg: TrainConfig) -> bool:
    """Whether a cached checkpoint was trained with cfg (hyper-parameters compared as resolved)."""
    return (same_training({**model.config.training, "hyper": []}, dataclasses.replace(cfg, hyper=()))
            and model.hyper == {**FAMILIES[cfg.family].defaults, **dict(cfg.hyper)})


def _ms(vals) -> str:
    v = np.asarray(vals, dtype=float)
    return f"{v.mean():.4f} ± {v.std(ddof=1):.4f}" if v.size > 1 else f"{v.mean():.4f}"


def _paired(a: np.ndarray, b: np.ndarray) -> dict:
    d = a - b
    n = d.size
    half = stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan")
    return {"mean_diff": float(d.mean()), "ci95": [float(d.mean() - half), float(d.mean() + half)],
            "fno_better": int(np.sum(d < 0)), "n": int(n), "p_wilcoxon": float(stats.wilcoxon(d).pvalue) if n > 5 else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="fno,mlp,lstm",
                    help="family specs: fno, mlp, lstm, or a variant such as fno:pad=zero:epochs=20 (training-config fields or model hyper-parameters)")
    ap.add_argument("--seeds", default="0,1,2", help="training seeds")
    ap.add_argument("--external-batches", type=int, default=50,
                    help="batches of the disjoint held-out dataset (pendata generate --seed 1)")
    ap.add_argument("--epochs", type=int, help="override the default training epochs (a quick check)")
    ap.add_argument("--root", help="datasets and trained checkpoints (default: a temporary folder)")
    ap.add_argument("--out", default=str(REPO / "results" / "families-v1"))
    ap.add_argument("--backend", default="local", choices=BACKENDS,
                    help="train and evaluate the (family, seed) runs one after another here, or as Ray tasks")
    ap.add_argument("--address", help="a running Ray cluster's address (with --backend ray; --root must be on a "
                                      "filesystem every node sees)")
    args = ap.parse_args(argv)
    try:
        check_backend(args.backend, args.address)
    except BackendError as exc:
        ap.error(str(exc))
    families = args.families.split(",")
    for spec in families:
        try:
            TrainConfig(**parse_spec(spec))
        except (ValueError, TypeError) as exc:
            ap.error(f"--families {spec}: {exc}")
    if "fno" not in families:
        ap.error("--families must include fno (the comparison is FNO against the others)")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers (got {args.seeds!r})")
    if args.external_batches < 2:
        ap.error("--external-batches must be at least 2")
    root = Path(args.root).resolve() if args.root else Path(tempfile.mkdtemp(prefix="families-"))
    t0 = time.perf_counter()
    ds = generate(GenerateConfig(batches=100), root / "datasets").path
    ext = generate(GenerateConfig(batches=args.external_batches, seed=1), root / "datasets").path
    sets = {"external": load_trajectories(ext, None), "test": load_trajectories(ds, "test")}
    refs = {"external": references(ext, sets["external"], list(STATES), split=None),
            "test": references(ds, sets["test"], list(STATES))}
    print(f"datasets in {time.perf_counter() - t0:.0f} s: {ds}, {ext}", file=sys.stderr, flush=True)

    calls = [(fam, seed, ds, root / "models", args.epochs, sets, torch.get_num_threads())
             for fam in families for seed in seeds]
    runs = run_jobs(family_job, calls, args.backend, args.address, num_cpus=TrainConfig().threads)
    for r in runs:
        e = r["external"]
        print(f"{r['family']} s{r['seed']}: external full nRMSE " + " ".join(f"{c} {e['full_nrmse'][c]:.4f}" for c in KEY)
              + f", median yield error {e['yield_error_pct_median']:.2f} %", file=sys.stderr, flush=True)

    summary, paired = {}, {}
    for name in sets:
        summary[name], paired[name] = {}, {}
        for fam in families:
            rs = [r[name] for r in runs if r["family"] == fam]
            summary[name][fam] = {
                "full_nrmse": {c: [r["full_nrmse"][c] for r in rs] for c in KEY},
                "yield_error_pct_median": [r["yield_error_pct_median"] for r in rs],
                "batch_full_nrmse": {c: np.mean([r["batch_full_nrmse"][c] for r in rs], axis=0).tolist() for c in KEY},
                "batch_abs_yield_error": np.mean([np.abs(r["yield_error_pct"]) for r in rs], axis=0).tolist(),
                "profile_nrmse": {h: {c: float(np.mean([r["profile_nrmse"][h][c] for r in rs])) for c in KEY}
                                  for h in map(str, PROFILE_H)}}
        f = summary[name]["fno"]
        for fam in families:
            if fam == "fno":
                continue
            o = summary[name][fam]
            paired[name][fam] = {**{c: _paired(np.array(f["batch_full_nrmse"][c]), np.array(o["batch_full_nrmse"][c]))
                                    for c in KEY},
                                 "abs_yield_error_pct": _paired(np.array(f["batch_abs_yield_error"]),
                                                                np.array(o["batch_abs_yield_error"]))}

    text = _readme(args, families, seeds, sets, runs, summary, paired, refs, ds, ext)
    print(text)
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(
            {"datasets": {k: tr.source for k, tr in sets.items()}, "seeds": seeds, "runs": runs,
             "summary": summary, "paired": paired, "references": refs}, indent=2) + "\n")
        (tmp / "README.md").write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


def _readme(args, families, seeds, sets, runs, summary, paired, refs, ds, ext) -> str:
    ext_tr, test_tr = sets["external"], sets["test"]
    secs = {fam: np.nanmean([r["train_seconds"] for r in runs if r["family"] == fam]) for fam in families}
    params = {fam: next(r["params"] for r in runs if r["family"] == fam) for fam in families}
    L = ["# World-model families, seed-replicated (written by `scripts/compare_families.py`)", "",
         f"Each family trained {len(seeds)} times (seeds {', '.join(map(str, seeds))}) with its default training "
         f"config (a variant such as `fno:pad=zero` with the overrides it names) on `{test_tr.source['id']}` (fingerprint `{test_tr.source['fingerprint'][:12]}…`). Evaluated by "
         "open-loop rollouts over whole batches (230 h) from their first hours under the logged actions on "
         f"**external**: all {ext_tr.n_batches} batches of `{ext_tr.source['id']}` (`pendata generate --batches "
         f"{ext_tr.n_batches} --seed 1`, simulator seeds disjoint from the training data's), and on **test**: the "
         f"default dataset's {test_tr.n_batches} test batches (the cards' figures). nRMSE = RMSE / range of the "
         "channel in those batches. Mean ± std over training seeds. The families' default hyper-parameters: "
         + "; ".join(f"{f}: " + ", ".join(f"{k}={v}" for k, v in FAMILIES[f].defaults.items())
                     for f in sorted({parse_spec(s)["family"] for s in families})) + ".", ""]
    for name, tr in (("external", ext_tr), ("test", test_tr)):
        L += [f"## {name} ({tr.n_batches} batches)", "",
              "| model | params | trained (s) | full nRMSE X | P | V | median yield error (%) |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        for fam in families:
            s = summary[name][fam]
            L.append(f"| {fam} | {params[fam]:,} | {secs[fam]:.0f} | " + " | ".join(_ms(s["full_nrmse"][c]) for c in KEY)
                     + f" | {np.mean(s['yield_error_pct_median']):.2f} ± {np.std(s['yield_error_pct_median'], ddof=1) if len(seeds) > 1 else 0:.2f} |")
        for ref in refs.get(name, []):
            f = ref["rollout_nrmse"]["full"]
            L.append(f"| {ref['model']} | – | – | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
                     f"{ref['yield_error_pct_median']:.2f} |")
        if refs.get(name):
            L += ["", REFERENCE_NOTE]
        L += ["", "Paired by batch (each family's per-batch full-rollout nRMSE averaged over its seeds; FNO minus "
              "the other; 95 % t-interval over batches; Wilcoxon signed-rank p):", "",
              "| FNO vs | channel | mean difference | 95 % interval | FNO better on | p |", "|---|---|---:|---|---:|---:|"]
        for fam, d in paired[name].items():
            for c in (*KEY, "abs_yield_error_pct"):
                x = d[c]
                label = "abs. yield error (pp)" if c == "abs_yield_error_pct" else c
                p = "–" if x["p_wilcoxon"] is None else f"{x['p_wilcoxon']:.3g}"
                L.append(f"| {fam} | {label} | {x['mean_diff']:+.4f} | [{x['ci95'][0]:+.4f}, {x['ci95'][1]:+.4f}] | "
                         f"{x['fno_better']}/{x['n']} | {p} |")
        L += ["", "Error growth with the horizon (pointwise nRMSE of P at culture time t, mean over seeds):", "",
              "| model | " + " | ".join(f"{h} h" for h in PROFILE_H) + " |", "|---|" + "---:|" * len(PROFILE_H)]
        for fam in families:
            pr = summary[name][fam]["profile_nrmse"]
            L.append(f"| {fam} | " + " | ".join(f"{pr[str(h)]['P']:.4f}" for h in PROFILE_H) + " |")
        L.append("")
    ar = [r["action_response"] for r in runs]
    L += ["## Response to an input change", "",
          f"Recipe batches of seeds {RESPONSE_SEEDS[0]}–{RESPONSE_SEEDS[-1]}, run twice on the simulator: as they are, "
          f"and with {ar[0]['channel']} ×{ar[0]['factor']:g} after the model's history window (the plant's loops "
          "reacting). Each model rolls both out open loop from the shared window under each run's inputs "
          "(`operators.evaluate.action_response`). What a planner relies on, and what open-loop error under "
          "logged actions does not measure.", "",
          "| model | true yield change kg (mean over batches) | predicted, per training seed | mean ± std over seeds | "
          "sign right on |", "|---|---:|---|---:|---:|"]
    for fam in families:
        rs = [r["action_response"] for r in runs if r["family"] == fam]
        preds = np.array([r["pred_mean_kg"] for r in rs])
        sd = f" ± {preds.std(ddof=1):.1f}" if preds.size > 1 else ""
        L.append(f"| {fam} | {rs[0]['true_mean_kg']:+.1f} | {', '.join(f'{p:+.1f}' for p in preds)} | "
                 f"{preds.mean():+.1f}{sd} | {np.mean([r['sign_agreement'] for r in rs]) * 100:.0f} % |")
    L.append("")
    L += [f"Command: `python scripts/compare_families.py --families {args.families} --seeds {args.seeds} "
          f"--external-batches {args.external_batches}"
          + (f" --epochs {args.epochs}" if args.epochs else "") + f"`; torch {torch.__version__}.", ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
