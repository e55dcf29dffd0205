"""Batches of a pendata dataset as world-model training and evaluation arrays.

Row k of a dataset holds the state at t_k and the inputs held over
(t_{k-1}, t_k]; a world model pairs the state s_k with the action a_k held
*after* it, i.e. row k+1's inputs. Irregularly sampled batches are put on a
uniform grid at their median interval first (states interpolated linearly,
actions held), so every family reads uniform windows.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import pendata
from pendata import store
from pendata.schema import BATCH_HOURS, window_points

from .base import MODEL_INPUTS, STATES, ModelError


@dataclass
class Trajectories:
    """Whole batches: states (B, n, S), actions (B, n, A) (action after each state), t (B, n)."""

    states: np.ndarray
    actions: np.ndarray
    t: np.ndarray
    discharge: np.ndarray        # (B, n) the discharge over (t_{k-1}, t_k], for yields
    batch_ids: np.ndarray
    dt_h: float
    source: dict                 # id and fingerprint
    #: ``coarse_actions`` per stride, with the array they were computed from
    _coarse: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def n_batches(self) -> int:
        return self.states.shape[0]

    def coarse_actions(self, stride: int) -> np.ndarray:
        """The actions (B, n, A) of the batches sampled at ``stride`` times their interval, at every point: each the
        mean of the ``stride`` actions from it on (fewer at the end), which keeps every flow's volume. Computed once
        per stride and kept (``windows`` reads them at every minibatch): change ``actions`` by assigning a new
        array, not in place."""
        if stride == 1:
            return self.actions
        hit = self._coarse.get(stride)
        if hit is None or hit[0] is not self.actions:
            a = self.actions
            cum = np.concatenate([np.zeros_like(a[:, :1]), np.cumsum(a, axis=1, dtype=np.float64)], axis=1)
            last = a.shape[1]
            hi = np.minimum(np.arange(last) + stride, last)
            hit = (a, ((cum[:, hi] - cum[:, :last]) / (hi - np.arange(last))[None, :, None]).astype(np.float32))
            self._coarse[stride] = hit
        return hit[1]


#: the seeded parameters of a simulated batch (its ``ic_*`` batch columns) that a model can be handed
#: as constant input channels (``TrainConfig.known_parameters``): privileged, for diagnosis only
PARAMETERS = ("ic_mup", "ic_mux", "ic_alpha_kla", "ic_N_conc_paa", "ic_PAA_c")


def load_trajectories(dataset: str | Path, split: str | None, states=STATES, actions=MODEL_INPUTS,
                      root: Path | None = None) -> Trajectories:
    """The batches of a dataset split as uniform-grid trajectories.

    Action names of ``PARAMETERS`` are the batch's seeded parameters, constant over the batch
    (simulated datasets only: a ModelError where the dataset lacks them).
    """
    params = [c for c in actions if c in PARAMETERS]
    try:
        folder = store.resolve(dataset, root)
        manifest = store.read_manifest(folder)
        arr = pendata.arrays(folder, split=split, channels=[*states, *(c for c in actions if c not in params)],
                             dtype=np.float64)
    except store.StoreError as exc:
        raise ModelError(str(exc)) from None
    s = _first_flows(arr.values[:, :, :len(states)].copy())
    u = arr.values[:, :, len(states):]
    if params:
        missing = [c for c in params if c not in arr.batches]
        if missing:
            raise ModelError(f"{folder}: no batch column {', '.join(missing)} (not a simulated dataset?)")
        consts = np.stack([np.asarray(arr.batches[c], dtype=np.float64) for c in params], axis=1)
        u = np.concatenate([u, np.repeat(consts[:, None], u.shape[1], axis=1)], axis=2)
        loaded = [c for c in actions if c not in params] + params          # u's columns now
        u = u[:, :, [loaded.index(c) for c in actions]]
    t = arr.t_h
    lengths = arr.lengths
    dts = np.concatenate([np.diff(t[i, :lengths[i]]) for i in range(len(lengths))])
    regular = np.allclose(dts, dts[0], rtol=1e-6) and len(set(lengths.tolist())) == 1
    if not regular:
        s, u, t, lengths = _to_uniform(s, u, t, lengths, float(np.median(dts)))
    dt = float(t[0, 1] - t[0, 0])
    n = t.shape[1]
    act = _actions_after(u)
    discharge = u[:, :, list(actions).index("discharge")] if "discharge" in actions else np.zeros_like(t)
    if np.isnan(s).any() or np.isnan(act[:, :n - 1]).any():
        raise ModelError(f"{folder}: NaN in the state or action channels (failed batches?)")
    return Trajectories(s.astype(np.float32), act.astype(np.float32), t, discharge, arr.batches["batch"], dt,
                        {"id": manifest["id"], "fingerprint": manifest["fingerprint"]})


def _first_flows(s: np.ndarray) -> np.ndarray:
    """Flows in the state (the loops' acid and base) have not acted at t = 0: take the first step's (in place)."""
    first = np.isnan(s[:, 0]) & np.isfinite(s[:, 1])
    s[:, 0][first] = s[:, 1][first]
    return s


def _actions_after(u: np.ndarray) -> np.ndarray:
    """The action after state k is the input of row k + 1; the last state has none (hold it)."""
    return np.concatenate([u[:, 1:], u[:, -1:]], axis=1)


def load_for_model(dataset: str | Path, split: str | None, config, root=None) -> Trajectories:
    """``dataset``'s ``split`` in a model config's own channels (its ``states`` and ``actions``)."""
    return load_trajectories(dataset, split, states=config.states, actions=config.actions, root=root)


def in_model_channels(tr: Trajectories, dataset: str | Path, split: str | None, config, root=None) -> Trajectories:
    """``tr`` (``dataset``'s ``split`` read in the default channels), or the same split read again in a
    model's own channels (one without the PAA feed input predicts the feed as a state)."""
    if (tuple(config.states), tuple(config.actions)) == (STATES, MODEL_INPUTS):
        return tr
    return load_for_model(dataset, split, config, root)


def simulated_trajectories(rows: np.ndarray, dt_h: float, seeds, states=STATES, actions=MODEL_INPUTS) -> Trajectories:
    """Simulator record rows (batches x steps + 1 x RECORD, the t = 0 rows first) as trajectories."""
    from pendata.sim.engine import RECORD

    s = _first_flows(rows[:, :, [RECORD.index(c) for c in states]].copy())
    act = _actions_after(rows[:, :, [RECORD.index(c) for c in actions]])
    t = np.tile(np.arange(rows.shape[1]) * dt_h, (rows.shape[0], 1))
    return Trajectories(s.astype(np.float32), act.astype(np.float32), t, rows[:, :, RECORD.index("discharge")],
                        np.asarray(seeds), dt_h, {"id": "simulated", "fingerprint": ""})


def _to_uniform(s, u, t, lengths, dt):
    n = window_points(BATCH_HOURS, dt)
    grid = np.arange(n) * dt
    S = np.empty((len(lengths), n, s.shape[2]))
    U = np.empty((len(lengths), n, u.shape[2]))
    for i, k in enumerate(lengths):
        ti = t[i, :k]
        for c in range(s.shape[2]):
            S[i, :, c] = np.interp(grid, ti, s[i, :k, c])
        # the input over (grid[j-1], grid[j]] is that of the row whose interval holds grid[j]
        idx = np.clip(np.searchsorted(ti, grid, side="left"), 1, k - 1)
        U[i] = u[i, idx]
    return S, U, np.tile(grid, (len(lengths), 1)), np.full(len(lengths), n)


def windows(tr: Trajectories, n_hist: int, starts: np.ndarray, batches: np.ndarray, steps: int,
            stride: int = 1) -> dict:
    """Training samples: history windows ending at `starts`, and `steps` targets after each.

    With ``stride`` s the window and the targets take every s-th point, i.e. the
    batch sampled at s times its interval (states are samples, so they are exact;
    each coarse action is the mean of the s actions it spans, which keeps every
    flow's volume). ``n_hist`` counts points at that stride.
    """
    k = starts
    off = stride * np.arange(-n_hist + 1, 1)
    hist_idx = k[:, None] + off[None, :]
    fut_idx = k[:, None] + stride * np.arange(1, steps + 1)[None, :]
    b = batches[:, None]
    acts = tr.coarse_actions(stride)
    return {
        "states": torch.from_numpy(tr.states[b, hist_idx]),
        "actions": torch.from_numpy(acts[b, hist_idx]),
        "t": torch.from_numpy(tr.t[b, hist_idx].astype(np.float32)),
        "future_actions": torch.from_numpy(acts[b, fut_idx - stride]),
        "dts": torch.from_numpy((tr.t[b, fut_idx] - tr.t[b, fut_idx - stride]).astype(np.float32)),
        "targets": torch.from_numpy(tr.states[b, fut_idx]),
    }


def all_starts(tr: Trajectories, n_hist: int, steps: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Every (batch, start) with a full history and `steps` targets (at ``stride``)."""
    n = tr.t.shape[1]
    ks = np.arange(stride * (n_hist - 1), n - stride * steps)
    return np.repeat(np.arange(tr.n_batches), ks.size), np.tile(ks, tr.n_batches)
