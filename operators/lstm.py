"""LSTM baseline: reads the history point by point, with each point's interval as an input."""
from __future__ import annotations

import torch
from torch import nn

from .base import COMMON, ModelConfig, WorldModel, n_inputs

DEFAULTS = {"hidden": 64, "layers": 2}


class LSTM(WorldModel):
    """LSTM world model."""

    family = "lstm"
    defaults = {**COMMON, **DEFAULTS}
    limits = {"hidden": (int, 1, 8192), "layers": (int, 1, 16)}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        hp = self.hyper
        c_in = n_inputs(config)
        self.lstm = nn.LSTM(c_in, hp["hidden"], num_layers=hp["layers"], batch_first=True)
        self.head = nn.Linear(hp["hidden"] + 1, len(config.states))

    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(z)
        return self.head(torch.cat([out[:, -1], dt_next], dim=-1))
