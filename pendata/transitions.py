"""Offline RL transitions of a dataset, in the control environment's own encoding.

``pendata.transitions(dataset, split=None, obs="online")`` turns a dataset's
batches into (observation, action, reward, next observation, termination,
truncation) transitions exactly as ``pendata/PenSim-v0`` would have reported
them along the same batches:

- observations: the env's observation set ``pendata.env.OBS_SETS[obs]`` (same
  channels, order, float32, a NaN reads 0); ``t_h`` is ``k * dt_h`` as the env
  computes it. ``estimated`` reads the ``<channel>_hat``/``_std`` columns of a
  ``pendata variant --kalman ukf`` dataset (the env runs the same UKF online).
- actions: the env's deviation encoding, ``pendata.env.deviation_of_inputs`` of
  the inputs logged over step k + 1 (row k + 1 of the batch) against the
  default recipe's row k, clipped to [-1, 1] (a round-off below ``ROUNDOFF`` reads 0, so the
  recipe is exactly action 0 at any interval). What the encoding cannot
  reproduce (an input beyond +-10 % of the recipe, or a non-zero input where
  the recipe's is zero) is clipped and counted per input; a step whose inputs
  were not logged (a failed integration) gets action 0 and is counted too.
- rewards: the penicillin gained in the step (the ``yield_kg`` column, kg).
- terminations as the env reports them: True at a batch's last step and at the
  step where a batch's integration failed (its reward is 0 and its next
  observation reads 0 but for the time, as the env's); truncations True only
  where a batch in the file ends early without either (never for a generated
  dataset).

Row k of a batch is the state after step k; transition k goes from row k to
row k + 1. Episodes are batches (ids: the simulator seed, which
``env.reset(seed=...)`` takes), in the dataset's split order.
"""
from __future__ import annotations

import sys
import types
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import schema, store

OBS_CHOICES = ("online", "estimated", "oracle")
#: a logged input is its time average over the step (the engine sums the 12-min segments), so the
#: recipe's own value can come back a float64 round-off away: deviations below this are that round-off
ROUNDOFF = 1e-9
_STEP_COLS = ("batch", "t_h", "dt_h", "yield_kg", "failed")


class TransitionsError(store.StoreError):
    """A dataset that cannot give the asked transitions; the message names it and what is missing."""


