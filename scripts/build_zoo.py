"""Train and publish the world-model zoo: cards/fno-pensim-v1, cards/mlp-pensim-v1, cards/lstm-pensim-v1.

Generates the default dataset (``pendata generate --batches 100``, seed 0) and
its 6-min (re-simulated) and 24-min (decimated) variants, trains each family
with its default training config, benchmarks it on the held-out test batches
(the mechanistic information floor beside it), evaluates it without
retraining at 6 and 24 min, and writes each checkpoint folder (weights,
config, card, metrics.json) plus ``cards/README.md`` and ``cards/zoo.json``.
Every number in the cards comes from this run.

    python scripts/build_zoo.py [--families fno,mlp,lstm] [--root DIR] [--out cards]
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from operators.base import STATES
from operators.card import write_model_card
from operators.data import load_trajectories
from operators.evaluate import REFERENCE_NOTE, benchmark, references, simulator_steps_per_s, transfer
from operators.train import TrainConfig, train
from pendata.generate import GenerateConfig, generate
from pendata.variants import make_variant

REPO = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--families", default="fno,mlp,lstm")
    ap.add_argument("--root", help="dataset root (default: a temporary folder)")
    ap.add_argument("--out", default=str(REPO / "cards"))
    ap.add_argument("--version", default="v1")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="zoo-data-"))

    t0 = time.perf_counter()
    ds = generate(GenerateConfig(batches=100), root).path
    v6 = make_variant(ds, "resample", root, dt_minutes=6.0).path
    v24 = make_variant(ds, "resample", root, dt_minutes=24.0).path
    print(f"datasets in {time.perf_counter() - t0:.0f} s: {ds}, {v6}, {v24}", flush=True)
    test = load_trajectories(ds, "test")
    sim = simulator_steps_per_s()
    refs = references(ds, test, list(STATES))

    summary = []
    for fam in args.families.split(","):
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
    dataset = {"id": test.source["id"], "fingerprint": test.source["fingerprint"]}
    (out / "zoo.json").write_text(json.dumps({"dataset": dataset, "simulator_steps_per_s": sim,
                                              "references": refs, "models": summary}, indent=2) + "\n")
    _write_readme(out, dataset, summary, refs, sim)
    return 0


def _write_readme(out: Path, dataset: dict, summary: list[dict], refs: list[dict], sim: float) -> None:
    lines = ["# Model zoo", "", "Written by `python scripts/build_zoo.py`; every figure below comes from that run.",
             "", f"Training data: `{dataset['id']}` (the default `pendata generate --batches 100`), fingerprint "
             f"`{dataset['fingerprint']}`. Metrics on its 10 held-out test batches; nRMSE = RMSE / range of the "
             "channel in the test batches; rollouts are open loop over the whole batch (230 h) from its first "
             "hours, under the logged actions.", "",
             "| model | params | trained (s) | full nRMSE X | P | V | median yield error (%) | "
             "6 min / 24 min vs 12 min (P) | batch-steps/s @1024 | x PenSimPy |",
             "|---|---:|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in summary:
        f = r["rollout_nrmse"]["full"]
        ratios = {round(t["dt_h"] * 60): t["ratio_to_training_rate"]["P"] for t in r["transfer"]}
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
    lines += ["", "One training run per family on 10 test batches does not rank the families: "
              "[results/families-v1](../results/families-v1/README.md) (`python scripts/compare_families.py`) "
              "trains each under three seeds and compares them on 50 further held-out batches."]
    lines += ["", f"Our compiled simulator on the same machine: {sim:,.0f} batch-steps/s (100 batches, 2 cores).",
              "", "Load one with `operators.load_pretrained(\"fno-pensim-v1\")`.", ""]
    (out / "README.md").write_text("\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
