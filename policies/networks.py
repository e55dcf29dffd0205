"""Actor and critic networks, and the policy checkpoint folder (config.json, model.safetensors, README.md).

An agent's observation normaliser (mean and std per channel, fixed at the
start of training from recipe batches) and its observation set travel with
the weights, so a checkpoint acts on the environment's raw observations.
"""
from __future__ import annotations

import json
import math
import numbers
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pendata import schema

from .base import BasePolicy

POLICY_FILES = ("config.json", "model.safetensors")


class PolicyError(ValueError):
    """A policy checkpoint that cannot be used (missing, corrupt, mismatched)."""


def mlp(n_in: int, n_out: int, hidden: int, layers: int = 2) -> nn.Sequential:
    """A ReLU multilayer perceptron."""
    mods, d = [], n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


def action_mask(moves: tuple[str, ...] | str, n_act: int | None = None) -> torch.Tensor:
    """1 for each of the env's actions (``pendata.env.ENV_ACTIONS``) an agent moves, 0 for those it leaves at
    the recipe; ``moves`` empty: all of them. ValueError naming the choices for a name that is not an action."""
    from pendata.env import ENV_ACTIONS

    if isinstance(moves, str):                          # a flag's spelling: "Fs, Foil" (empty: all six)
        names = tuple(m for m in (m.strip() for m in moves.split(",")) if m)
    else:                                               # a config's list: exact names
        names = tuple(moves)
    bad = [m for m in names if m not in ENV_ACTIONS]
    if bad or len(set(names)) < len(names):
        raise ValueError(f"moves must be distinct inputs of {', '.join(ENV_ACTIONS)} (got {', '.join(names)})")
    n = len(ENV_ACTIONS) if n_act is None else n_act
    if not names:
        return torch.ones(n)
    if n != len(ENV_ACTIONS):
        raise ValueError(f"moves needs the env's {len(ENV_ACTIONS)} actions (the actor has {n})")
    return torch.tensor([1.0 if a in names else 0.0 for a in ENV_ACTIONS])


