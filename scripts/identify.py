"""In-context identification: how close each world-model family gets to the floor as its history window grows.

A batch's own random parameters (mu_p, mu_x, the kLa constant, the PAA and
nitrogen feed concentrations) and its disturbances so far are in its history;
a model that infers them predicts the rest of the batch better. The floor
(``operators.evaluate.mechanistic_replay``, ``hidden="floor"``) is IndPenSim's
own equations with the batch's true parameters and its true disturbances up
to the window's end, then the mean over fresh futures of the disturbance
process: no model reading that window knows more. The mean-parameter replay
(``hidden="mean"``) is the same equations knowing nothing of the batch.

Each family (``--families``, specs as ``scripts/compare_families.py`` takes
them) is trained with each history window (``--windows``, hours) under each
training seed on the default 100-batch dataset, and rolled out open loop over
whole batches from its window under the logged inputs on the disjoint
held-out dataset (``pendata generate --batches 50 --seed 1``). Writes
``results/identify-v1/`` (``README.md``, ``results.json``), every figure
computed here:

- scored on the points after each model's own window, beside the floor and
  the mean-parameter replay at the same window: full-rollout nRMSE of X, P, V
  and the median final-yield error, the distance to the floor (model minus
  floor, paired by batch, 95 % t-interval) and the share of the gap between
  the mean-parameter replay and the floor that the model closes;
- the same on points common to every window (after the longest), so that
  rows of different windows are scored on the same points.

Datasets and trained checkpoints are cached under ``--root`` (the layout of
``compare_families.py``: a root can be shared) and reused by a rerun.

    python scripts/identify.py [--families fno,mlp,lstm] [--windows 8,24,48] [--seeds 0]
                               [--external-batches 50] [--root DIR] [--out results/identify-v1]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from compare_families import KEY, parse_spec, per_batch, trained

from operators.base import MODEL_INPUTS, STATES, ModelError
from operators.data import load_trajectories
from operators.evaluate import FLOOR_DRAWS, full_rollouts, mechanistic_replay
from operators.train import TrainConfig
from pendata.generate import GenerateConfig, generate
from pendata.schema import BATCH_HOURS, window_points
from pendata.store import atomic_folder
from policies.metrics import paired_interval

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "results" / "identify-v1"
#: the rows that score a prediction: the key channels' full nRMSE and the median |yield error|
METRICS = (*KEY, "yield")


def window_spec(family: str, hours: float) -> str:
    """The compare_families spec of ``family`` with a ``hours`` window (the family's own spec at the default)."""
    return family if hours == TrainConfig().history_hours else f"{family}:history_hours={hours:g}"


def scores(pred: np.ndarray, tr, n_hist: int) -> dict:
    """Per-batch and pooled scores of whole-batch predictions on the points from ``n_hist`` on."""
    pb = per_batch(pred, tr, n_hist, STATES)
    return {"full_nrmse": pb["full_nrmse"], "batch_full_nrmse": pb["batch_full_nrmse"],
            "yield_error_pct_median": pb["yield_error_pct_median"],
            "batch_abs_yield_error": np.abs(pb["yield_error_pct"]).tolist()}


def value(s: dict, metric: str) -> float:
    return s["yield_error_pct_median"] if metric == "yield" else s["full_nrmse"][metric]


def batch_values(s: dict, metric: str) -> np.ndarray:
    return np.asarray(s["batch_abs_yield_error"] if metric == "yield" else s["batch_full_nrmse"][metric])


def gap_closed(model: float, mean: float, floor: float) -> float | None:
    """The share of the gap from the mean-parameter replay down to the floor that a model closes
    (1: at the floor, 0: no better than knowing nothing of the batch, < 0: worse); None without a gap."""
    gap = mean - floor
    return None if not gap > 0 else float((mean - model) / gap)


def paired(a: np.ndarray, b: np.ndarray) -> dict:
    """Mean of a - b over batches with a 95 % t-interval."""
    m, lo, hi = paired_interval(a, b)
    return {"mean_diff": m, "ci95": [lo, hi]}


def parse_windows(text: str) -> list[float]:
    try:
        windows = [float(w) for w in text.split(",")]
    except ValueError:
        raise ValueError(f"--windows must be comma-separated hours (got {text!r})") from None
    if any(not (0 < w < BATCH_HOURS) for w in windows) or len(set(windows)) != len(windows):
        raise ValueError(f"--windows must be distinct hours between 0 and {BATCH_HOURS:g} (got {text!r})")
    return sorted(windows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="fno,mlp,lstm", help="family specs, as compare_families.py takes them")
    ap.add_argument("--windows", default="8,24,48", help="history windows (h)")
    ap.add_argument("--seeds", default="0", help="training seeds")
    ap.add_argument("--external-batches", type=int, default=50,
                    help="batches of the disjoint held-out dataset (pendata generate --seed 1)")
    ap.add_argument("--epochs", type=int, help="override the default training epochs (a quick check)")
    ap.add_argument("--root", help="datasets and trained checkpoints (default: a temporary folder)")
    ap.add_argument("--out", default=str(DEFAULT_OUT))
    args = ap.parse_args(argv)
    try:
        windows = parse_windows(args.windows)
    except ValueError as exc:
        ap.error(str(exc))
    families = args.families.split(",")
    for fam in families:
        try:
            if "history_hours" in parse_spec(fam):
                ap.error(f"--families {fam}: the window is set by --windows")
            TrainConfig(**parse_spec(fam))
        except (ValueError, TypeError, ModelError) as exc:
            ap.error(f"--families {fam}: {exc}")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        ap.error(f"--seeds must be comma-separated integers (got {args.seeds!r})")
    if args.external_batches < 2:
        ap.error("--external-batches must be at least 2")
    if args.epochs is not None and args.epochs < 1:
        ap.error("--epochs must be positive")

    root = Path(args.root).resolve() if args.root else Path(tempfile.mkdtemp(prefix="identify-"))
    t0 = time.perf_counter()
    ds = generate(GenerateConfig(batches=100), root / "datasets").path
    ext_ds = generate(GenerateConfig(batches=args.external_batches, seed=1), root / "datasets").path
    ext = load_trajectories(ext_ds, None)
    n_common = window_points(windows[-1], ext.dt_h)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    log(f"datasets in {time.perf_counter() - t0:.0f} s: {ds}, {ext_ds}")

    refs = {}
    for w in windows:
        n = window_points(w, ext.dt_h)
        refs[f"{w:g}"] = {}
        # the floor once more under other draws of the future disturbances: how much of a difference between
        # two floors is the finite draws' noise
        # and the same equations from the state and parameters a UKF identifies from the window's measurements
        for key, hidden, seed in (("mean", "mean", 0), ("floor", "floor", 0), ("floor_other_draws", "floor", 1),
                                  ("estimated", "estimated", 0)):
            pred = mechanistic_replay(ext_ds, ext, list(STATES), split=None, hidden=hidden, known_h=w, seed=seed)
            refs[f"{w:g}"][key] = {"own": scores(pred, ext, n), "common": scores(pred, ext, n_common)}
        log(f"references at {w:g} h: floor P {refs[f'{w:g}']['floor']['own']['full_nrmse']['P']:.4f}, "
            f"mean parameters P {refs[f'{w:g}']['mean']['own']['full_nrmse']['P']:.4f}")

    runs, ext_by_inputs = [], {tuple(MODEL_INPUTS): ext}
    for fam in families:
        for w in windows:
            for seed in seeds:
                spec = window_spec(fam, w)
                model, secs = trained(spec, seed, ds, root / "models", args.epochs)
                actions = tuple(model.config.actions)       # a known-parameters model reads them as inputs
                if actions not in ext_by_inputs:
                    ext_by_inputs[actions] = load_trajectories(ext_ds, None, actions=actions)
                with torch.no_grad():
                    pred = full_rollouts(model, ext_by_inputs[actions])
                run = {"family": fam, "window_h": w, "seed": seed, "spec": spec, "params": model.n_params(),
                       "train_seconds": secs, "own": scores(pred, ext, window_points(w, ext.dt_h)),
                       "common": scores(pred, ext, n_common)}
                runs.append(run)
                log(f"{spec} s{seed}: trained in {secs:.0f} s; P nRMSE {run['own']['full_nrmse']['P']:.4f} "
                    f"(floor {refs[f'{w:g}']['floor']['own']['full_nrmse']['P']:.4f})")

    summary = summarise(families, windows, runs, refs)
    text = readme(args, families, windows, seeds, ext, ds, summary, refs, runs)
    print(text)
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(
            {"dataset": str(ds.name), "external": ext.source, "windows_h": windows, "seeds": seeds,
             "floor_draws": FLOOR_DRAWS, "runs": runs, "references": refs, "summary": summary}, indent=2) + "\n")
        (tmp / "README.md").write_text(text)
    log(f"wrote {args.out}")
    return 0


