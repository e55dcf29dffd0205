"""Fourier Neural Operator over the time axis of the history window.

Lifting (pointwise linear), Fourier layers (spectral convolution on the
lowest ``modes`` frequencies plus a pointwise path, residual, GELU),
projection from the last point's features and the query interval. The
Fourier transform is normalised by the number of points and the window is a
length in hours, padded by a fraction of itself in zeros (or, ``pad="even"``,
extended by its mirror image), so a mode is the same physical frequency
whether the window is sampled every 6, 12 or 24 minutes: the same weights
read any of them. Zero padding puts a jump next to the current point that
the prediction is read from; the mirror makes the window continuous there.

With a handful of modes on a window of tens of points, the truncated
transform and its inverse are small real matrix products (the DFT basis at
those modes), which is several times cheaper on a CPU than a full FFT and its
complex bookkeeping, and equal to ``irfft(W * rfft(x))`` on the kept modes.
Channels stay last throughout, so every pointwise layer is one matrix product.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .base import COMMON, ModelConfig, ModelError, WorldModel, n_inputs

#: ``pad``: how the non-periodic window meets the Fourier basis. "zero" (the default, the usual FNO
#: padding) appends ``pad_fraction`` of the window in zeros. "even" appends the window mirrored, a
#: continuous periodic extension with no jump next to the current point the prediction is read
#: from: without the balances, over 3 training seeds on 50 held-out batches its open-loop rollouts
#: drift less and vary less between seeds (results/families-v1), at twice the points per layer.
#: ``balances=1`` (operators.base.BALANCES): the volume and dilution terms of the fed-batch balances
#: are given, the network learns the rest. Over 3 seeds on 50 held-out batches it lowers the FNO's
#: full-rollout X, P and V error and its seed spread, and turns the predicted yield change of more
#: sugar from the wrong sign to the right one on 2 of 3 seeds (results/families-v1); for the MLP and
#: LSTM it did not lower the P error, so their default stays off.
DEFAULTS = {"width": 32, "modes": 5, "layers": 4, "pad_fraction": 0.25, "pad": "zero", "balances": 1}


def dft_basis(n: int, modes: int, dtype=torch.float32, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward (2k, n) and inverse (n, 2k) real bases of the lowest k = min(modes, n//2 + 1) modes.

    Forward rows interleave (Re X_0, Im X_0, Re X_1, ...), X_m = (1/n) sum_j x_j exp(-2 pi i m j / n).
    Inverse: x_j = sum_m c_m Re(X_m exp(2 pi i m j / n)), c_0 = 1, c_m = 2 below Nyquist,
    i.e. ``irfft(X, n, norm="forward")`` of a spectrum that is zero above k.
    """
    k = min(modes, n // 2 + 1)
    j = torch.arange(n, dtype=torch.float64, device=device)
    m = torch.arange(k, dtype=torch.float64, device=device)
    ang = 2 * math.pi * m[:, None] * j[None, :] / n                         # (k, n)
    fwd = torch.stack([torch.cos(ang), -torch.sin(ang)], dim=1).reshape(2 * k, n) / n
    c = torch.full((k,), 2.0, dtype=torch.float64, device=device)
    c[0] = 1.0
    if n % 2 == 0 and k == n // 2 + 1:
        c[-1] = 1.0
    inv = torch.stack([c[:, None] * torch.cos(ang), -c[:, None] * torch.sin(ang)], dim=1).reshape(2 * k, n).T
    return fwd.to(dtype), inv.contiguous().to(dtype)


class SpectralConv1d(nn.Module):
    """y = irfft(W * rfft(x)) on the lowest modes (complex weights, channels in x out), channels last."""

    def __init__(self, width: int, modes: int) -> None:
        super().__init__()
        self.modes = modes
        scale = 1.0 / (width * width)
        self.weight = nn.Parameter(scale * torch.randn(width, width, modes, 2))

    def spectrum(self, x: torch.Tensor, fwd: torch.Tensor) -> torch.Tensor:
        """The mixed spectrum (B, 2k, C_out) of x (B, n, C_in), rows as ``dft_basis``'s."""
        k = fwd.shape[0] // 2
        b, _, c = x.shape
        xf = (fwd @ x).reshape(b, k, 2 * c)                                 # per mode [Re | Im]
        wr = self.weight[:, :, :k, 0].permute(2, 0, 1)                      # (k, C_in, C_out)
        wi = self.weight[:, :, :k, 1].permute(2, 0, 1)
        # [Re, Im] (1 x 2C) @ [[wr, wi], [-wi, wr]] = [Re wr - Im wi, Re wi + Im wr]: one product per mode
        block = torch.cat([torch.cat([wr, wi], dim=2), torch.cat([-wi, wr], dim=2)], dim=1)
        y = torch.bmm(xf.transpose(0, 1), block)                            # (k, B, 2C_out)
        return y.transpose(0, 1).reshape(b, 2 * k, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:   # x: (B, n, C)
        fwd, inv = dft_basis(x.shape[1], self.modes, x.dtype, x.device)
        return inv @ self.spectrum(x, fwd)


class FNO(WorldModel):
    """FNO world model."""

    family = "fno"
    defaults = {**COMMON, **DEFAULTS}
    limits = {"width": (int, 1, 1024), "modes": (int, 1, 256), "layers": (int, 1, 32),
              "pad_fraction": (float, 0.0, 4.0)}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__(config)
        hp = self.hyper
        w = hp["width"]
        self.modes = hp["modes"]
        self.pad_fraction = hp["pad_fraction"]
        if hp["pad"] not in ("zero", "even"):
            raise ModelError(f"fno pad must be 'zero' or 'even' (got {hp['pad']!r})")
        self.pad = hp["pad"]
        self.lift = nn.Linear(n_inputs(config), w)
        self.spectral = nn.ModuleList(SpectralConv1d(w, hp["modes"]) for _ in range(hp["layers"]))
        self.pointwise = nn.ModuleList(nn.Linear(w, w) for _ in range(hp["layers"]))
        self.head = nn.Sequential(nn.Linear(w + 1, 2 * w), nn.GELU(), nn.Linear(2 * w, len(config.states)))
        self._bases: dict = {}

    def _basis(self, n: int, x: torch.Tensor):
        key = (n, x.dtype, x.device)
        if key not in self._bases:
            self._bases[key] = dft_basis(n, self.modes, x.dtype, x.device)
        return self._bases[key]

    @staticmethod
    def _inner_inplace(x, layers, fwd, inv):
        """The inner layers' x + gelu(inv @ spectrum(x) + pw(x)) without autograd, in reused buffers.

        The same sums in the same order as the autograd path (bit-identical outputs),
        but a fresh (batch x points x width) buffer per operation costs its page
        faults, which dominate a CPU rollout at large batches. Overwrites ``x``
        from the second layer on: ``core`` passes its own padded copy.
        """
        y, a = torch.empty_like(x), torch.empty_like(x)
        flat = (-1, x.shape[-1])
        for spec, pw in layers:
            torch.addmm(pw.bias, x.view(flat), pw.weight.t(), out=y.view(flat))     # pw(x)
            torch.matmul(inv, spec.spectrum(x, fwd), out=a)
            y.add_(a)
            torch.ops.aten.gelu_(y)
            y.add_(x)
            x, y = y, x
        return x

    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        n = z.shape[1]
        x = self.lift(z)                                                    # (B, n, w)
        if self.pad == "even":
            x = torch.cat([x, x.flip(1)], dim=1)                            # mirrored: periodic and continuous
        else:
            x = nn.functional.pad(x, (0, 0, 0, max(1, int(math.ceil(self.pad_fraction * n)))))
        fwd, inv = self._basis(x.shape[1], x)
        *inner, (spec, pw) = zip(self.spectral, self.pointwise)
        if torch.is_grad_enabled():
            for sp, p in inner:
                x = x + nn.functional.gelu(inv @ sp.spectrum(x, fwd) + p(x))
        else:
            x = self._inner_inplace(x, inner, fwd, inv)
        # the last layer: only the current point is read
        xc = x[:, n - 1]
        x = xc + nn.functional.gelu((inv[n - 1] @ spec.spectrum(x, fwd)) + pw(xc))
        return self.head(torch.cat([x, dt_next], dim=-1))
