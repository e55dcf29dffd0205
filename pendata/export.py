"""``pendata export``: a dataset's transitions in offline-RL formats (Minari, D4RL-style npz).

Both formats carry exactly ``pendata.transitions(dataset, split, obs)``:

- ``minari``: a Minari dataset (one episode per batch, the episode's seed the
  batch's simulator seed, so ``env.reset(seed=episode.seed)`` replays its
  plant; observation and action spaces those of ``pendata/PenSim-v0``; the env
  spec, with the observation set and control interval, so
  ``dataset.recover_environment()`` builds our env; metadata naming the
  pendata id and fingerprint). Its id is ``pensim/<name>/<obs>[-<split>]-v<N>``
  under a Minari datasets root (``--out``, default Minari's own:
  ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``). Needs the ``minari``
  extra.
- ``npz``: D4RL-style flat arrays (``observations``, ``actions``, ``rewards``,
  ``terminals``, ``timeouts``, ``next_observations``; zip-compressed) plus the episode ids and
  steps, the channel names and a JSON ``metadata`` string; no pickled objects
  (``np.load(path, allow_pickle=False)`` reads it).

An export is built beside its target and renamed into place when complete
(``store.atomic_folder`` / ``store.atomic_path``): an interrupted export leaves
only a hidden ``.*.partial`` entry, never something that looks complete.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import __version__, store
from .transitions import Transitions, transitions

FORMATS = ("minari", "npz")
MINARI_NAMESPACE = "pensim"
ENV_ID = "pendata/PenSim-v0"


class ExportError(Exception):
    """An export that cannot be made; the message is one line naming the input."""


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote."""

    format: str
    path: Path                  # the Minari dataset folder or the .npz file
    name: str                   # the Minari dataset id, or the file name
    transitions: Transitions
    bytes: int
    seconds: float


def minari_id(dataset_id: str, obs: str, split: str | None) -> str:
    """The Minari id of an export: ``pensim/<name>/<obs>[-<split>]-v<N>`` (Minari ids take no dots)."""
    name, version = dataset_id.split("/", 1)[1].rsplit("-v", 1)
    return f"{MINARI_NAMESPACE}/{name.replace('.', '_')}/{obs}{'-' + split if split else ''}-v{version}"


def npz_name(dataset_id: str, obs: str, split: str | None) -> str:
    """The file name of an npz export: ``<name>-v<N>-<obs>[-<split>].npz``."""
    return f"{dataset_id.split('/', 1)[1]}-{obs}{'-' + split if split else ''}.npz"


def default_minari_root() -> Path:
    """Minari's datasets root: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets")


def check_minari() -> None:
    """Refuse, in one line, when the ``minari`` extra is not installed."""
    try:
        import minari  # noqa: F401  (only whether it is installed)
    except ImportError:
        raise ExportError("--format minari needs Minari: pip install -e '.[minari]'") from None


def env_spec(obs: str, dt_minutes: float):
    """``pendata/PenSim-v0``'s spec with the observation set and control interval of the data."""
    import gymnasium as gym

    from . import env as _env  # noqa: F401  (registers the env)

    return replace(gym.spec(ENV_ID), kwargs={"obs": obs, "dt_minutes": float(dt_minutes)})


