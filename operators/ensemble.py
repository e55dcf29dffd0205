"""An ensemble of K world models of one family as one model: the members' mean, their spread, each member.

The members share the channels, the history window and the normalisation
statistics (one training set; seeds differ, and with ``bootstrap`` each
member draws its training windows from its own resample of the training
batches). The ensemble is a :class:`~operators.base.WorldModel`: ``forward``
is the mean of the members' one-step predictions, ``rollout`` the mean of
the members' own open-loop rollouts (each member feeds back its own
predictions), both differentiable in the actions. What an uncertainty-aware
agent needs besides:

- ``member_forward(h, dt) -> (K, B, S)`` (``member_advance(h, dt, memory)`` within a stepped rollout,
  ``WorldModel.advance``) and ``member_rollouts(h, a, dts) ->
  (K, B, T, S)``: every member, evaluated together;
- ``spread(preds) -> (..., S)``: the members' standard deviation times the
  per-channel ``spread_scale`` calibrated on the validation batches (so
  that +-2 spreads hold 95 % of the validation rollout points; 1 if
  uncalibrated);
- ``disagreement(preds) -> (...)``: one number per sample, the norm over
  channels of the members' standard deviation in units of each channel's
  typical change per step (the MOPO penalty; MOReL cuts where it passes a
  threshold).

Members are evaluated together, not looped: their weights are stacked
(K, ...) and every layer is one batched matrix product over the members
(FNO and MLP; the LSTM's recurrence loops over members, and stateful LSTM
members each carry their own memory through a rollout). One checkpoint
folder (``config.json`` naming ``family: "ensemble"`` and, in scalar
``hyper`` entries, the members' family, hyper-parameters and seeds; ``model.safetensors`` holding
``members.<k>.<name>``) loads with ``operators.load`` / ``load_pretrained``.
"""
from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from .base import History, ModelConfig, ModelError, Rolling, WorldModel, encode_points

FAMILY = "ensemble"


def _keyed(hp: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in hp.items() if k.startswith(prefix)}


def member_config(config: ModelConfig, k: int) -> ModelConfig:
    """The k-th member's own config, as ``operators.load`` reads a single model's."""
    hp = config.hyper
    return dataclasses.replace(config, family=hp["family"], hyper=_keyed(hp, "member."),
                               training={**config.training, "seed": hp[f"seed.{k}"]})


def ensemble_config(members: list[WorldModel], spread_scale=None, bootstrap: bool = False) -> ModelConfig:
    """The config of an ensemble of ``members`` (one family, one set of channels and statistics).

    Its ``hyper`` holds scalars only: ``family``, ``members``, ``bootstrap``, each member
    hyper-parameter as ``member.<name>``, each member's training seed as ``seed.<k>`` and the
    calibrated spread factor of each state channel as ``spread_scale.<channel>``.
    """
    first = members[0].config
    for m in members[1:]:
        c = m.config
        same = (c.family, c.hyper, c.states, c.actions, c.history_hours, c.train_dt_h, c.stats, c.dataset)
        if same != (first.family, first.hyper, first.states, first.actions, first.history_hours, first.train_dt_h,
                    first.stats, first.dataset):
            raise ModelError("ensemble members must share family, hyper-parameters, channels, window, statistics "
                             "and training data")
    scale = [1.0] * len(first.states) if spread_scale is None else [float(v) for v in spread_scale]
    hyper = {"family": first.family, "members": len(members), "bootstrap": bool(bootstrap),
             **{f"member.{k}": v for k, v in members[0].hyper.items()},
             **{f"seed.{k}": m.config.training.get("seed", k) for k, m in enumerate(members)},
             **{f"spread_scale.{c}": v for c, v in zip(first.states, scale)}}
    training = {k: v for k, v in first.training.items() if k != "seed"}
    return dataclasses.replace(first, family=FAMILY, hyper=hyper, training=training)


def _lin(P: dict, name: str, x: torch.Tensor) -> torch.Tensor:
    """Stacked linear layer: x (K, ..., in) -> (K, ..., out) with weights (K, out, in), biases (K, out)."""
    w, b = P[f"{name}.weight"], P[f"{name}.bias"]
    k, shape = x.shape[0], x.shape[1:-1]
    y = torch.baddbmm(b[:, None], x.reshape(k, -1, x.shape[-1]), w.transpose(1, 2))
    return y.reshape((k,) + shape + (w.shape[1],))


