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
        for ax, (c, _label) in zip(axes.ravel(), _FIG_CHANNELS):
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


def write_card(path: Path, did: str, spec, summary: dict, fingerprint: str, files: list[str]) -> None:
    """Write the dataset card README.md (after the data files, whose sizes it records)."""
    present = [s for s in store.SPLITS if f"data/steps-{s}.parquet" in files]
    configs = []
    for cfg, stem, default in (("steps", "steps", True), ("batches", "batches", False)):
        entry = {"config_name": cfg, "data_files": [{"split": s, "path": f"data/{stem}-{s}.parquet"}
                                                    for s in present]}
        if default:
            entry["default"] = True
        configs.append(entry)
    import pyarrow.parquet as pq

    step_schema = pq.read_schema(path.parent / "data" / f"steps-{present[0]}.parquet")
    channels = [{"name": c.name, "unit": c.unit, "kind": c.kind, "description": c.long_name}
                for c in schema.CHANNELS if c.name in step_schema.names]
    meta = {"id": did, "fingerprint": fingerprint, "schema_version": schema.SCHEMA_VERSION,
            "config": spec.config(), "channels": channels}
    if spec.lineage():
        meta["parent"] = spec.lineage()
    front = {
        "pretty_name": f"IndPenSim batches ({did})",
        "license": "mit",
        "tags": ["bioprocess", "fermentation", "penicillin", "indpensim", "process-control", "time-series",
                 "offline-reinforcement-learning", "simulation"],
        "task_categories": ["time-series-forecasting", "reinforcement-learning"],
        "configs": configs,
        "dataset_info": _dataset_info(path.parent, present),
        "pendata": meta,
    }
    rows = summary["rows_per_batch"]
    rows_text = f"{rows} rows each" if isinstance(rows, int) else f"{rows[0]}-{rows[1]} rows each"
    lines = ["---", to_yaml(front), "---", "", f"# {did}", ""]
    lines += [
        f"{summary['batches']} simulated batches of the IndPenSim industrial penicillin fermentation "
        f"(100 m3 fed-batch *Penicillium chrysogenum*, 230 h), {rows_text}. {spec.describe()}",
        "",
        f"Content fingerprint: `{fingerprint}` (a hash of the data values; `pendata verify` re-checks every file).",
        "",
    ]
    if spec.lineage():
        lin = spec.lineage()
        lines += [f"A variant of `{lin['id']}` (fingerprint `{lin['fingerprint']}`), made by "
                  f"`{lin['transform']}`.", ""]
    lines += [
        "## Batches and yield by strategy",
        "",
        "| strategy | batches | failed | yield mean (kg) | std (kg) | min (kg) | max (kg) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for s, d in summary["by_strategy"].items():
        lines.append(f"| {s} | {d['batches']} | {d['failed']} | {_fmt(d['yield_mean_kg'])} | "
                     f"{_fmt(d['yield_std_kg'])} | {_fmt(d['yield_min_kg'])} | {_fmt(d['yield_max_kg'])} |")
    lines.append("")
    lines += spec.card_sections(summary)
    if summary["faults"]:
        from .sim.control import FAULT_NAMES

        lines += ["## Faults", "", "| fault | mode | batches |", "|---:|---|---:|"]
        for f, n in summary["faults"].items():
            lines.append(f"| {f} | {FAULT_NAMES[int(f)]} | {n} |")
        lines.append("")
    lines += ["## Splits", "", "Split by batch (never by row), stratified by strategy.", "",
              "| split | batches | step rows |", "|---|---:|---:|"]
    for s in store.SPLITS:
        lines.append(f"| {s} | {summary['batches_per_split'][s]} | {summary['step_rows'][s]:,} |")
    lines += ["", "## Typical trajectories", "", "![typical trajectories](trajectories.png)", "",
              "## Files", "",
              "- `data/steps-<split>.parquet`: one row per batch and sample (t = 0 first; every row carries "
              "`t_h` and `dt_h`), one row group per batch; the inputs of a row are their mean over the interval "
              "that ends at its time.",
              "- `data/batches-<split>.parquet`: one row per batch: seed, strategy, fault, split, yield, the "
              "recipe actually used (`recipe_json`, its factors on the default, `prbs_json`) and the seeded "
              "initial conditions (`ic_*`).",
              ]
    if "raman.h5" in files:
        lines.append("- `raman.h5`: `intensity[batch, row, wavenumber]` (float32, gzip), `wavenumber`, "
                     "`batch`, `split`.")
    lines += ["- `manifest.json`: config, seeds, package versions, sha256 of every file, fingerprint.", "",
              "## Loading", "", "```python", "import datasets, pendata",
              "steps = datasets.load_dataset(\"path/to/this/folder\")            # steps: train/validation/test",
              "batches = datasets.load_dataset(\"path/to/this/folder\", \"batches\")",
              f"arrays = pendata.arrays(\"{did}\", split=\"train\")              # batches x rows x channels",
              "```", "", "## Columns", "", "| column | unit | kind | description |", "|---|---|---|---|"]
    for c in channels:
        lines.append(f"| `{c['name']}` | {c['unit']} | {c['kind']} | {c['description']} |")
    extra = [n for n in step_schema.names if n not in schema.BY_NAME]
    for n in extra:
        base = schema.BY_NAME.get(n.rsplit("_", 1)[0])
        what = {"hat": "estimate", "std": "estimate standard deviation", "true": "true value (before sensor noise)",
                "smooth": "smoothed estimate", "smoothstd": "smoothed estimate standard deviation"}
        suffix = n.rsplit("_", 1)[-1]
        desc = f"{what.get(suffix, suffix)} of {base.name}" if base else n
        lines.append(f"| `{n}` | {base.unit if base else '-'} | derived | {desc} |")
    lines.append("")
    with store.atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))


def to_yaml(obj, indent: int = 0) -> str:
    """Minimal YAML for the card's front matter (dicts, lists, scalars)."""
    pad = "  " * indent
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if isinstance(v, (dict, list)) and v:
                out.append(f"{pad}{k}:")
                out.append(to_yaml(v, indent + 1))
            else:
                out.append(f"{pad}{k}: {_scalar(v)}")
    elif isinstance(obj, list):
        for v in obj:
            if isinstance(v, dict) and v:
                first, *rest = to_yaml(v, indent + 1).splitlines()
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