@dataclass(frozen=True)
class Transitions:
    """A dataset's transitions in the env's encoding (arrays aligned on axis 0, N transitions)."""

    observations: np.ndarray            # (N, n_obs) float32, the env's observation at row k
    next_observations: np.ndarray       # (N, n_obs) float32, at row k + 1
    actions: np.ndarray                 # (N, 6) float32 in [-1, 1], ENV_ACTIONS' deviations from the recipe
    rewards: np.ndarray                 # (N,) float32, kg of penicillin gained in the step
    terminations: np.ndarray            # (N,) bool
    truncations: np.ndarray             # (N,) bool
    episode: np.ndarray                 # (N,) int64, the batch (simulator seed)
    step: np.ndarray                    # (N,) int64, k: the transition goes from row k to row k + 1
    clipped_step: np.ndarray            # (N,) bool, the transitions with an input the encoding could not reproduce
    episode_starts: np.ndarray          # (E,) int64, index of each episode's first transition
    episode_ids: np.ndarray             # (E,) int64, the batches in order
    episode_info: dict[str, np.ndarray]  # (E,) per batch: strategy, split, fault, paa_control, yield_kg
    obs: str                            # the observation set
    obs_names: tuple[str, ...]
    action_names: tuple[str, ...]
    dt_minutes: float
    source: dict[str, str | None]       # id, fingerprint and path of the dataset; split
    clipped: dict[str, int] = field(default_factory=dict)   # entries the encoding could not reproduce, per input
    clipped_steps: int = 0              # transitions with any such entry
    missing_steps: int = 0              # transitions whose inputs were not logged (action 0)

    def __len__(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def dones(self) -> np.ndarray:
        """terminations | truncations."""
        return self.terminations | self.truncations

    @property
    def episode_lengths(self) -> np.ndarray:
        """(E,) transitions per episode."""
        return np.diff(np.append(self.episode_starts, len(self)))

    def episode_slice(self, i: int) -> slice:
        """The transitions of the i-th episode."""
        return slice(int(self.episode_starts[i]), int(self.episode_starts[i]) + int(self.episode_lengths[i]))

    def select(self, keep: np.ndarray) -> Transitions:
        """The transitions where ``keep`` (an (N,) bool mask) holds; episodes keep their order and ids (one whose
        transitions are all dropped stays, with no transition), the counts of what was clipped stay the
        dataset's."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (len(self),):
            raise ValueError(f"keep must be a bool mask of the {len(self)} transitions")
        before = np.concatenate([[0], np.cumsum(keep)])
        per = {k: getattr(self, k)[keep] for k in ("observations", "next_observations", "actions", "rewards",
                                                   "terminations", "truncations", "episode", "step",
                                                   "clipped_step")}
        return replace(self, **per, episode_starts=before[self.episode_starts].astype(np.int64))

    def summary(self) -> str:
        """One line: transitions, episodes, what was clipped."""
        clip = ", ".join(f"{k} {v}" for k, v in self.clipped.items() if v) or "none"
        return (f"{len(self)} transitions in {len(self.episode_ids)} episodes ({self.obs}, "
                f"{len(self.obs_names)} observations); clipped entries: {clip} "
                f"({self.clipped_steps} steps){f'; {self.missing_steps} steps without logged inputs' if self.missing_steps else ''}")


def transitions(dataset_id_or_folder: str | Path, split: str | None = None, obs: str = "online",
                root: str | Path | None = None) -> Transitions:
    """The transitions of a dataset (or one split) in ``pendata/PenSim-v0``'s observation set ``obs``."""
    from .env import ENV_ACTIONS, INPUTS, OBS_SETS, deviation_of_inputs
    from .sim.recipes import Recipe

    if obs not in OBS_CHOICES:
        raise TransitionsError(f"unknown observation set {obs!r} (choose {', '.join(OBS_CHOICES)})")
    if split is not None and split not in store.SPLITS:
        raise TransitionsError(f"unknown split {split!r} (choose {', '.join(store.SPLITS)})")
    folder = store.resolve(dataset_id_or_folder, None if root is None else Path(root))
    manifest = store.read_manifest(folder)
    did = manifest["id"]
    files = [(s, p) for s in (store.SPLITS if split is None else (split,))
             if (p := folder / "data" / f"steps-{s}.parquet").exists()]
    if not files:
        raise TransitionsError(f"{did}: no step data for split {split}")
    names = OBS_SETS[obs]
    have = set.intersection(*(set(pq.read_schema(p).names) for _, p in files))
    if obs == "estimated":
        _check_estimates(did, manifest, have)
    channels = [c for c in names if c != "t_h"]
    inputs = list(INPUTS)                                        # the seven the recipe holds
    want = list(dict.fromkeys([*_STEP_COLS, *channels, *inputs]))
    missing = [c for c in want if c not in have]
    if missing:
        raise TransitionsError(f"{did}: no column(s) {', '.join(missing)} for the {obs!r} transitions")
    table = pa.concat_tables([pq.read_table(p, columns=want) for _, p in files])
    bcol = np.asarray(table.column("batch"))
    ids, starts, counts = np.unique(bcol, return_index=True, return_counts=True)
    order = np.argsort(starts)
    ids, starts, counts = ids[order], starts[order], counts[order]

    dt_h_col = np.asarray(table.column("dt_h"), dtype=np.float64)
    dt_s = _regular_interval(did, dt_h_col, starts, counts)
    dt_h = dt_s / 3600.0                                       # as the env's engine computes it
    n_steps = schema.batch_steps(dt_h)
    recipe = Recipe().table(dt_h, n_steps)

    vals = np.stack([np.asarray(table.column(c), dtype=np.float64) for c in channels], axis=1)
    u_all = np.stack([np.asarray(table.column(c), dtype=np.float64) for c in inputs], axis=1)
    reward_all = np.asarray(table.column("yield_kg"), dtype=np.float64)
    failed_all = np.asarray(table.column("failed")) > 0
    t_pos = names.index("t_h") if "t_h" in names else None
    ch_pos = [names.index(c) for c in channels]

    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "next", "act", "rew", "term", "trunc", "ep", "k",
                                                   "clip")}
    clipped = np.zeros(len(ENV_ACTIONS), dtype=np.int64)
    clipped_steps = missing_steps = 0
    ep_starts, n_total = [], 0

    for b, s, c in zip(ids, starts, counts):
        rows = slice(s, s + c)
        fail = np.nonzero(failed_all[rows])[0]
        last = int(fail[0]) if fail.size else int(c) - 1          # the episode's last row
        if last < 1:
            raise TransitionsError(f"{did}: batch {b} has no step after its first row")
        if last > n_steps:
            raise TransitionsError(f"{did}: batch {b} has {last} steps, more than the {n_steps} of a batch")
        n = last                                                 # transitions: rows 0..last-1 -> 1..last
        o = np.empty((n + 1, len(names)), dtype=np.float32)
        if t_pos is not None:
            o[:, t_pos] = np.arange(n + 1) * dt_h
        o[:, ch_pos] = vals[s:s + n + 1]
        o[np.isnan(o)] = 0.0
        u = u_all[s + 1:s + n + 1]
        base = recipe[:n]
        a = deviation_of_inputs(base, u)
        unknown = ~np.isfinite(a)
        a[unknown | (np.abs(a) < ROUNDOFF)] = 0.0
        lost = unknown.any(axis=1)
        bad = ((np.abs(a) > 1.0) | ((base[:, :len(ENV_ACTIONS)] == 0.0) & (u[:, :len(ENV_ACTIONS)] != 0.0))) \
            & ~unknown
        clipped += bad.sum(axis=0)
        clipped_steps += int(bad.any(axis=1).sum())
        missing_steps += int(lost.sum())
        r = reward_all[s + 1:s + n + 1].copy()
        r[np.isnan(r)] = 0.0                                     # a failed step gains nothing (the env's rule)
        term = np.zeros(n, dtype=bool)
        trunc = np.zeros(n, dtype=bool)
        if fail.size or last == n_steps:
            term[-1] = True
        else:
            trunc[-1] = True
        parts["obs"].append(o[:-1])
        parts["next"].append(o[1:])
        parts["act"].append(np.clip(a, -1.0, 1.0).astype(np.float32))
        parts["rew"].append(r.astype(np.float32))
        parts["term"].append(term)
        parts["trunc"].append(trunc)
        parts["ep"].append(np.full(n, b, dtype=np.int64))
        parts["k"].append(np.arange(n, dtype=np.int64))
        parts["clip"].append(bad.any(axis=1))
        ep_starts.append(n_total)
        n_total += n

    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return Transitions(
        observations=cat["obs"], next_observations=cat["next"], actions=cat["act"], rewards=cat["rew"],
        terminations=cat["term"], truncations=cat["trunc"], episode=cat["ep"], step=cat["k"], clipped_step=cat["clip"],
        episode_starts=np.asarray(ep_starts, dtype=np.int64), episode_ids=ids.astype(np.int64),
        episode_info=_episode_info(folder, [s for s, _ in files], ids),
        obs=obs, obs_names=tuple(names), action_names=tuple(ENV_ACTIONS), dt_minutes=dt_s / 60.0,
        source={"id": did, "fingerprint": manifest["fingerprint"], "path": str(folder.resolve()), "split": split},
        clipped={name: int(v) for name, v in zip(ENV_ACTIONS, clipped)}, clipped_steps=clipped_steps,
        missing_steps=missing_steps)