def summarise(families, windows, runs, refs) -> dict:
    """Per (family, window) and scoring: the metrics (mean and std over seeds), the distance to the floor
    paired by batch (each batch's error averaged over seeds) and the share of the mean->floor gap closed."""
    out = {}
    for fam in families:
        for w in windows:
            rs = [r for r in runs if r["family"] == fam and r["window_h"] == w]
            cell = {}
            for scoring in ("own", "common"):
                ref = refs[f"{w:g}"]
                fl, mn = ref["floor"][scoring], ref["mean"][scoring]
                c = {}
                for m in METRICS:
                    vals = np.array([value(r[scoring], m) for r in rs])
                    per_batch_mean = np.mean([batch_values(r[scoring], m) for r in rs], axis=0)
                    c[m] = {"mean": float(vals.mean()), "std": float(vals.std(ddof=1)) if vals.size > 1 else 0.0,
                            "floor": value(fl, m), "mean_parameters": value(mn, m),
                            "to_floor": paired(per_batch_mean, batch_values(fl, m)),
                            "gap_closed": gap_closed(float(vals.mean()), value(mn, m), value(fl, m))}
                cell[scoring] = c
            out[f"{fam}@{w:g}"] = cell
    return out


def _ms(m: dict, n_seeds: int) -> str:
    return f"{m['mean']:.4f}" + (f" ± {m['std']:.4f}" if n_seeds > 1 else "")