def explore(actor, a: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """The actor's actions with Gaussian exploration noise of std ``noise``, clipped to [-1, 1]; the inputs an
    ``Actor`` does not move stay at the recipe (0; a plain callable moves them all)."""
    a = np.clip(a + noise * rng.standard_normal(a.shape), -1, 1).astype(np.float32)
    mask = getattr(actor, "mask", None)
    return a if mask is None else a * mask.numpy()


def random_actions(actor, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` uniform random actions in [-1, 1] (an agent's first steps); the inputs the actor does not move at 0."""
    return rng.uniform(-1.0, 1.0, (n, actor.mask.numel())).astype(np.float32) * actor.mask.numpy()


class Actor(nn.Module):
    """Deterministic policy: normalised observation -> action in [-1, 1].

    ``mask`` (1 per action it moves, 0 per action held at the recipe; ``action_mask``) multiplies the output,
    so an agent that moves some inputs only acts, explores, imagines and is judged with the others at 0. It is
    not stored with the weights: the policy config names the moves (``PolicyConfig.moves``)."""

    def __init__(self, n_obs: int, n_act: int, hidden: int, mask: torch.Tensor | None = None) -> None:
        super().__init__()
        self.net = mlp(n_obs, n_act, hidden)
        self.register_buffer("mask", torch.ones(n_act) if mask is None else mask.float().clone(), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs)) * self.mask


class GaussianActor(Actor):
    """SAC's tanh-Gaussian policy (CQL's actor in Kumar et al. 2020 and d3rlpy): the mean is ``Actor``'s
    network, the log-std a second head on its last hidden layer (state-dependent, clamped to
    [``LOG_STD_MIN``, ``LOG_STD_MAX``]). ``forward`` is the deterministic action tanh(mean), so a checkpoint
    acts, and TD3 fine-tunes it, exactly as an ``Actor``; ``sample`` draws squashed actions with their
    log-density (the change of variables through tanh)."""

    LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0

    def __init__(self, n_obs: int, n_act: int, hidden: int, mask: torch.Tensor | None = None) -> None:
        super().__init__(n_obs, n_act, hidden, mask)
        self.log_std = nn.Linear(hidden, n_act)

    def sample(self, obs: torch.Tensor, n: int | None = None, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actions (..., [n,] A) in (-1, 1) drawn from the policy at ``obs`` and their log-densities (..., [n]);
        the actions it does not move are 0 and take no part in the density."""
        h = self.net[:-1](obs)
        mu = self.net[-1](h)
        log_std = self.log_std(h).clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        if n is not None:
            mu, log_std = mu.unsqueeze(-2).expand(*mu.shape[:-1], n, mu.shape[-1]), log_std.unsqueeze(-2)
        eps = torch.randn(mu.shape, generator=generator)
        u = mu + log_std.exp() * eps
        # log N(u; mu, std) - sum log(1 - tanh(u)^2), the latter in the stable form 2 (log 2 - u - softplus(-2u))
        m = self.mask
        logp = ((-0.5 * eps ** 2 - log_std - 0.5 * math.log(2 * math.pi)) * m).sum(-1)
        logp = logp - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u)) * m).sum(-1)
        return torch.tanh(u) * m, logp


class Critic(nn.Module):
    """Q(s, a) on the normalised observation and the action."""

    def __init__(self, n_obs: int, n_act: int, hidden: int) -> None:
        super().__init__()
        self.net = mlp(n_obs + n_act, 1, hidden)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


@dataclass(frozen=True)
class PolicyConfig:
    """What a policy checkpoint was built with; round-trips through config.json."""

    algo: str
    obs: str
    obs_names: tuple[str, ...]
    n_act: int
    hidden: int
    obs_mean: tuple[float, ...]
    obs_std: tuple[float, ...]
    training: dict = field(default_factory=dict)
    schema_version: int = schema.SCHEMA_VERSION
    #: the channels the actor reads, in order (empty: the whole observation); a name missing from the
    #: observation is read from its estimate ``<name>_hat`` (the hybrid agent reads a world model's states)
    inputs: tuple[str, ...] = ()
    #: the env's actions the actor moves (empty: all of them); the others it leaves at the recipe
    moves: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        _check_config(self)

    def to_json(self) -> str:
        d = asdict(self)
        for k in ("obs_names", "obs_mean", "obs_std", "inputs", "moves"):
            d[k] = list(d[k])
        return json.dumps(d, indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicyConfig:
        d = json.loads(text)
        for k in ("obs_names", "obs_mean", "obs_std", "inputs", "moves"):
            if isinstance(d.get(k), list):      # anything else is refused by the checks, not coerced
                d[k] = tuple(d[k])
        return cls(**d)

    def input_columns(self) -> list[int] | None:
        """Columns of the observation the actor reads (None: all of them)."""
        if not self.inputs:
            return None
        names = list(self.obs_names)
        cols = []
        for c in self.inputs:
            if c in names:
                cols.append(names.index(c))
            elif f"{c}_hat" in names:
                cols.append(names.index(f"{c}_hat"))
            else:
                raise PolicyError(f"the policy reads {c!r}, which its observation set {self.obs!r} does not hold")
        return cols


def _check_config(c: PolicyConfig) -> None:
    """Every field of a policy config, typed and finite (a checkpoint's config.json is input): PolicyError."""
    def names(v) -> bool:
        return isinstance(v, (tuple, list)) and all(isinstance(x, str) for x in v)

    def count(v) -> bool:
        return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) and v >= 1

    def finite(x) -> bool:
        if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real):
            return False
        return isinstance(x, numbers.Integral) or bool(np.isfinite(x))

    inputs = getattr(c, "inputs", ())              # the channels the actor reads, where the config names them
    moves = getattr(c, "moves", ())

    def actions(v) -> bool:
        if not names(v):
            return False
        try:
            action_mask(tuple(v), c.n_act if count(c.n_act) else None)
        except ValueError:
            return False
        return True
    checks = [("algo", isinstance(c.algo, str) and c.algo, "an agent name"),
              ("obs", isinstance(c.obs, str) and c.obs, "an observation set name"),
              ("obs_names", names(c.obs_names) and c.obs_names, "a list of channel names"),
              ("inputs", names(inputs), "a list of channel names"),
              ("moves", actions(moves), "a list of distinct action names"),
              ("n_act", count(c.n_act), "a positive integer"), ("hidden", count(c.hidden), "a positive integer"),
              ("training", isinstance(c.training, dict), "a mapping"),
              ("schema_version", isinstance(c.schema_version, int) and not isinstance(c.schema_version, bool),
               "an integer")]
    n = len(inputs or c.obs_names) if names(inputs) and names(c.obs_names) else None
    for key in ("obs_mean", "obs_std"):
        v = getattr(c, key)
        ok = (isinstance(v, (tuple, list)) and (n is None or len(v) == n)
              and all(finite(x) and (key == "obs_mean" or x > 0) for x in v))
        checks.append((key, ok, f"{n} finite numbers{', all positive' if key == 'obs_std' else ''} "
                                "(one per channel the actor reads)"))
    for key, ok, what in checks:
        if not ok:
            text = repr(getattr(c, key, None))
            raise PolicyError(f"config {key} must be {what} (got {text if len(text) <= 60 else text[:57] + '...'})")


def normaliser(obs: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-channel mean and std of observations (rows x channels); a constant channel gets std 1."""
    m, s = obs.mean(axis=0), obs.std(axis=0)
    s = np.where(s > 1e-6 * np.maximum(np.abs(m), 1.0), s, 1.0)
    return tuple(float(x) for x in m), tuple(float(x) for x in s)


class ActorPolicy(BasePolicy):
    """A trained actor as a policy for ``policies.evaluate.run_policy`` (raw observations in, actions out)."""

    def __init__(self, config: PolicyConfig, actor: Actor, name: str = "agent") -> None:
        self.config, self.actor, self.name, self.obs = config, actor.eval(), name, config.obs
        self.model_steps = 0
        self._mean = torch.tensor(config.obs_mean, dtype=torch.float32)
        self._std = torch.tensor(config.obs_std, dtype=torch.float32)
        self._cols = config.input_columns()

    def normalise(self, obs) -> torch.Tensor:
        x = torch.as_tensor(obs, dtype=torch.float32)
        if self._cols is not None:
            x = x[..., self._cols]
        return (x - self._mean) / self._std

    def reset(self, env) -> None:
        super().reset(env)
        names = tuple(env.obs_names)
        if names == self.config.obs_names:
            self._cols = self.config.input_columns()
        elif self.config.inputs:        # an actor that names its channels finds them by name (a set that grew)
            try:
                self._cols = replace(self.config, obs_names=names).input_columns()
            except PolicyError:
                raise PolicyError(f"policy {self.name!r} reads channels the environment's observation set does "
                                  f"not hold (it was trained on {self.config.obs!r})") from None
        else:
            raise PolicyError(f"policy {self.name!r} reads observation set {self.config.obs!r}, the environment "
                              "gives another")

    @torch.no_grad()
    def act(self, obs: np.ndarray, env=None) -> np.ndarray:
        return self.actor(self.normalise(obs)).numpy()


def save_policy(folder: str | Path, config: PolicyConfig, modules: dict[str, nn.Module], card: str,
                extra=None, replace: bool = False) -> Path:
    """Write a checkpoint folder atomically: built beside the target, then renamed into place.

    ``extra(tmp)`` writes more files into it (e.g. the training state); ``replace`` replaces a folder.
    """
    from safetensors.torch import save_file

    from pendata.store import atomic_folder, write_checkpoint_config

    folder = Path(folder)
    try:
        with atomic_folder(folder, replace=replace) as tmp:
            if extra is not None:
                extra(tmp)
            tensors = {f"{name}.{k}": v.detach().contiguous().cpu() for name, m in modules.items()
                       for k, v in m.state_dict().items()}
            save_file(tensors, str(tmp / "model.safetensors"), metadata={"algo": config.algo})
            write_checkpoint_config(tmp, config.to_json())      # with the weights' sha256, checked on load
            (tmp / "README.md").write_text(card)
    except FileExistsError as exc:
        raise PolicyError(str(exc)) from None
    return folder


def load_checkpoint(folder: str | Path) -> tuple[PolicyConfig, dict[str, dict[str, torch.Tensor]]]:
    """The config and the weights per module of a policy checkpoint folder; PolicyError when unusable."""
    from pendata.store import read_checkpoint

    config, flat = read_checkpoint(folder, PolicyConfig.from_json, PolicyError, "policy checkpoint")
    weights: dict[str, dict[str, torch.Tensor]] = {}
    for k, v in flat.items():
        mod, _, rest = k.partition(".")
        weights.setdefault(mod, {})[rest] = v
    return config, weights


def load_policy(folder: str | Path):
    """A trained agent from a checkpoint folder, frozen, as a policy: its config's ``algo`` picks the class."""
    from .registry import agent_spec

    config, weights = load_checkpoint(folder)
    if not len(config.inputs or config.obs_names) == len(config.obs_mean) == len(config.obs_std):
        raise PolicyError(f"{folder}/config.json: the normaliser does not match the observation names")
    try:
        spec = agent_spec(config.algo)
    except ValueError as exc:
        raise PolicyError(f"{folder}/config.json: {exc}") from None
    return spec.policy(config, weights, Path(folder))


def actor_policy(config: PolicyConfig, weights: dict[str, dict[str, torch.Tensor]], folder: Path) -> ActorPolicy:
    """The frozen actor of a checkpoint (every TD3-family agent acts through its actor; a tanh-Gaussian
    actor, CQL's ``--actor gaussian``, acts by its mean)."""
    cls = GaussianActor if "log_std.weight" in weights.get("actor", {}) else Actor
    actor = cls(len(config.obs_mean), config.n_act, config.hidden, action_mask(config.moves, config.n_act))
    try:
        actor.load_state_dict(weights.get("actor", {}), strict=True)
    except RuntimeError as exc:
        raise PolicyError(f"{folder}/model.safetensors does not fit config.json "
                          f"({str(exc).splitlines()[0]})") from None
    for p in actor.parameters():
        p.requires_grad_(False)
    return ActorPolicy(config, actor, name=folder.name)
