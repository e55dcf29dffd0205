"""The world-model contract shared by every family (FNO, MLP, LSTM).

A world model W maps a history of (state, action) pairs and a query interval
to the next state:

    W([(s_i, a_i, t_i)], i = k-n+1 .. k ;  dt) -> s(t_k + dt)

where a_i is the action held over (t_i, t_i+1] (so a_k is the action for the
interval being predicted) and the history spans ``history_hours`` on a uniform
grid (n points at the data's sampling interval; the families meet other
intervals each in their own way). A model predicts the state's mean rate of
change over the interval, so the interval is an input and a model can be asked
about other rates. Everything is a torch module: whole batches of histories
go through at once and rollouts are differentiable in the actions.

State and action channels, normalisation statistics, the training data's
fingerprint and the schema version travel with the model (``config.json``
next to ``model.safetensors``; no pickle anywhere).
"""
from __future__ import annotations

import json
import numbers
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pendata import schema
from pendata.schema import BATCH_HOURS, window_points

#: the default world-model state: what the reward (V, P) and the plant's
#: dynamics need, all of it measured or assayed in a real plant; the acid and
#: base flows are the pH loop's (the plant's), and V integrates them
STATES = ("S", "DO2", "X", "P", "V", "pH", "T", "PAA", "NH3", "viscosity", "CO2outgas", "O2", "Fa", "Fb")
#: a world model's inputs: IndPenSim's seven manipulated inputs in physical units, the agent's six
#: actions (``pendata.env.ENV_ACTIONS``, deviations from the recipe) plus the PAA feed, which the
#: plant's PAA loop sets; ``pendata.env.deviation_inputs`` maps actions onto them (numpy or torch)
MODEL_INPUTS = ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw", "Fpaa")
#: channels that cannot be negative (concentrations, volume, flows): predictions are
#: clamped at zero, as the plant floors its states (a learned sugar otherwise drifts
#: below zero and drags the production it controls with it)
NONNEGATIVE = frozenset({"S", "DO2", "X", "P", "V", "PAA", "NH3", "viscosity", "CO2outgas", "O2", "Fa", "Fb",
                         "Fc", "Fh"})
#: per-point time features: culture time (h / 230) and the sampling interval (h / 0.2)
N_TIME = 2
#: the fed-batch material balances a model can be given (hyper ``balances=1``): the broth volume
#: changes by the metered flows in minus the discharge, and every dissolved or suspended
#: concentration is diluted by the inflow, whatever the biology does; the network learns the rest
#: (reaction, evaporation, the discharge's density correction). Oil adds no volume in IndPenSim.
#: Flows named here may be actions (held over the interval) or states (the loops' acid and base,
#: whose value at a point is their flow over the interval before it: the predicted next one is used).
BALANCES = {"volume": "V", "inflows": ("Fs", "Fw", "Fpaa", "Fa", "Fb"), "outflows": ("discharge",),
            "diluted": ("S", "X", "P", "PAA", "NH3")}
#: hyper-parameters every family takes: a checkpoint that does not name one was trained with this
#: value (written before the option existed), so a family changes its default in its own defaults
#: ``clock``: whether a model reads the culture time (h / 230) as an input; without it the dynamics must
#: come from the states and inputs alone (the plant's equations do not read the clock: its schedule is
#: in the inputs), and a rate cannot be learned as a function of time that holds only along the recipe
#: ``sugar_scale`` (g/L): when positive, the model reads, predicts and is scored on the sugar S as
#: w = asinh(S / sugar_scale), linear below the scale and logarithmic above it. In the production phase S
#: sits at 0.0005-0.0025 g/L, where IndPenSim's production rate is a Gaussian of S (mean 0.002, sd 0.0015
#: g/L) and the feed moves yield through it; in units of S's spread over a batch (0.5 g/L, the early
#: phase's sugar) that range is a few thousandths. On development seeds it did not improve the response or
#: the action gradient, alone or with pulse pairs (results/response-ablation-v2), so it stays off. 0: S as it is
#: ``action_rates``: 1: each history point also reads its actions' change from the point before (in units of
#: the actions' spread). An input's step acts on the next interval at once (a 10 % cut in aeration raises the
#: off-gas and dissolved CO2 by about 8 % within one 12-min step), and a model that sees only the actions'
#: levels must difference them out of the window, which the FNO's few Fourier modes blur (fno-pensim-v8's
#: one-step answer to such a step is about none of the plant's: ``operators.response.step_gains``). 0: levels only
COMMON = {"balances": 0, "clock": 1, "sugar_scale": 0.0, "action_rates": 0}
#: the channel ``sugar_scale`` warps
WARPED = "S"


