"""LSTM baseline: reads the history point by point, with each point's interval as an input.

``stateful`` (hyper): 0 (the default, as ``lstm-pensim-v1`` was trained) reads every window from its
first point, so a rollout runs the recurrence over the whole window at every step. 1 reads a window so
only where a rollout starts (``WorldModel.start``); each step after it feeds the one new point to the
memory the step before left (``WorldModel.step``), as a recurrent model is meant to run: a T-step rollout
costs n + T recurrence steps instead of n * T (at the 8-h window, n = 40, and the 32-step training
rollouts: 18 times fewer). The first step of a rollout is ``forward`` either way; from the second on, a
stateful model has read every point since the rollout's start, not just the last n.
"""
from __future__ import annotations

import torch
from torch import nn

from .base import COMMON, History, ModelConfig, Rolling, WorldModel, n_inputs

DEFAULTS = {"hidden": 64, "layers": 2, "stateful": 0}


class LSTM(WorldModel):
    """LSTM world model."""

    family = "lstm"
    defaults = {**COMMON, **DEFAULTS}
    limits = {"hidden": (int, 1, 8192), "layers": (int, 1, 16), "stateful": (int, 0, 1)}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        hp = self.hyper
        c_in = n_inputs(config)
        self.stateful = hp["stateful"]
        self.lstm = nn.LSTM(c_in, hp["hidden"], num_layers=hp["layers"], batch_first=True)
        self.head = nn.Linear(hp["hidden"] + 1, len(config.states))

    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(z)
        return self.head(torch.cat([out[:, -1], dt_next], dim=-1))

    def recur(self, z: torch.Tensor, dt_next: torch.Tensor, memory) -> tuple[torch.Tensor, tuple]:
        """``core`` from the memory (h, c) of the points before the window's last (None: the window's own
        points before it), and the memory after the last point."""
        if memory is None:
            memory = self.prefix(z)
        out, memory = self.lstm(z[:, -1:], memory)
        return self.head(torch.cat([out[:, -1], dt_next], dim=-1)), memory

    def prefix(self, z: torch.Tensor):
        """The memory (h, c) after a window's points before its last (z: (B, n, C) encoded), or None for a
        one-point window: what ``recur`` starts from when it is given no memory."""
        return self.lstm(z[:, :-1])[1] if z.shape[1] > 1 else None

    def start(self, h: History) -> Rolling:
        """A stateful model reads the window's points before its last here, once: their actions are the
        history's, not the ones the steps try, so a gradient through the steps' actions does not pass through
        this read (the whole window is one tensor, and would take it along). The same numbers as reading it
        at the first step."""
        if not self.stateful:
            return super().start(h)
        hw = h if self._warp_i is None else History(self.warp(h.states), h.actions, h.t)
        return Rolling(h, self.prefix(self.encode(hw)))

    def advance(self, h: History, dt_next: torch.Tensor, memory=None):
        if not self.stateful:
            return super().advance(h, dt_next, memory)
        if memory is not None:              # only the last point is read: encode it from the last two
            h = History(h.states[:, -2:], h.actions[:, -2:], h.t[:, -2:])
        kept = []

        def core(z, dt):
            out, m = self.recur(z, dt, memory)
            kept.append(m)
            return out

        return self._next(h, dt_next, core), kept[0]
