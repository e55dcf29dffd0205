"""Fourier Neural Operator over the time axis of the history window.

Lifting (pointwise linear), Fourier layers (spectral convolution on the
lowest ``modes`` frequencies plus a pointwise path, residual, GELU),
projection from the last point's features and the query interval. The FFT is
normalised by the number of points (``norm="forward"``) and the window is a
length in hours, padded by a fraction of itself, so a mode is the same
physical frequency whether the window is sampled every 6, 12 or 24 minutes:
the same weights read any of them.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .base import ModelConfig, WorldModel, n_inputs

DEFAULTS = {"width": 32, "modes": 5, "layers": 4, "pad_fraction": 0.25}


class SpectralConv1d(nn.Module):
    """y = irfft(W * rfft(x)) on the lowest modes (complex weights, channels in x out)."""

    def __init__(self, width: int, modes: int) -> None:
        super().__init__()
        self.modes = modes
        scale = 1.0 / (width * width)
        self.weight = nn.Parameter(scale * torch.randn(width, width, modes, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, C, n)
        n = x.shape[-1]
        xf = torch.fft.rfft(x, dim=-1, norm="forward")
        k = min(self.modes, xf.shape[-1])
        w = torch.view_as_complex(self.weight[:, :, :k])
        out = torch.zeros(x.shape[0], w.shape[1], xf.shape[-1], dtype=xf.dtype, device=x.device)
        out[:, :, :k] = torch.einsum("bik,iok->bok", xf[:, :, :k], w)
        return torch.fft.irfft(out, n=n, dim=-1, norm="forward")


class FNO(WorldModel):
    """FNO world model."""

    family = "fno"

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        hp = {**DEFAULTS, **config.hyper}
        c_in = n_inputs(config)
        w = hp["width"]
        self.pad_fraction = hp["pad_fraction"]
        self.lift = nn.Linear(c_in, w)
        self.spectral = nn.ModuleList(SpectralConv1d(w, hp["modes"]) for _ in range(hp["layers"]))
        self.pointwise = nn.ModuleList(nn.Conv1d(w, w, 1) for _ in range(hp["layers"]))
        self.head = nn.Sequential(nn.Linear(w + 1, 2 * w), nn.GELU(), nn.Linear(2 * w, len(config.states)))

    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        n = z.shape[1]
        x = self.lift(z).transpose(1, 2)                       # (B, w, n)
        pad = max(1, int(math.ceil(self.pad_fraction * n)))
        x = nn.functional.pad(x, (0, pad))                     # non-periodic window: pad the end
        for spec, pw in zip(self.spectral, self.pointwise):
            x = x + nn.functional.gelu(spec(x) + pw(x))
        last = x[:, :, n - 1]                                   # features at the current time
        return self.head(torch.cat([last, dt_next], dim=-1))