def _check_estimates(did: str, manifest: dict, columns: set[str]) -> None:
    """Refuse a dataset without the env's UKF estimates, in one line."""
    from .env import ESTIMATED

    cfg = manifest.get("config", {})
    missing = [c for c in ESTIMATED if c not in columns]
    if missing:
        raise TransitionsError(f"{did} has no state estimates ({', '.join(missing[:2])}, ...): obs 'estimated' "
                               f"reads a UKF variant, build one with `pendata variant {did} --kalman ukf`")
    if cfg.get("transform") == "kalman" and cfg.get("method") != "ukf":
        raise TransitionsError(f"{did} holds {str(cfg.get('method')).upper()} estimates; the env's 'estimated' "
                               f"set is the UKF's: build `pendata variant {manifest.get('parent', {}).get('id', did)}"
                               " --kalman ukf`")


def _regular_interval(did: str, dt_h: np.ndarray, starts, counts) -> int:
    """The dataset's control interval (whole seconds); refuse irregular rows, which no env step produces."""
    steps = np.concatenate([dt_h[s + 1:s + c] for s, c in zip(starts, counts)])
    finite = steps[np.isfinite(steps)]
    if finite.size == 0:
        raise TransitionsError(f"{did}: no steps to make transitions of")
    dt_s = int(round(float(finite[0]) * 3600))
    if dt_s <= 0 or np.any(np.abs(finite * 3600 - dt_s) > 1e-6):
        raise TransitionsError(f"{did}: its rows are not on a regular control interval (irregular sampling); "
                               "transitions need the env's fixed step, use a generated or resampled dataset")
    if schema.BATCH_SECONDS % dt_s:
        raise TransitionsError(f"{did}: its interval of {dt_s} s does not divide the 230 h batch")
    return dt_s


def _episode_info(folder: Path, splits: list[str], ids: np.ndarray) -> dict[str, np.ndarray]:
    meta = pa.concat_tables([pq.read_table(folder / "data" / f"batches-{s}.parquet") for s in splits
                             if (folder / "data" / f"batches-{s}.parquet").exists()], promote_options="default")
    pos = {int(b): i for i, b in enumerate(np.asarray(meta.column("batch")))}
    idx = np.array([pos[int(b)] for b in ids], dtype=np.int64)
    out = {}
    for c in ("strategy", "split", "fault", "paa_control", "yield_kg"):
        if c in meta.column_names:
            col = meta.column(c)
            arr = np.asarray(col.to_pylist()) if pa.types.is_string(col.type) else np.asarray(col)
            out[c] = arr[idx]
    return out


class _CallableModule(types.ModuleType):
    """``pendata.transitions(...)`` calls the function even once this module is imported.

    Importing ``pendata.transitions`` binds the module to the package attribute the
    lazy export hands out as the function; the module forwards a call to it.
    """

    def __call__(self, *args, **kwargs) -> Transitions:
        return transitions(*args, **kwargs)


sys.modules[__name__].__class__ = _CallableModule