def warp_index(hyper: dict, states) -> tuple[int | None, float]:
    """(index of the warped channel in ``states``, its scale) under resolved ``hyper``; (None, 0) if none."""
    c = hyper.get("sugar_scale", 0.0)
    if isinstance(c, bool) or not isinstance(c, (int, float)) or not (0.0 <= c < float("inf")):
        raise ModelError(f"sugar_scale must be a number of g/L >= 0 (got {c!r})")
    if not c:
        return None, 0.0
    if WARPED not in states:
        raise ModelError(f"sugar_scale needs the state {WARPED}")
    return list(states).index(WARPED), float(c)


def warp_array(x: np.ndarray, index: int | None, scale: float) -> np.ndarray:
    """``WorldModel.warp`` on a numpy array (..., S) of physical states."""
    if index is None:
        return x
    x = np.array(x, dtype=np.float64, copy=True)
    x[..., index] = np.arcsinh(x[..., index] / scale)
    return x


def _finite(v) -> bool:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
        return False
    return isinstance(v, numbers.Integral) or bool(np.isfinite(v))


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def n_inputs(config: ModelConfig) -> int:
    """Channels per history point: states, their rates of change, actions (and their changes, with the
    common hyper-parameter ``action_rates``), time features."""
    a = len(config.actions)
    return 2 * len(config.states) + a * (1 + action_rates(config.hyper)) + N_TIME


def action_rates(hyper: dict) -> int:
    """The ``action_rates`` switch of (resolved or given) hyper-parameters: 0 or 1 (ModelError otherwise)."""
    v = {**COMMON, **hyper}["action_rates"]
    if isinstance(v, bool) or v not in (0, 1):
        raise ModelError(f"action_rates must be 0 or 1 (got {v!r})")
    return int(v)