def _gc(m: dict) -> str:
    return "–" if m["gap_closed"] is None else f"{m['gap_closed']:.2f}"


def _fmt_ci(d: dict, digits: int = 4) -> str:
    return f"{d['mean_diff']:+.{digits}f} [{d['ci95'][0]:+.{digits}f}, {d['ci95'][1]:+.{digits}f}]"


def known_parameters_section(families, windows, summary) -> list[str]:
    """Each family beside its twin handed the batch's true parameters (``known_parameters=1``), if run."""
    pairs = [(f, k) for f in families for k in families if k != f and "known_parameters=1" in k.split(":")
             and [x for x in k.split(":") if x != "known_parameters=1"] == f.split(":")]
    if not pairs:
        return []
    L = ["", "## What knowing the batch's parameters gives", "",
         "A `known_parameters=1` model is handed the batch's true seeded parameters (mu_p, mu_x, the kLa constant, "
         "the PAA and nitrogen feed concentrations; `operators.data.PARAMETERS`) as constant inputs, privileged "
         "information no plant reveals (`TrainConfig.known_parameters`). What it gains over its twin bounds what "
         "inferring them from the window (an estimation head, a longer window, an encoder of the past) could give "
         "that family; what it still misses of the floor is not identification.", "",
         "| family | window | P nRMSE | with the parameters | P gap closed | with the parameters | yield error % | "
         "with the parameters |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for f, k in pairs:
        for w in windows:
            a, b = summary[f"{f}@{w:g}"]["own"], summary[f"{k}@{w:g}"]["own"]
            L.append(f"| {f} | {w:g} h | {a['P']['mean']:.4f} | {b['P']['mean']:.4f} | {_gc(a['P'])} | "
                     f"{_gc(b['P'])} | {a['yield']['mean']:.2f} | {b['yield']['mean']:.2f} |")
    return L


def filter_section(families, windows, summary, refs) -> list[str]:
    """The equations identified in context by the control environment's UKF, beside the families (if run)."""
    if not all("estimated" in refs[f"{w:g}"] for w in windows):
        return []
    L = ["", "## Identified in context by a filter", "",
         "IndPenSim's equations from the state and the four seeded parameters (mu_p, mu_x,max, the kLa constant, "
         "PAA_c) as the control environment's UKF estimates them from the window's measurements alone (online DO2 "
         "and off-gas, the assays of X, P, PAA, NH3 and viscosity as they are reported; `pendata.env.filter_rows`), "
         "the other parameters nominal, no disturbances (`mechanistic_replay(hidden=\"estimated\")`): what "
         "identification reaches when the model has the right structure. Gap closed and the distance to the floor "
         "as above; the families' P gap closed beside it.", "",
         "| window | scoring | X nRMSE | P nRMSE | V nRMSE | yield error % | P to the floor | P gap closed | "
         "yield gap closed | " + " | ".join(f"{f}: P gap closed" for f in families) + " |",
         "|---:|---|---:|---:|---:|---:|---|---:|---:|" + "---:|" * len(families)]
    for w in windows:
        r = refs[f"{w:g}"]
        for scoring in ("own", "common"):
            e, fl, mn = r["estimated"][scoring], r["floor"][scoring], r["mean"][scoring]
            gc = {m: gap_closed(value(e, m), value(mn, m), value(fl, m)) for m in ("P", "yield")}
            L.append(f"| {w:g} h | {scoring} | " + " | ".join(f"{value(e, m):.4f}" for m in KEY)
                     + f" | {value(e, 'yield'):.2f} | "
                     + _fmt_ci(paired(batch_values(e, "P"), batch_values(fl, "P"))) + " | "
                     + " | ".join("–" if gc[m] is None else f"{gc[m]:.2f}" for m in ("P", "yield")) + " | "
                     + " | ".join(_gc(summary[f"{f}@{w:g}"][scoring]["P"]) for f in families) + " |")
    return L


def readme(args, families, windows, seeds, ext, ds, summary, refs, runs) -> str:
    seed_txt = f"training seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"
    L = ["# In-context identification: world models against the floor as the window grows "
         "(written by `scripts/identify.py`)", "",
         f"Each family trained with each history window ({', '.join(f'{w:g}' for w in windows)} h; {seed_txt}; "
         f"otherwise its default training config) on the default dataset `{ds.name}`, and rolled out open loop over "
         f"whole batches from its window under the logged inputs on all {ext.n_batches} batches of "
         f"`{ext.source['id']}` (`pendata generate --batches {ext.n_batches} --seed 1`, simulator seeds disjoint "
         "from the training data's). nRMSE = RMSE / range of the channel in those batches; yield: the median "
         "|final-yield error| (%).", "",
         "*Floor*: IndPenSim's own equations replaying the logged inputs with the batch's true parameters and its "
         f"true disturbances up to the window's end, then the mean over {FLOOR_DRAWS} fresh futures of the "
         "disturbance process (`operators.evaluate.mechanistic_replay`): no model reading that window knows more of "
         "the batch. *Mean parameters*: the same equations with the parameters at their training-set means and no "
         "disturbances, a model of the right structure that knows nothing of the batch. *Gap closed*: (mean "
         "parameters − model) / (mean parameters − floor); 1 is the floor, 0 no better than not knowing the "
         "batch. *To the floor*: model minus floor, paired by batch (each batch's error averaged over training "
         "seeds), mean with a 95 % t-interval over batches.", ""]
    for scoring, title in (("own", "Scored after each model's own window"),
                           ("common", f"Scored on the points common to every window (after {windows[-1]:g} h)")):
        L += [f"## {title}", "",
              "| family | window | X nRMSE | P nRMSE | V nRMSE | yield error % | P: floor | P: mean parameters | "
              "P to the floor | P gap closed | yield: floor | yield gap closed |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|"]
        for fam in families:
            for w in windows:
                c = summary[f"{fam}@{w:g}"][scoring]
                L.append(f"| {fam} | {w:g} h | " + " | ".join(_ms(c[m], len(seeds)) for m in KEY) + " | "
                         f"{c['yield']['mean']:.2f} | {c['P']['floor']:.4f} | {c['P']['mean_parameters']:.4f} | "
                         f"{_fmt_ci(c['P']['to_floor'])} | {_gc(c['P'])} | {c['yield']['floor']:.2f} | "
                         f"{_gc(c['yield'])} |")
        L += ["", "The references at each window (X, P, V nRMSE; yield error %). *Other draws*: the floor once more "
              f"under another {FLOOR_DRAWS} futures of the disturbance process; the difference is the floor "
              "estimate's own noise.", "",
              "| window | floor X | P | V | yield | floor, other draws: P | yield | mean parameters X | P | V | yield |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        fmt = lambda ref, m: f"{value(ref, m):.2f}" if m == "yield" else f"{value(ref, m):.4f}"  # noqa: E731
        for w in windows:
            r = refs[f"{w:g}"]
            fl, alt, mn = r["floor"][scoring], r["floor_other_draws"][scoring], r["mean"][scoring]
            L.append(f"| {w:g} h | " + " | ".join(fmt(fl, m) for m in METRICS) + f" | {fmt(alt, 'P')} | "
                     f"{fmt(alt, 'yield')} | " + " | ".join(fmt(mn, m) for m in METRICS) + " |")
        L.append("")
    L += ["## What the windows change", ""]
    noise = max(abs(value(refs[f"{w:g}"]["floor"]["common"], "P") - value(refs[f"{w:g}"]["floor_other_draws"]["common"], "P"))
                for w in windows)
    for fam in families:
        first, last = (summary[f"{fam}@{w:g}"]["common"] for w in (windows[0], windows[-1]))
        d_model = last["P"]["mean"] - first["P"]["mean"]
        d_floor = last["P"]["floor"] - first["P"]["floor"]
        L.append(f"- {fam}: on the common points, P nRMSE {first['P']['mean']:.4f} with a {windows[0]:g}-h window, "
                 f"{last['P']['mean']:.4f} with {windows[-1]:g} h ({d_model:+.4f}); the floor moves "
                 f"{first['P']['floor']:.4f} → {last['P']['floor']:.4f} ({d_floor:+.4f}; its draws' noise up to "
                 f"{noise:.4f}). Gap closed (own points): "
                 + ", ".join(f"{w:g} h {_gc(summary[f'{fam}@{w:g}']['own']['P'])}" for w in windows) + ".")
    L += known_parameters_section(families, windows, summary)
    L += filter_section(families, windows, summary, refs)
    secs = ", ".join(f"{r['spec']} s{r['seed']} {r['train_seconds']:.0f} s" for r in runs)
    L += ["", f"Training times (2 threads): {secs}.", "",
          f"Command: `python scripts/identify.py --families {args.families} --windows {args.windows} "
          f"--seeds {args.seeds} --external-batches {args.external_batches}"
          + (f" --epochs {args.epochs}" if args.epochs else "") + _out_flag(args.out)
          + f"`; torch {torch.__version__}.", ""]
    return "\n".join(L)


def _out_flag(out: str) -> str:
    """`` --out DIR`` (relative to the repository where it lies inside) unless it is the default folder."""
    path = Path(out).resolve()
    if path == DEFAULT_OUT:
        return ""
    return f" --out {path.relative_to(REPO) if path.is_relative_to(REPO) else path}"


if __name__ == "__main__":
    sys.exit(main())
