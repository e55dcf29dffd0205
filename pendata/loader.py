"""Loading datasets: Hugging Face ``datasets`` objects and dense arrays for training code."""
from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import schema, store


def _split_files(folder: Path, stem: str, split: str | None) -> list[tuple[str, Path]]:
    splits = store.SPLITS if split is None else (split,)
    if split is not None and split not in store.SPLITS:
        raise store.StoreError(f"unknown split {split!r} (choose {', '.join(store.SPLITS)})")
    return [(s, folder / "data" / f"{stem}-{s}.parquet") for s in splits
            if (folder / "data" / f"{stem}-{s}.parquet").exists()]


def load(id_or_path: str | Path, split: str | None = None, config: str = "steps", root: str | Path | None = None):
    """A dataset as ``datasets.Dataset`` (one split) or ``datasets.DatasetDict`` (split=None).

    ``config`` is ``steps`` (per-step rows) or ``batches`` (per-batch table).
    It is ``datasets.load_dataset`` on the folder, which its card describes.
    The files it reads are checked against the manifest first, and the
    ``datasets`` cache is keyed on their hashes: ``datasets`` keys its own cache
    on the card, so a file changed in place would otherwise be served from the
    copy of its old content.
    """
    import datasets

    folder = store.resolve(id_or_path, root)
    if config not in ("steps", "batches"):
        raise store.StoreError(f"unknown config {config!r} (choose steps or batches)")
    if not _split_files(folder, config, split):
        raise store.StoreError(f"{folder}: no {config} data for split {split}")
    manifest = store.read_manifest(folder)
    # load_dataset prepares every split of the config, and reads the card for its features
    rels = ["README.md"] + [f"data/{p.name}" for _, p in _split_files(folder, config, None)]
    digests = {rel: store.checked_sha256(folder, rel, manifest) for rel in rels}
    key = hashlib.sha256(json.dumps(digests, sort_keys=True).encode()).hexdigest()[:32]
    cache = Path(datasets.config.HF_DATASETS_CACHE) / "pendata" / key
    return datasets.load_dataset(str(folder), name=config, split=split, cache_dir=str(cache))


@dataclass(frozen=True)
class BatchArrays:
    """Dense per-batch arrays: values[b, k, c] is channel c at row k of batch b."""

    values: np.ndarray          # (batches, rows, channels), NaN-padded if batches differ in length
    t_h: np.ndarray             # (batches, rows) time stamps (never assume a fixed dt)
    lengths: np.ndarray         # (batches,) rows per batch
    channels: tuple[str, ...]
    batches: dict[str, np.ndarray]   # per-batch metadata columns, aligned with axis 0

    def channel(self, name: str) -> np.ndarray:
        """(batches, rows) values of one channel."""
        return self.values[:, :, self.channels.index(name)]


def _read_table(folder: Path, path: Path, manifest: dict, columns=None) -> pa.Table:
    """A table parsed from the very bytes checked against the manifest."""
    data = store.read_checked(folder, f"data/{path.name}", manifest)
    return pq.read_table(pa.BufferReader(data), columns=columns)


def arrays(id_or_path: str | Path, split: str | None = None, channels: Sequence[str] | None = None,
           dtype=np.float32, root: str | Path | None = None) -> BatchArrays:
    """Dense (batches x rows x channels) arrays of a dataset split, with per-batch metadata.

    Every file read is checked against the manifest (the bytes parsed are the bytes hashed).
    """
    folder = store.resolve(id_or_path, root)
    files = _split_files(folder, "steps", split)
    if not files:
        raise store.StoreError(f"{folder}: no step data for split {split}")
    manifest = store.read_manifest(folder)
    default = [c for c in schema.NAMES if c not in ("batch", "t_h")]
    channels = tuple(channels or default)
    missing = [c for c in channels if c not in pq.read_schema(files[0][1]).names]
    if missing:
        raise store.StoreError(f"{folder}: no channel(s) {', '.join(missing)}")
    table = pa.concat_tables([_read_table(folder, p, manifest, ["batch", "t_h", *channels]) for _, p in files])
    bcol = np.asarray(table.column("batch"))
    ids, starts, counts = np.unique(bcol, return_index=True, return_counts=True)
    order = np.argsort(starts)
    ids, starts, counts = ids[order], starts[order], counts[order]
    n, r = len(ids), int(counts.max())
    values = np.full((n, r, len(channels)), np.nan, dtype=dtype)
    t_h = np.full((n, r), np.nan)
    cols = [np.asarray(table.column(c), dtype=np.float64) for c in channels]
    tcol = np.asarray(table.column("t_h"))
    for i, (s, k) in enumerate(zip(starts, counts)):
        for j, col in enumerate(cols):
            values[i, :k, j] = col[s:s + k]
        t_h[i, :k] = tcol[s:s + k]
    meta_tables = [_read_table(folder, folder / "data" / f"batches-{s}.parquet", manifest) for s, _ in files]
    meta = pa.concat_tables(meta_tables)
    pos = {b: i for i, b in enumerate(np.asarray(meta.column("batch")))}
    idx = np.array([pos[b] for b in ids])
    batches = {c: np.asarray(meta.column(c).to_pylist() if pa.types.is_string(meta.column(c).type)
                             else meta.column(c))[idx] for c in meta.column_names}
    return BatchArrays(values, t_h, counts, channels, batches)