class Ensemble(WorldModel):
    """K world models of one family, evaluated together."""

    family = FAMILY

    def __init__(self, config: ModelConfig) -> None:
        nn.Module.__init__(self)
        from .registry import FAMILIES

        hp = config.hyper
        if not isinstance(hp.get("family"), str) or hp["family"] not in FAMILIES:
            raise ModelError(f"unknown ensemble member family {hp.get('family')!r} (choose {', '.join(FAMILIES)})")
        k = hp.get("members")
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 64:
            raise ModelError(f"ensemble members must be an integer in 1 .. 64 (got {k!r})")
        missing = [f"seed.{i}" for i in range(k) if f"seed.{i}" not in hp]
        if missing:
            raise ModelError(f"an ensemble of {k} members needs the seeds {', '.join(missing)}")
        scale = [hp.get(f"spread_scale.{c}", 1.0) for c in config.states]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
                   for v in scale):
            raise ModelError(f"spread_scale must be positive numbers (got {scale!r})")
        self.config = config
        self.hyper = dict(hp)
        self.member_family = hp["family"]
        self.members = nn.ModuleList(FAMILIES[hp["family"]](member_config(config, i)) for i in range(k))
        #: whether the members carry a memory through a rollout (``operators.lstm``'s stateful option)
        self.stateful = bool(getattr(self.members[0], "stateful", 0))
        self.register_buffer("spread_scale", torch.tensor(scale, dtype=torch.float32), persistent=False)
        self._cache: tuple | None = None
        #: batch rows per stacked evaluation without autograd (larger batches go in pieces of this size)
        self.chunk = 128

    @classmethod
    def from_members(cls, members: list[WorldModel], spread_scale=None, bootstrap: bool = False) -> Ensemble:
        """An ensemble holding copies of ``members``' weights (eval mode)."""
        ens = cls(ensemble_config(members, spread_scale, bootstrap))
        for mine, theirs in zip(ens.members, members):
            mine.load_state_dict(theirs.state_dict())
        return ens.eval()

    # -- what the members share
    @property
    def k(self) -> int:
        return len(self.members)

    def __getattr__(self, name: str):
        if name in ("state_mean", "state_std", "action_mean", "action_std", "rate_std", "lower"):
            return getattr(self.members[0], name)
        return super().__getattr__(name)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- stacked weights
    def _stacked(self) -> dict:
        """Every member parameter stacked (K, ...), and the FNO's spectral blocks; cached while frozen."""
        params = [dict(m.named_parameters()) for m in self.members]
        grad = torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters())
        key = tuple((id(p), p._version) for d in params for p in d.values())
        if not grad and self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        P = {name: torch.stack([d[name] for d in params]) for name in params[0]}
        if self.member_family == "fno":
            for i in range(len(self.members[0].spectral)):
                w = P[f"spectral.{i}.weight"]                                   # (K, Cin, Cout, modes, 2)
                wr, wi = w[..., 0].permute(0, 3, 1, 2), w[..., 1].permute(0, 3, 1, 2)   # (K, modes, Cin, Cout)
                P[f"spectral.{i}.block"] = torch.cat([torch.cat([wr, wi], dim=3), torch.cat([-wi, wr], dim=3)], dim=2)
        if not grad:
            self._cache = (key, P)
        return P

    # -- the members together
    def _encode(self, states: torch.Tensor, actions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``WorldModel.encode`` for states (K, B, n, S) under actions (K, B, n, A) and shared times (B, n)."""
        return encode_points(self.members[0], states, actions, t)

    def _core_fno(self, P: dict, z: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        t0 = self.members[0]
        n = z.shape[2]
        x = _lin(P, "lift", z)                                                  # (K, B, n, w)
        if t0.pad == "even":
            x = torch.cat([x, x.flip(2)], dim=2)
        else:
            x = nn.functional.pad(x, (0, 0, 0, max(1, int(math.ceil(t0.pad_fraction * n)))))
        fwd, inv = t0._basis(x.shape[2], x)
        layers = len(t0.spectral)
        kk, b = x.shape[0], x.shape[1]

        def spectrum(i: int, x: torch.Tensor) -> torch.Tensor:     # (K, B, 2k, C_out), rows as dft_basis's
            block = P[f"spectral.{i}.block"]                                    # (K, modes, 2C, 2C)
            m = fwd.shape[0] // 2
            xf = (fwd @ x).reshape(kk, b, m, -1).permute(0, 2, 1, 3).reshape(kk * m, b, -1)
            y = torch.bmm(xf, block[:, :m].reshape(kk * m, block.shape[2], block.shape[3]))
            return y.reshape(kk, m, b, -1).permute(0, 2, 1, 3).reshape(kk, b, 2 * m, -1)

        if torch.is_grad_enabled():
            for i in range(layers - 1):
                x = x + nn.functional.gelu(inv @ spectrum(i, x) + _lin(P, f"pointwise.{i}", x))
        else:                 # FNO._inner_inplace's sums in two reused buffers (fresh ones cost page faults)
            x = x.contiguous()
            y, a = torch.empty_like(x), torch.empty_like(x)
            flat = (kk, -1, x.shape[-1])
            for i in range(layers - 1):
                w, bias = P[f"pointwise.{i}.weight"], P[f"pointwise.{i}.bias"]
                torch.baddbmm(bias[:, None], x.view(flat), w.transpose(1, 2), out=y.view(flat))
                torch.matmul(inv, spectrum(i, x), out=a)
                y.add_(a)
                torch.ops.aten.gelu_(y)
                y.add_(x)
                x, y = y, x
        xc = x[:, :, n - 1]
        last = layers - 1
        x = xc + nn.functional.gelu((inv[n - 1] @ spectrum(last, x)) + _lin(P, f"pointwise.{last}", xc))
        hid = nn.functional.gelu(_lin(P, "head.0", torch.cat([x, dt], dim=-1)))
        return _lin(P, "head.2", hid)

    def _core_mlp(self, P: dict, z: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        from .mlp import resample_window

        t0 = self.members[0]
        kk, b = z.shape[:2]
        x = resample_window(z.reshape((kk * b,) + z.shape[2:]), t0.n_in).reshape(kk, b, -1)
        x = torch.cat([x, dt], dim=-1)
        linears = [i for i, layer in enumerate(t0.net) if isinstance(layer, nn.Linear)]
        for i in linears[:-1]:
            x = nn.functional.gelu(_lin(P, f"net.{i}", x))
        return _lin(P, f"net.{linears[-1]}", x)

    def _member_step(self, states: torch.Tensor, actions: torch.Tensor, t: torch.Tensor,
                     dt_next: torch.Tensor, memory=None) -> tuple[torch.Tensor, object]:
        """Every member's next state (K, B, S) from its own states (K, B, n, S), shared times, and actions
        shared (B, n, A) or its own (K, B, n, A); and, for stateful members (``operators.lstm``), each
        member's memory after it (``memory``: the memories the step before left, None at a rollout's start)."""
        kk, b = states.shape[:2]
        if actions.dim() == 3:
            actions = actions.expand((kk,) + actions.shape)
        if b > self.chunk and not torch.is_grad_enabled() and not self.stateful:   # cache-sized pieces
            dt_next = dt_next.reshape(-1).expand(b)
            return torch.cat([self._member_step(states[:, i:i + self.chunk], actions[:, i:i + self.chunk],
                                                t[i:i + self.chunk], dt_next[i:i + self.chunk])[0]
                              for i in range(0, b, self.chunk)], dim=1), None
        if self.stateful and memory is not None:      # only the last point is read: encode it from the last two
            states, actions, t = states[..., -2:, :], actions[..., -2:, :], t[:, -2:]
        m0 = self.members[0]
        dt = dt_next.reshape(-1, 1).to(states.dtype)
        physical, states = states, m0.warp(states)          # the members' own units (``WorldModel.warp``)
        z = self._encode(states, actions, t)
        P = self._stacked()
        dtk = (dt / 0.2).expand(kk, -1, -1)
        if self.member_family == "fno":
            core = self._core_fno(P, z, dtk)
        elif self.member_family == "mlp":
            core = self._core_mlp(P, z, dtk)
        elif self.stateful:                      # a recurrence: one member at a time, each with its memory
            steps = [m.recur(z[i], dt / 0.2, None if memory is None else memory[i])
                     for i, m in enumerate(self.members)]
            core, memory = torch.stack([c for c, _ in steps]), [m for _, m in steps]
        else:
            core = torch.stack([m.core(z[i], dt / 0.2) for i, m in enumerate(self.members)])
        rate = (core + _lin(P, "skip", z[:, :, -1])) * m0.rate_std
        if m0.balances:
            flat = History(physical[:, :, -1].reshape(kk * b, 1, -1), actions[:, :, -1:].reshape(kk * b, 1, -1),
                           t[:, -1:].repeat(kk, 1))
            rate = m0._balanced(flat, rate.reshape(kk * b, -1), dt.repeat(kk, 1)).reshape(kk, b, -1)
        return m0.unwarp(torch.maximum(states[:, :, -1] + dt * rate, m0.lower)), memory

    def member_forward(self, h: History, dt_next: torch.Tensor) -> torch.Tensor:
        """Every member's state (K, B, S) at t_k + dt_next after the history's last point."""
        return self.member_advance(h, dt_next)[0]

    def start(self, h: History) -> Rolling:
        """Stateful members read the window's points before its last here, each member once (``LSTM.start``)."""
        if not self.stateful:
            return super().start(h)
        states = self.members[0].warp(h.states.expand((self.k,) + h.states.shape))
        z = self._encode(states, h.actions.expand((self.k,) + h.actions.shape), h.t)
        prefix = [m.prefix(z[i]) for i, m in enumerate(self.members)]
        return Rolling(h, None if prefix[0] is None else prefix)

    def member_advance(self, h: History, dt_next: torch.Tensor, memory=None) -> tuple[torch.Tensor, object]:
        """``member_forward`` within a stepped rollout from one shared history (``WorldModel.advance``)."""
        return self._member_step(h.states.expand((self.k,) + h.states.shape), h.actions, h.t, dt_next, memory)

    def advance(self, h: History, dt_next: torch.Tensor, memory=None) -> tuple[torch.Tensor, object]:
        """The members' mean next state from a shared history, and their memories."""
        p, memory = self.member_advance(h, dt_next, memory)
        return p.mean(dim=0), memory

    def member_rollouts(self, h: History, future_actions: torch.Tensor, dts: torch.Tensor,
                        feedback=None) -> torch.Tensor:
        """Every member's own rollout (K, B, T, S), as ``WorldModel.rollout``; differentiable. With
        ``feedback`` each member's actions follow its own states (the loop's state becomes (K, B))."""
        states = h.states.expand((self.k,) + h.states.shape)
        actions, t = h.actions.clone(), h.t            # shared (B, n, A); per member (K, B, n, A) with feedback
        if feedback is not None:
            actions = actions.expand((self.k,) + actions.shape).clone()
        out, memory = [], self.start(h).memory      # stateful members read the window here (``start``)
        for j in range(future_actions.shape[1]):
            a = future_actions[:, j]
            if feedback is not None:
                a = feedback(t[:, -1], states[:, :, -1], a.expand((self.k,) + a.shape))
            actions = torch.cat([actions[..., :-1, :], a[..., None, :]], dim=-2)
            nxt, memory = self._member_step(states, actions, t, dts[:, j], memory)
            out.append(nxt)
            states = torch.cat([states[:, :, 1:], nxt[:, :, None]], dim=2)
            actions = torch.cat([actions[..., 1:, :], a[..., None, :]], dim=-2)
            t = torch.cat([t[:, 1:], t[:, -1:] + dts[:, j:j + 1]], dim=1)
        return torch.stack(out, dim=2)

    def forward(self, h: History, dt_next: torch.Tensor) -> torch.Tensor:
        """The members' mean next state (B, S)."""
        return self.member_forward(h, dt_next).mean(dim=0)

    def rollout(self, h: History, future_actions: torch.Tensor, dts: torch.Tensor, feedback=None) -> torch.Tensor:
        """The mean (B, T, S) of the members' own rollouts."""
        return self.member_rollouts(h, future_actions, dts, feedback).mean(dim=0)

    def spread(self, preds: torch.Tensor) -> torch.Tensor:
        """The calibrated spread (..., S) of member predictions (K, ..., S): their std times ``spread_scale``."""
        return preds.std(dim=0, unbiased=preds.shape[0] > 1) * self.spread_scale

    def disagreement(self, preds: torch.Tensor, dt_h: float | None = None) -> torch.Tensor:
        """One number per sample (...): the norm over channels of the members' std in per-step units."""
        dt_h = dt_h or self.config.train_dt_h
        w = self.members[0].warp(preds)
        return (w.std(dim=0, unbiased=preds.shape[0] > 1) / (self.rate_std * dt_h)).norm(dim=-1)

    def predict(self, h: History, dt_next: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, calibrated spread), each (B, S), of the next state."""
        p = self.member_forward(h, dt_next)
        return p.mean(dim=0), self.spread(p)