def export(dataset: str | Path, fmt: str, obs: str = "online", split: str | None = None,
           out: str | Path | None = None, root: str | Path | None = None, overwrite: bool = False) -> ExportResult:
    """Export a verified dataset's transitions as ``fmt`` under ``out``; refuse bad input before any write."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r} (choose {', '.join(FORMATS)})")
    if fmt == "minari":
        check_minari()
    folder = store.resolve(dataset, None if root is None else Path(root))
    try:
        manifest = store.verify(folder)
    except store.StoreError as exc:
        raise ExportError(f"{dataset} fails verify ({exc}); export refuses a damaged dataset") from None
    did = manifest["id"]
    out = Path(out) if out is not None else (default_minari_root() if fmt == "minari" else Path("."))
    try:
        store.check_writable(out, folder=True)
    except store.StoreError as exc:
        raise ExportError(f"--out {exc}") from None
    _check_not_a_store(out, folder)
    target = out / (minari_id(did, obs, split) if fmt == "minari" else npz_name(did, obs, split))
    if target.exists() and not overwrite:
        raise ExportError(f"{target} exists (pass --overwrite to replace it)")
    tr = transitions(folder, split=split, obs=obs)
    t0 = time.perf_counter()
    if fmt == "minari":
        _write_minari(tr, out, minari_id(did, obs, split), target, overwrite)
    else:
        _write_npz(tr, target)
    size = store.folder_size(target) if target.is_dir() else target.stat().st_size
    name = minari_id(did, obs, split) if fmt == "minari" else target.name
    return ExportResult(fmt, target, name, tr, size, time.perf_counter() - t0)


def _check_not_a_store(out: Path, folder: Path) -> None:
    """Refuse an --out inside a dataset or a dataset root: the export would break its verify or its root."""
    o, f = out.resolve(), folder.resolve()
    if o == f or f in o.parents:
        raise ExportError(f"--out {out} is inside the dataset {folder}; export it elsewhere")
    probe = o
    while not probe.exists():
        probe = probe.parent
    for p in (probe, *probe.parents):
        if (p / store.MANIFEST).exists():
            raise ExportError(f"--out {out} is inside the dataset folder {p}; export it elsewhere")
    if o.is_dir() and store.entries(o):
        raise ExportError(f"--out {out} is a pendata dataset root; export it elsewhere")


def metadata(tr: Transitions) -> dict:
    """What an export says of its source: the pendata id and fingerprint, the observation set, the clipping."""
    return {"pendata_id": tr.source["id"], "pendata_fingerprint": tr.source["fingerprint"],
            "pendata_split": tr.source["split"], "pendata_obs": tr.obs, "pendata_version": __version__,
            "env_id": ENV_ID, "env_kwargs": {"obs": tr.obs, "dt_minutes": tr.dt_minutes},
            "obs_names": list(tr.obs_names), "action_names": list(tr.action_names),
            "clipped_entries": tr.clipped, "clipped_steps": tr.clipped_steps, "missing_steps": tr.missing_steps}


# ---------------------------------------------------------------- npz
def _write_npz(tr: Transitions, target: Path) -> None:
    arrays = {
        "observations": tr.observations, "actions": tr.actions, "rewards": tr.rewards,
        "terminals": tr.terminations, "timeouts": tr.truncations, "next_observations": tr.next_observations,
        "episode": tr.episode, "step": tr.step, "episode_starts": tr.episode_starts,
        "episode_ids": tr.episode_ids, "obs_names": np.array(tr.obs_names), "action_names": np.array(tr.action_names),
        "metadata": np.array(json.dumps(metadata(tr), sort_keys=True)),
    }
    target.parent.mkdir(parents=True, exist_ok=True)
    with store.atomic_path(target) as tmp, open(tmp, "wb") as fh:   # a file handle: savez adds no suffix
        np.savez_compressed(fh, **arrays)


# ---------------------------------------------------------------- minari
@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Minari reads its datasets root from the environment; point it at ``path`` for the duration."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(Path(path).absolute())    # Minari mangles a relative root
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def episode_buffers(tr: Transitions) -> list:
    """One ``minari.EpisodeBuffer`` per batch, its seed the batch's (the env's reset seed)."""
    from minari.data_collector import EpisodeBuffer

    out = []
    for i, seed in enumerate(tr.episode_ids):
        sl = tr.episode_slice(i)
        obs = np.concatenate([tr.observations[sl], tr.next_observations[sl][-1:]])
        out.append(EpisodeBuffer(id=i, seed=int(seed), observations=obs, actions=tr.actions[sl],
                                 rewards=tr.rewards[sl], terminations=tr.terminations[sl],
                                 truncations=tr.truncations[sl]))
    return out


def _write_minari(tr: Transitions, out: Path, mid: str, target: Path, overwrite: bool) -> None:
    import minari
    from minari.namespace import create_namespace, list_local_namespaces

    spec = env_spec(tr.obs, tr.dt_minutes)
    namespace = mid.rsplit("/", 1)[0]
    with _minari_root(out):       # the namespaces first: an interrupted export leaves at most them
        if namespace not in list_local_namespaces():
            create_namespace(namespace, description="pendata exports (IndPenSim penicillin fermentation)")
    with store.atomic_folder(target, replace=overwrite) as tmp:
        scratch = tmp / ".minari"                 # hidden: Minari never lists it
        with _minari_root(scratch), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)     # Minari's notes on an unset author e-mail and link
            ds = minari.create_dataset_from_buffers(
                mid, episode_buffers(tr), env=spec, algorithm_name=_behaviour(tr), author="pendata",
                description=(f"Transitions of pendata dataset {tr.source['id']} (fingerprint "
                             f"{tr.source['fingerprint']}), observation set '{tr.obs}'"
                             f"{', split ' + tr.source['split'] if tr.source['split'] else ''}, in the encoding of "
                             f"{ENV_ID}: {tr.summary()}."),
                requirements=[f"pendata=={__version__}"])
            ds.storage.update_metadata(metadata(tr))
            del ds
        os.rename(scratch / mid / "data", tmp / "data")
        shutil.rmtree(scratch)


def _behaviour(tr: Transitions) -> str:
    strategies = tr.episode_info.get("strategy")
    if strategies is None:
        return "pendata"
    names, counts = np.unique(strategies, return_counts=True)
    return "pendata strategies: " + ", ".join(f"{n} ({c})" for n, c in zip(names.tolist(), counts.tolist()))
