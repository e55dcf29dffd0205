"""Dataset cards: a README.md with YAML front matter, and a figure of typical trajectories.

The front matter's ``configs`` lets ``datasets.load_dataset(folder)`` read the
folder as it is (config ``steps``, the default, and config ``batches``). Every
number in the card is computed here from the data.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import schema, store
from .strategies import STRATEGIES

_FIG_CHANNELS = (("P", "penicillin P"), ("X", "biomass X"), ("S", "sugar S"), ("V", "volume V"),
                 ("PAA", "PAA"), ("T", "temperature T"), ("pH", "pH"), ("Fs", "sugar feed Fs"))


def figure_batches(batches: pa.Table) -> set[int]:
    """Per strategy, the batch whose yield is the median of its strategy (the figure's batches)."""
    strat = np.asarray(batches.column("strategy").to_pylist())
    y = np.asarray(batches.column("yield_kg"))
    ids = np.asarray(batches.column("batch"))
    out = set()
    for s in STRATEGIES:
        sel = np.nonzero((strat == s) & np.isfinite(y))[0]
        if sel.size:
            order = sel[np.argsort(y[sel], kind="stable")]
            out.add(int(ids[order[(order.size - 1) // 2]]))
    return out


def write_figure(path: Path, rows: dict[int, pa.Table], batches: pa.Table) -> None:
    """A PNG of the typical batch of each strategy (median yield)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    strat = dict(zip(batches.column("batch").to_pylist(), batches.column("strategy").to_pylist()))
    fig, axes = plt.subplots(2, 4, figsize=(14, 6), constrained_layout=True)
    for b in sorted(rows, key=lambda b: STRATEGIES.index(strat[b])):
        t = rows[b].column("t_h").to_numpy()
        for ax, (c, label) in zip(axes.ravel(), _FIG_CHANNELS):
            ax.plot(t, rows[b].column(c).to_numpy(), lw=1, label=f"{strat[b]} (batch {b})")
    for ax, (c, label) in zip(axes.ravel(), _FIG_CHANNELS):
        ax.set_title(f"{label} [{schema.unit(c)}]", fontsize=10)
        ax.set_xlabel("t [h]", fontsize=9)
        ax.tick_params(labelsize=8)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Typical batches: the median-yield batch of each strategy", fontsize=11)
    with store.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)


def _fmt(v, digits=1) -> str:
    return "-" if v is None else f"{v:,.{digits}f}"


def _features(table_path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    names = {"double": "float64", "int64": "int64", "int8": "int8", "string": "string", "bool": "bool"}
    return [{"name": f.name, "dtype": names[str(f.type)]} for f in pq.read_schema(table_path)]


def _dataset_info(folder: Path, present: list[str]) -> list[dict]:
    # split sizes make datasets' cache key specific to this content (it hashes the card, not the files)
    import pyarrow.parquet as pq

    infos = []
    for cfg in ("steps", "batches"):
        splits = []
        for s in present:
            p = folder / "data" / f"{cfg}-{s}.parquet"
            splits.append({"name": s, "num_bytes": p.stat().st_size, "num_examples": pq.read_metadata(p).num_rows})
        infos.append({"config_name": cfg, "features": _features(folder / "data" / f"{cfg}-{present[0]}.parquet"),
                      "splits": splits, "dataset_size": sum(x["num_bytes"] for x in splits)})
    return infos


def write_card(path: Path, did: str, config, summary: dict, fingerprint: str, files: list[str],
               t_sim: float | None = None) -> None:
    """Write the dataset card README.md (after the data files, whose sizes it records)."""
    present = [s for s in store.SPLITS if f"data/steps-{s}.parquet" in files]
    configs = []
    for cfg, stem, default in (("steps", "steps", True), ("batches", "batches", False)):
        entry = {"config_name": cfg, "data_files": [{"split": s, "path": f"data/{stem}-{s}.parquet"}
                                                    for s in present]}
        if default:
            entry["default"] = True
        configs.append(entry)
    features = [{"name": c.name, "unit": c.unit, "kind": c.kind, "description": c.long_name}
                for c in schema.CHANNELS]
    front = {
        "pretty_name": f"IndPenSim batches ({did})",
        "license": "mit",
        "tags": ["bioprocess", "fermentation", "penicillin", "indpensim", "process-control", "time-series",
                 "offline-reinforcement-learning", "simulation"],
        "task_categories": ["time-series-forecasting", "reinforcement-learning"],
        "configs": configs,
        "dataset_info": _dataset_info(path.parent, present),
        "pendata": {"id": did, "fingerprint": fingerprint, "schema_version": schema.SCHEMA_VERSION,
                    "generator_config": config.to_dict(), "channels": features},
    }
    lines = ["---", _yaml(front), "---", "", f"# {did}", ""]
    lines += [
        f"{summary['batches']} simulated batches of the IndPenSim industrial penicillin fermentation "
        f"(100 m3 fed-batch *Penicillium chrysogenum*), {summary['rows_per_batch']} rows each "
        f"(t = 0 and every {config.dt_minutes:g} min to 230 h). Generated by `pendata generate` "
        f"({config.generator}) with strategy `{config.strategy}`, seed {config.seed}"
        f"{', with Raman spectra' if config.raman else ''}.",
        "",
        f"Content fingerprint: `{fingerprint}` (a hash of the data values; `pendata verify` re-checks every file).",
        "",
        "## Batches and yield by strategy",
        "",
        "| strategy | batches | failed | yield mean (kg) | std (kg) | min (kg) | max (kg) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for s, d in summary["by_strategy"].items():
        lines.append(f"| {s} | {d['batches']} | {d['failed']} | {_fmt(d['yield_mean_kg'])} | "
                     f"{_fmt(d['yield_std_kg'])} | {_fmt(d['yield_min_kg'])} | {_fmt(d['yield_max_kg'])} |")
    lines += ["", "Strategies: `recipe` (IndPenSim's default recipe, PAA from the recipe); `operator` (every "
              "recipe set-point scaled by a factor in [0.9, 1.1], sugar and PAA feeds held after 95 h and "
              "stepped by a pseudo-random binary signal every 20 h from 120 h); `apc` (PAA fed back to "
              "1200 mg/L by IndPenSim's PAT loop, from a Raman PLS estimate when spectra are generated, else "
              "from the model's PAA); `fault` (default recipe under one of PenSimPy's fault modes 1-8).", ""]
    if summary["faults"]:
        from .sim.control import FAULT_NAMES

        lines += ["## Faults", "", "| fault | mode | batches |", "|---:|---|---:|"]
        for f, n in summary["faults"].items():
            lines.append(f"| {f} | {FAULT_NAMES[int(f)]} | {n} |")
        lines.append("")
    if summary.get("raman_paa_calibration_rmse") is not None:
        lines += [f"Raman PAA calibration (PLS, 6 components, on seeded calibration batches): RMSE "
                  f"{summary['raman_paa_calibration_rmse']:.1f} mg/L on a held-out calibration batch.", ""]
    lines += ["## Splits", "", "Split by batch (never by row), stratified by strategy.", "",
              "| split | batches | step rows |", "|---|---:|---:|"]
    for s in store.SPLITS:
        lines.append(f"| {s} | {summary['batches_per_split'][s]} | {summary['step_rows'][s]:,} |")
    lines += ["", "## Typical trajectories", "", "![typical trajectories](trajectories.png)", "",
              "## Files", "",
              "- `data/steps-<split>.parquet`: one row per batch and control step (row k: the state after "
              "step k, t = 0 first), one row group per batch; the inputs of a row are those held over the step "
              "that ends at its time.",
              "- `data/batches-<split>.parquet`: one row per batch: seed, strategy, fault, split, yield, the "
              "recipe actually used (`recipe_json`, its factors on the default, `prbs_json`) and the seeded "
              "initial conditions (`ic_*`).",
              ]
    if config.raman:
        lines.append("- `raman.h5`: `intensity[batch, row, wavenumber]` (float32, gzip), `wavenumber`, "
                     "`batch`, `split`.")
    lines += ["- `manifest.json`: config, seeds, package versions, sha256 of every file, fingerprint.", "",
              "## Loading", "", "```python", "import datasets, pendata",
              "steps = datasets.load_dataset(\"path/to/this/folder\")            # steps: train/validation/test",
              "batches = datasets.load_dataset(\"path/to/this/folder\", \"batches\")",
              f"arrays = pendata.arrays(\"{did}\", split=\"train\")              # batches x steps x channels",
              "```", "", "## Columns", "", "| column | unit | kind | description |", "|---|---|---|---|"]
    for c in schema.CHANNELS:
        lines.append(f"| `{c.name}` | {c.unit} | {c.kind} | {c.long_name} |")
    lines.append("")
    with store.atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))


def _yaml(obj, indent: int = 0) -> str:
    """Minimal YAML for the card's front matter (dicts, lists, scalars)."""
    pad = "  " * indent
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, (dict, list)) and v:
                out.append(f"{pad}{k}:")
                out.append(_yaml(v, indent + 1))
            else:
                out.append(f"{pad}{k}: {_scalar(v)}")
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, dict) and v:
                first, *rest = _yaml(v, indent + 1).splitlines()
                out.append(f"{pad}- {first.strip()}")
                out.extend(rest)
            else:
                out.append(f"{pad}- {_scalar(v)}")
    return "\n".join(out)


def _scalar(v) -> str:
    if isinstance(v, bool) or v is None:
        return json.dumps(v)
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v)
    return json.dumps(str(v))
