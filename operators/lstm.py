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

from .base import COMMON, History, ModelConfig, WorldModel, n_inputs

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
        if memory is None and z.shape[1] > 1:
            _, memory = self.lstm(z[:, :-1])
        out, memory = self.lstm(z[:, -1:], memory)
        return self.head(torch.cat([out[:, -1], dt_next], dim=-1)), memory

    def advance(self, h: History, dt_next: torch.Tensor, memory=None):
        if not self.stateful:
            return super().advance(h, dt_next, memory)
        kept = []

        def core(z, dt):
            out, m = self.recur(z, dt, memory)
            kept.append(m)
            return out

        return self._next(h, dt_next, core), kept[0]
