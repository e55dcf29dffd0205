"""Model cards: README.md with typed YAML metadata (``model-index``) written from measured metrics."""
from __future__ import annotations

import json
from pathlib import Path

from pendata.card import to_yaml

from .base import WorldModel


def write_model_card(folder: Path, model: WorldModel, record: dict, metrics: dict,
                     transfer: list[dict] | None = None, references: list[dict] | None = None,
                     name: str | None = None) -> None:
    """Write folder/README.md (and metrics.json) for a trained model and its test-split metrics.

    ``transfer``: rollout metrics of the same model on other sampling rates
    (records with ``dt_h``); ``references``: the mechanistic replays
    (``evaluate.references``) on the same test batches; ``name``: the
    model's name (default: the folder's).
    """
    cfg = model.config
    name = name or folder.name
    ens = metrics.get("ensemble")
    fam = getattr(model, "member_family", cfg.family)
    # sorted as config.json stores them, so a card written after training reads as one rewritten from disk
    training, dataset, hyper = (json.loads(json.dumps(d, sort_keys=True)) for d in (cfg.training, cfg.dataset, cfg.hyper))
    full = metrics["rollout_nrmse"]["full"]
    results = [{"name": f"full-rollout nRMSE {c}", "type": "nrmse", "value": round(full[c], 5)} for c in ("X", "P", "V")]
    results += [{"name": f"one-step nRMSE {c}", "type": "nrmse", "value": round(metrics["one_step_nrmse"][c], 6)}
                for c in ("X", "P", "V")]
    results.append({"name": "median final-yield error (%)", "type": "mape",
                    "value": round(metrics["yield_error_pct_median"], 4)})
    if ens:
        results += [{"name": f"full-rollout {c} coverage of +-2 spreads", "type": "coverage",
                     "value": round(ens["coverage"]["full"][c], 4)} for c in ("X", "P", "V")]
    front = {
        "library_name": "pendata",
        "license": "mit",
        "tags": ["world-model", "neural-operator" if fam == "fno" else fam, "indpensim",
                 "penicillin", "bioprocess", "time-series"] + (["ensemble"] if ens else []),
        "datasets": [cfg.dataset.get("id", "")],
        "pendata": {"kind": "world-model", "family": cfg.family, "parameters": model.n_params(), "dataset": dataset,
                    "hyper": hyper, "history_hours": cfg.history_hours, "train_dt_h": cfg.train_dt_h,
                    "states": list(cfg.states), "actions": list(cfg.actions), "training": training,
                    "schema_version": cfg.schema_version},
        "model-index": [{"name": name, "results": [{
            "task": {"type": "time-series-forecasting", "name": "IndPenSim one-step and open-loop prediction"},
            "dataset": {"type": cfg.dataset.get("id", ""), "name": cfg.dataset.get("id", ""), "split": "test",
                        "revision": cfg.dataset.get("fingerprint", "")},
            "metrics": results}]}],
    }
    what = (f"An ensemble of {model.k} {fam.upper()} world models" if ens else f"A {fam.upper()} world model")
    lines = ["---", to_yaml(front), "---", "", f"# {name}", "",
             f"{what} of the IndPenSim penicillin plant ({model.n_params():,} "
             f"parameters): from {cfg.history_hours:g} h of (state, action) history it predicts the state "
             f"after the next interval. Trained on `{cfg.dataset.get('id')}` (fingerprint "
             f"`{cfg.dataset.get('fingerprint')}`), {record['epochs_run']} epochs in "
             f"{record['train_seconds']:.0f} s, best validation loss {record['best_val_loss']:.5f}"
             + (f"; code `{record['code']}` (`pendata.store.source_fingerprint`)." if record.get("code") else "."), "",
             "## Test-split metrics", "", "nRMSE = RMSE / range of the channel in the test batches. Rollouts are "
             "open loop over whole batches from their first hours, under the logged actions.", "",
             "| channel | one-step | 1 h | 10 h | full batch |", "|---|---:|---:|---:|---:|"]
    for c in cfg.states:
        r = metrics["rollout_nrmse"]
        lines.append(f"| {c} | {metrics['one_step_nrmse'][c]:.5f} | {r['1h'][c]:.4f} | {r['10h'][c]:.4f} | "
                     f"{r['full'][c]:.4f} |")
    lines += ["", f"Final-yield error of full rollouts: median |error| {metrics['yield_error_pct_median']:.2f} % "
              f"over {len(metrics['yield_error_pct'])} test batches "
              f"({', '.join(f'{e:+.1f}' for e in metrics['yield_error_pct'])} %).", ""]
    if ens:
        lines += _ensemble_lines(model, metrics, record)
    refs = {r["reference"]: r for r in references or []}
    if refs:
        lines += ["For scale, IndPenSim's own equations replaying the same logged inputs from each batch's true "
                  "initial state:", ""]
        if "mean" in refs:
            rf = refs["mean"]["rollout_nrmse"]["full"]
            lines.append(f"- without the batch's random parameters (mu_p, mu_x, kLa, feed concentrations) and "
                         f"disturbances: full-rollout nRMSE X {rf['X']:.4f}, P {rf['P']:.4f}, V {rf['V']:.4f}, "
                         f"median final-yield error {refs['mean']['yield_error_pct_median']:.2f} %;")
        if "floor" in refs:
            r = refs["floor"]
            rf = r["rollout_nrmse"]["full"]
            lines.append(f"- with the batch's true parameters and its disturbances up to {r['known_h']:g} h, "
                         f"averaged over {r['draws']} futures of the disturbance process: X {rf['X']:.4f}, "
                         f"P {rf['P']:.4f}, V {rf['V']:.4f}, {r['yield_error_pct_median']:.2f} %. No open-loop "
                         "predictor that reads the first hours and the logged inputs knows more: this row estimates the "
                         "floor.")
        lines.append("")
    if transfer:
        base = next((r for r in transfer if abs(r["dt_h"] - cfg.train_dt_h) < 1e-9), None)
        lines += ["## Other sampling rates (no retraining)", "",
                  "| dataset | interval (min) | full nRMSE X | P | V | ratio to training rate X/P/V | "
                  "median yield error (%) |", "|---|---:|---:|---:|---:|---|---:|"]
        for r in transfer:
            f = r["rollout_nrmse"]["full"]
            ratio = ("/".join(f"{f[c] / base['rollout_nrmse']['full'][c]:.2f}" for c in ("X", "P", "V"))
                     if base else "–")
            lines.append(f"| `{r['dataset']}` | {r['dt_h'] * 60:g} | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
                         f"{ratio} | {r['yield_error_pct_median']:.2f} |")
        lines.append("")
    if "steps_per_s_batch1024" in metrics:
        lines += [f"Throughput on this machine's CPU: {metrics['steps_per_s_batch1']:,.0f} steps/s at batch 1, "
                  f"{metrics['steps_per_s_batch1024']:,.0f} batch-steps/s at batch 1024 "
                  f"({metrics['pensimpy_speedup']:,.0f}x PenSimPy's 421).", ""]
    lines += ["## Use", "", "```python", "import operators", f"model = operators.load_pretrained(\"{name}\")",
              "```", "", "## Training config", "", "```json", json.dumps(training, indent=2), "```", ""]
    (folder / "README.md").write_text("\n".join(lines))
    (folder / "metrics.json").write_text(json.dumps({"record": record, "metrics": metrics, "transfer": transfer,
                                                     "references": references}, indent=2))