def encode_points(m: WorldModel, states: torch.Tensor, actions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``WorldModel.encode`` for states (..., n, S) and actions (..., n, A) at times (B, n) that broadcast
    against them (an ensemble's members share the times)."""
    zs = (states - m.state_mean) / m.state_std
    za = (actions - m.action_mean) / m.action_std
    dt = torch.diff(t, dim=-1, prepend=t[..., :1] - m.config.train_dt_h)
    rate = torch.diff(states, dim=-2) / dt[..., 1:, None].clamp_min(1e-6) / m.rate_std
    zr = torch.cat([rate[..., :1, :], rate], dim=-2) if rate.shape[-2] else torch.zeros_like(zs)
    time = torch.stack([t / BATCH_HOURS * m.clock, dt / 0.2], dim=-1).expand(zs.shape[:-1] + (N_TIME,))
    parts = [zs, zr, za]
    if m.action_rates:
        parts.append(torch.diff(za, dim=-2, prepend=za[..., :1, :]))
    return torch.cat([*parts, time], dim=-1)


class ModelError(ValueError):
    """A checkpoint or input that cannot be used; the message names it."""


@dataclass(frozen=True)
class ModelConfig:
    """What a world model was built with; round-trips through config.json."""

    family: str
    hyper: dict
    states: tuple[str, ...] = STATES
    actions: tuple[str, ...] = MODEL_INPUTS
    history_hours: float = 4.0
    train_dt_h: float = 0.2
    stats: dict = field(default_factory=dict)       # state/action mean+std, rate std
    dataset: dict = field(default_factory=dict)     # id and fingerprint of the training data
    training: dict = field(default_factory=dict)    # the training config
    schema_version: int = schema.SCHEMA_VERSION

    def __post_init__(self) -> None:
        # every field is checked here, so a config.json that parses but holds a wrong type or a
        # non-finite statistic is one ModelError naming the field, never a TypeError (or NaN) later
        if not isinstance(self.family, str) or not self.family:
            raise ModelError(f"config family must be a family name (got {self.family!r})")
        if not isinstance(self.hyper, dict):
            raise ModelError(f"config hyper must be a mapping (got {self.hyper!r})")
        for k, v in self.hyper.items():
            if not isinstance(k, str) or not (isinstance(v, (str, bool, int)) or _finite(v)):
                raise ModelError(f"config hyper {k!r} must be a number, a string or a boolean (got {v!r})")
        for name in ("history_hours", "train_dt_h"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= BATCH_HOURS:
                raise ModelError(f"config {name} must be a number of hours in (0, {BATCH_HOURS:g}] (got {v!r})")
        for name in ("states", "actions"):
            v = getattr(self, name)
            if (not isinstance(v, (tuple, list)) or not v or any(not isinstance(c, str) for c in v)
                    or len(set(v)) != len(v)):
                raise ModelError(f"config {name} must be a non-empty list of distinct channel names (got {v!r})")
        if any(not isinstance(c, str) for c in (*self.states, *self.actions)):
            raise ModelError("config states and actions must be channel names")
        if not isinstance(self.stats, dict):
            raise ModelError(f"config stats must be a mapping of normalisation statistics (got {self.stats!r})")
        sizes = {"state_mean": len(self.states), "state_std": len(self.states), "rate_std": len(self.states),
                 "action_mean": len(self.actions), "action_std": len(self.actions)}
        for k, v in self.stats.items():
            if k not in sizes:
                raise ModelError(f"config stats {k!r} is not a statistic (choose {', '.join(sizes)})")
            if (not isinstance(v, (list, tuple)) or len(v) != sizes[k] or not all(map(_finite, v))
                    or (k.endswith("_std") and min(v) <= 0)):
                raise ModelError(f"config stats {k} must be {sizes[k]} finite numbers"
                                 f"{', all positive' if k.endswith('_std') else ''} (got {_short(v)})")
        for name in ("dataset", "training"):
            if not isinstance(getattr(self, name), dict):
                raise ModelError(f"config {name} must be a mapping (got {getattr(self, name)!r})")
        if isinstance(self.schema_version, bool) or not isinstance(self.schema_version, int):
            raise ModelError(f"config schema_version must be an integer (got {self.schema_version!r})")

    def to_json(self) -> str:
        d = asdict(self)
        d["states"] = list(self.states)
        d["actions"] = list(self.actions)
        return json.dumps(d, indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> ModelConfig:
        d = json.loads(text)
        for k in ("states", "actions"):
            if isinstance(d[k], list):       # anything else is refused by the checks, not coerced
                d[k] = tuple(d[k])
        return cls(**d)

    @property
    def n_history(self) -> int:
        """History points at the training interval."""
        return window_points(self.history_hours, self.train_dt_h)


@dataclass
class History:
    """A batch of histories: states (B, n, S), actions (B, n, A), times (B, n), physical units."""

    states: torch.Tensor
    actions: torch.Tensor
    t: torch.Tensor

    def __post_init__(self) -> None:
        if self.states.ndim != 3 or self.actions.ndim != 3 or self.t.ndim != 2:
            raise ModelError("history tensors must be (batch, points, channels) and times (batch, points)")
        if self.states.shape[:2] != self.actions.shape[:2] or self.states.shape[:2] != self.t.shape:
            raise ModelError(f"history shapes disagree: states {tuple(self.states.shape)}, actions "
                             f"{tuple(self.actions.shape)}, times {tuple(self.t.shape)}")


@dataclass
class Rolling:
    """Where a stepped rollout stands (``WorldModel.start`` / ``step``): the history window in physical
    units (its last action slot is the last step's, replaced at the next) and the family's memory of the
    points before it (None for a model that reads its window only)."""

    history: History
    memory: object = None


class WorldModel(nn.Module):
    """Base class: normalisation, the rate formulation, rollouts, save and load."""

    family = "base"
    #: the family's hyper-parameters (config.hyper overrides them; training writes them all out)
    defaults: dict = {}
    #: the range of each numeric hyper-parameter: (type, lowest, highest); a value outside is refused
    limits: dict = {}

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        s, a = len(config.states), len(config.actions)
        st = config.stats
        for name, size, default in (("state_mean", s, 0.0), ("state_std", s, 1.0), ("action_mean", a, 0.0),
                                    ("action_std", a, 1.0), ("rate_std", s, 1.0)):
            vals = st.get(name, [default] * size)
            self.register_buffer(name, torch.tensor(vals, dtype=torch.float32))
        lower = [0.0 if c in NONNEGATIVE else -float("inf") for c in config.states]
        self.register_buffer("lower", torch.tensor(lower, dtype=torch.float32), persistent=False)
        #: a linear path from the current point (its state, rate and action) to the predicted
        #: rate, zero at first: rate persistence and linear relations need no network precision
        #: (the balances, when given, are added exactly; see BALANCES)
        self.skip = nn.Linear(n_inputs(config), s)
        nn.init.zeros_(self.skip.weight)
        nn.init.zeros_(self.skip.bias)
        #: every hyper-parameter as this model reads it
        self.hyper = self.resolved_hyper(config)
        self.check_hyper(self.hyper)
        self.balances = self.hyper["balances"]
        if self.balances not in (0, 1):
            raise ModelError(f"balances must be 0 or 1 (got {self.balances!r})")
        if self.balances:
            self._balance_index(config)
        self.clock = self.hyper["clock"]
        if self.clock not in (0, 1):
            raise ModelError(f"clock must be 0 or 1 (got {self.clock!r})")
        self.action_rates = action_rates(self.hyper)
        self._warp_i, self.sugar_scale = warp_index(self.hyper, config.states)
        if self._warp_i is not None and self.balances:
            self._dil_w = self._dil.index(self._warp_i) if self._warp_i in self._dil else None

    def warp(self, states: torch.Tensor) -> torch.Tensor:
        """Physical states (..., S) in the model's own units: S as asinh(S / sugar_scale) (``COMMON``)."""
        i = self._warp_i
        if i is None:
            return states
        return torch.cat([states[..., :i], torch.asinh(states[..., i:i + 1] / self.sugar_scale),
                          states[..., i + 1:]], dim=-1)

    def unwarp(self, w: torch.Tensor) -> torch.Tensor:
        """The inverse of ``warp``."""
        i = self._warp_i
        if i is None:
            return w
        return torch.cat([w[..., :i], self.sugar_scale * torch.sinh(w[..., i:i + 1]), w[..., i + 1:]], dim=-1)

    @classmethod
    def check_hyper(cls, hyper: dict) -> None:
        """Refuse a numeric hyper-parameter outside the family's limits (ModelError)."""
        for key, (kind, lo, hi) in cls.limits.items():
            if key not in hyper:
                continue
            v = hyper[key]
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and (kind is float or isinstance(v, int))
            if not (ok and lo <= v <= hi):
                raise ModelError(f"{cls.family} {key} must be {'an integer' if kind is int else 'a number'} "
                                 f"in {lo:g} .. {hi:g} (got {v!r})")

    @classmethod
    def resolved_hyper(cls, config: ModelConfig) -> dict:
        """config.hyper over the family's defaults; a common key it does not name reads as COMMON's."""
        return {**cls.defaults, **COMMON, **config.hyper}

    def _balance_index(self, config: ModelConfig) -> None:
        states, actions = list(config.states), list(config.actions)
        missing = [c for c in (BALANCES["volume"], *BALANCES["diluted"]) if c not in states]
        missing += [c for c in (*BALANCES["inflows"], *BALANCES["outflows"]) if c not in states + actions]
        if missing:
            raise ModelError(f"balances=1 needs the channels {', '.join(missing)}")
        self._v = states.index(BALANCES["volume"])
        self._in_a = [actions.index(c) for c in BALANCES["inflows"] if c in actions]
        self._in_s = [states.index(c) for c in BALANCES["inflows"] if c not in actions]
        self._out_a = [actions.index(c) for c in BALANCES["outflows"] if c in actions]
        self._out_s = [states.index(c) for c in BALANCES["outflows"] if c not in actions]
        self._flow_s = self._in_s + self._out_s
        self._dil = [states.index(c) for c in BALANCES["diluted"]]

    def _balanced(self, h: History, rate: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
        """The network's rate (B, S) plus the material balances: volume by the flows, dilution; ``h`` in
        physical units, the rate in the model's (``warp``: a warped channel's dilution by the chain rule)."""
        last, a = h.states[:, -1], h.actions[:, -1]
        fs = self._flow_s                                                    # state flows over the interval
        flows = (last[:, fs] + dt * rate[:, fs]).clamp_min(0.0)
        n_in = len(self._in_s)
        inflow = a[:, self._in_a].sum(-1) + flows[:, :n_in].sum(-1)
        outflow = a[:, self._out_a].sum(-1) + flows[:, n_in:].sum(-1)
        add = torch.zeros_like(rate)
        add[:, self._v] = inflow - outflow
        dil = -last[:, self._dil] * (inflow / last[:, self._v].clamp_min(1.0))[:, None]
        if self._warp_i is not None and self._dil_w is not None:     # d asinh(S/c)/dS = 1/sqrt(S^2 + c^2)
            j = self._dil_w
            s = last[:, self._warp_i:self._warp_i + 1]
            dil = torch.cat([dil[:, :j], dil[:, j:j + 1] / torch.sqrt(s * s + self.sugar_scale ** 2),
                             dil[:, j + 1:]], dim=1)
        add[:, self._dil] = dil
        return rate + add

    # -- to override
    def core(self, z: torch.Tensor, dt_next: torch.Tensor) -> torch.Tensor:
        """Normalised history (B, n, S + A + N_TIME) and interval (B, 1) -> normalised rate (B, S)."""
        raise NotImplementedError

    # -- the contract
    @property
    def n_states(self) -> int:
        return len(self.config.states)

    def encode(self, h: History) -> torch.Tensor:
        """The normalised history tensor (B, n, n_inputs): states, rates, actions (their changes), time.

        The rate at point i is the mean rate over the interval before it (the first
        point repeats the second's), in units of the training rates' spread: a slow
        channel's change per step is a thousandth of its spread, too fine for a network
        to difference out of the states themselves. With ``action_rates`` the actions'
        change from the point before follows the actions (zero at the first point).
        """
        return encode_points(self, h.states, h.actions, h.t)

    def forward(self, h: History, dt_next: torch.Tensor) -> torch.Tensor:
        """The state (B, S) at t_k + dt_next after the history's last point."""
        return self._next(h, dt_next, self.core)

    def _next(self, h: History, dt_next: torch.Tensor, core) -> torch.Tensor:
        """``forward`` with the network part ``core(z, dt / 0.2)`` given (a family's stepped variant)."""
        dt = dt_next.reshape(-1, 1).to(h.states.dtype)
        hw = h if self._warp_i is None else History(self.warp(h.states), h.actions, h.t)
        z = self.encode(hw)
        rate = (core(z, dt / 0.2) + self.skip(z[:, -1])) * self.rate_std
        if self.balances:
            rate = self._balanced(h, rate, dt)
        return self.unwarp(torch.maximum(hw.states[:, -1] + dt * rate, self.lower))

    # -- stepping: every multi-step use of a model (rollouts, imagined batches, the surrogate env) goes
    # through start / step, so a family that remembers the points before its window (the stateful LSTM)
    # is the same model in each of them
    def start(self, h: History) -> Rolling:
        """A stepped rollout from the history's last point (its last action slot is replaced at each step)."""
        return Rolling(h)

    def step(self, roll: Rolling, a: torch.Tensor, dt: torch.Tensor) -> tuple[torch.Tensor, Rolling]:
        """The next state (B, S) under actions a (B, A) held over intervals dt (B), and the rollout after it."""
        h = roll.history
        actions = torch.cat([h.actions[:, :-1], a[:, None]], dim=1)
        nxt, memory = self.advance(History(h.states, actions, h.t), dt, roll.memory)
        t_next = h.t[:, -1:] + dt.reshape(-1, 1).to(h.t.dtype)
        return nxt, Rolling(History(torch.cat([h.states[:, 1:], nxt[:, None]], dim=1),
                                    torch.cat([actions[:, 1:], a[:, None]], dim=1),
                                    torch.cat([h.t[:, 1:], t_next], dim=1)), memory)

    def advance(self, h: History, dt_next: torch.Tensor, memory=None) -> tuple[torch.Tensor, object]:
        """``forward`` within a stepped rollout: (next state, the memory the next step reads). A model that
        reads its window only keeps none."""
        return self.forward(h, dt_next), None

    def rollout(self, h: History, future_actions: torch.Tensor, dts: torch.Tensor, feedback=None) -> torch.Tensor:
        """Predictions (B, T, S) under future_actions (B, T, A) over intervals dts (B, T).

        future_actions[:, j] is held over the j-th predicted interval (the
        history's last action slot is replaced by future_actions[:, 0]).
        ``feedback(t, s, a)``, if given, turns each step's actions (B, A) into
        the ones that act from the rollout's current times (B) and states (B, S)
        (a plant loop, ``operators.surrogate.PaaLoop.actions``); else open loop.
        Differentiable with respect to the actions.
        """
        roll = self.start(History(h.states, h.actions.clone(), h.t))
        out = []
        for j in range(future_actions.shape[1]):
            a = future_actions[:, j]
            if feedback is not None:
                a = feedback(roll.history.t[:, -1], roll.history.states[:, -1], a)
            nxt, roll = self.step(roll, a, dts[:, j])
            out.append(nxt)
        return torch.stack(out, dim=1)

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # -- persistence
    def save(self, folder: str | Path) -> None:
        """Write model.safetensors and config.json (which records the weights' sha256) into folder."""
        from safetensors.torch import save_file

        from pendata.store import write_checkpoint_config

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tensors = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        save_file(tensors, str(folder / "model.safetensors"), metadata={"family": self.family})
        write_checkpoint_config(folder, self.config.to_json())   # with the weights' sha256, checked on load


def load(folder: str | Path) -> WorldModel:
    """A world model from a checkpoint folder (config.json + model.safetensors), in eval mode."""
    from pendata.store import read_checkpoint

    from .registry import MODELS

    config, tensors = read_checkpoint(folder, ModelConfig.from_json, ModelError, "model checkpoint")
    if config.family not in MODELS:
        raise ModelError(f"{folder}: unknown model family {config.family!r}")
    model = MODELS[config.family](config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        raise ModelError(f"{folder}/model.safetensors does not fit config.json ({str(exc).splitlines()[0]})") from None
    return model.eval()


def compute_stats(states: np.ndarray, actions: np.ndarray, rates: np.ndarray) -> dict:
    """Normalisation statistics from training arrays (rows x channels)."""
    def ms(a):
        mean = np.nanmean(a, axis=0)
        std = np.nanstd(a, axis=0)
        return mean, np.where(std > 1e-8 * np.maximum(np.abs(mean), 1.0), std, 1.0)

    sm, ss = ms(states)
    am, asd = ms(actions)
    _, rs = ms(rates)
    return {"state_mean": sm.tolist(), "state_std": ss.tolist(), "action_mean": am.tolist(),
            "action_std": asd.tolist(), "rate_std": rs.tolist()}
