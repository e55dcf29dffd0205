"""MLP baseline over a fixed-length window.

It reads exactly ``n_history`` points at its training interval. At another
sampling rate the window (the same length in hours) is linearly interpolated
onto that fixed grid first, so the MLP meets other rates by resampling its
input, not by anything it learned.
"""
from __future__ import annotations

import torch
from torch import nn

from .base import COMMON, ModelConfig, WorldModel, n_inputs

#: hidden width chosen for a parameter count close to the FNO's at the default 8 h window
DEFAULTS = {"hidden": 36, "layers": 2}


def resample_window(z: torch.Tensor, n_out: int) -> torch.Tensor:
    """Linear interpolation of (B, n, C) onto n_out points spanning the same window."""
    n = z.shape[1]
    if n == n_out:
        return z
    pos = torch.linspace(0, n - 1, n_out, dtype=z.dtype, device=z.device)
    lo = pos.floor().long().clamp(max=n - 2)
    w = (pos - lo.to(z.dtype))[None, :, None]
    return z[:, lo] * (1 - w) + z[:, lo + 1] * w


class MLP(WorldModel):
    """MLP world model."""

    family = "mlp"
    defaults = {**COMMON, **DEFAULTS}
    limits = {"hidden": (int, 1, 8192), "layers": (int, 1, 32)}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        hp = self.hyper
        c_in = n_inputs(config)
        self.n_in = config.n_history
        layers, width = [], self.n_in * c_in + 1
        for _ in range(hp["layers"]):
            layers += [nn.Linear(width, hp["hidden"]), nn.GELU()]
            width = hp["hidden"]
        layers.append(nn.Linear(width, len(config.states)))
        self.net = nn.Sequential(*layers)

    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        x = resample_window(z, self.n_in).flatten(1)
        return self.net(torch.cat([x, dt_next], dim=-1))