def _ensemble_lines(model, metrics: dict, record: dict) -> list[str]:
    """The members beside the ensemble (with their training records' epochs and best validation loss), and the
    coverage of its spread."""
    ens = metrics["ensemble"]
    hp = model.config.hyper
    seeds = ", ".join(str(hp[f"seed.{k}"]) for k in range(model.k))
    f = metrics["rollout_nrmse"]["full"]
    lines = ["## The ensemble and its members", "",
             f"Members trained under seeds {seeds}" + (", each on its own bootstrap resample of the training "
                                                      "batches" if hp.get("bootstrap") else " on the same batches")
             + ". The ensemble's prediction is the mean of its members' own rollouts.", "",
             "| model | full nRMSE X | P | V | median yield error (%) | epochs run | best epoch | best validation loss |",
             "|---|---:|---:|---:|---:|---:|---:|---:|",
             f"| ensemble (mean) | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | "
             f"{metrics['yield_error_pct_median']:.2f} | | | |"]
    recs = record.get("members") or [{}] * model.k
    w = model.config.training.get("pair_weight", 0.0) if model.config.training.get("response_pairs") else 0.0

    def best_epoch(r):      # as ``train`` chose it (a record written before it recorded the epoch: from its history)
        return r.get("best_epoch") or min(r["history"], key=lambda h: h["val_loss"] + w * h.get("val_pair_loss", 0))[
            "epoch"]
    for k, (m, r) in enumerate(zip(ens["members"], recs)):
        f = m["rollout_nrmse"]["full"]
        lines.append(f"| member {k} | {f['X']:.4f} | {f['P']:.4f} | {f['V']:.4f} | {m['yield_error_pct_median']:.2f} | "
                     + (f"{r['epochs_run']} | {best_epoch(r)} | {r['best_val_loss']:.4f} |" if r
                        else " | | |"))
    events = [r.get("pair_events") for r in recs]
    if all(events):
        lines += ["", "Response pairs left out as events (a plant difference beyond "
                  f"{model.config.training.get('pair_event_limit', 0):g} spreads, `operators.pairs.pair_events`), "
                  "training + validation pairs: " + ", ".join(f"member {k} {a} + {b}" for k, (a, b)
                                                               in enumerate(events)) + "."]
    sc = ens["spread_scale"]
    lines += ["", "Coverage: the fraction of true test points inside the members' mean +- 2 spreads, a spread "
              "being the members' standard deviation times a per-channel factor fitted on the validation batches "
              f"(so that +-2 spreads hold 95 % of them there; X {sc['X']:.2f}, P {sc['P']:.2f}, V {sc['V']:.2f}); "
              "in brackets the members' raw standard deviation.", "",
              "| horizon | X | P | V |", "|---|---:|---:|---:|"]
    for h, c in ens["coverage"].items():
        raw = ens["coverage_raw"][h]
        lines.append(f"| {h} | " + " | ".join(f"{c[x]:.3f} ({raw[x]:.3f})" for x in ("X", "P", "V")) + " |")
    return lines + [""]
