"""TD3 (Fujimoto et al. 2018): twin critics, target policy smoothing, delayed actor and target updates.

The actor's loss is kept separate (``actor_loss``) so that a hybrid agent can
blend it with a model-based term, ``λ·L_TD3 + (1−λ)·L_model``.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from .checkpoint import load_module, load_optimizer_state, module_tensors, optimizer_state
from .networks import Actor, Critic


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters (the paper's defaults, a 256-wide two-layer MLP)."""

    hidden: int = field(default=256, metadata={"help": "width of the actor's and critics' two hidden layers"})
    gamma: float = field(default=0.99, metadata={"help": "discount per control step (0.99: about 100 steps, 20 h)"})
    tau: float = field(default=0.005, metadata={"help": "soft target update rate"})
    lr_actor: float = field(default=3e-4, metadata={"help": "actor learning rate (Adam)"})
    lr_critic: float = field(default=3e-4, metadata={"help": "critics' learning rate (Adam)"})
    batch_size: int = field(default=256, metadata={"help": "transitions per gradient update"})
    policy_noise: float = field(default=0.2, metadata={"help": "target policy smoothing noise (std)"})
    noise_clip: float = field(default=0.5, metadata={"help": "clip of the target smoothing noise"})
    policy_delay: int = field(default=2, metadata={"help": "critic updates per actor update"})
    exploration_noise: float = field(default=0.1, metadata={"help": "Gaussian exploration noise on actions (std)"})
    #: rewards are kg per 12-min step (about 0-6); Q stays near 10-30
    reward_scale: float = field(default=0.1, metadata={"help": "factor on the reward (kg per step) in the TD target"})

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:       # 1 is fine: a batch ends after 1150 steps
            raise ValueError(f"gamma must be in (0, 1] (got {self.gamma})")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1] (got {self.tau})")
        for name in ("lr_actor", "lr_critic", "reward_scale"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number (got {v})")
        for name in ("policy_noise", "noise_clip", "exploration_noise"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v})")
        for name in ("hidden", "batch_size", "policy_delay"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer (got {v!r})")


class TD3:
    """The networks, their targets and optimisers, and one gradient update."""

    #: the actor network (CQL's Gaussian variant sets its own before calling this)
    actor_class: type = Actor

    def __init__(self, n_obs: int, n_act: int, cfg: TD3Config, seed: int = 0, mask: torch.Tensor | None = None
                 ) -> None:
        self.cfg = cfg
        with torch.random.fork_rng():     # seeded initialisation that leaves the global stream alone
            torch.manual_seed(seed)
            self.actor = self.actor_class(n_obs, n_act, cfg.hidden, mask)
            self.critic1, self.critic2 = Critic(n_obs, n_act, cfg.hidden), Critic(n_obs, n_act, cfg.hidden)
        self.actor_t = copy.deepcopy(self.actor)
        self.critic1_t, self.critic2_t = copy.deepcopy(self.critic1), copy.deepcopy(self.critic2)
        for m in (self.actor_t, self.critic1_t, self.critic2_t):
            m.requires_grad_(False)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)
        self.opt_critic = torch.optim.Adam([*self.critic1.parameters(), *self.critic2.parameters()],
                                           lr=cfg.lr_critic)
        self.gen = torch.Generator().manual_seed(seed)
        self.updates = 0
        #: the target policy smoothing's std (CQL's offline stage sets its own)
        self.target_noise = cfg.policy_noise

    @property
    def mask(self) -> torch.Tensor:
        """1 per action the agent moves, 0 per action it leaves at the recipe (the actor's, ``action_mask``)."""
        return self.actor.mask

    def modules(self) -> dict:
        """The modules a checkpoint stores."""
        return {"actor": self.actor, "critic1": self.critic1, "critic2": self.critic2}

    def _all_modules(self) -> dict:
        return {**self.modules(), "actor_t": self.actor_t, "critic1_t": self.critic1_t, "critic2_t": self.critic2_t}

    def _optimizers(self) -> dict:
        return {"opt_actor": self.opt_actor, "opt_critic": self.opt_critic}

    def training_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Everything the next update depends on: networks, targets, optimisers, the noise generator, the count."""
        tensors: dict[str, torch.Tensor] = {"gen": self.gen.get_state()}
        meta: dict = {"updates": self.updates}
        for name, m in self._all_modules().items():
            tensors.update(module_tensors(name, m))
        for name, opt in self._optimizers().items():
            t, meta[name] = optimizer_state(opt, name)
            tensors.update(t)
        return tensors, meta

    def load_training_state(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        """Restore what ``training_state`` returned."""
        for name, m in self._all_modules().items():
            load_module(m, name, tensors)
        for name, opt in self._optimizers().items():
            load_optimizer_state(opt, name, tensors, meta[name])
        self.gen.set_state(tensors["gen"])
        self.updates = int(meta["updates"])

    def critic_loss(self, obs, act, rew, nxt, done) -> torch.Tensor:
        """Twin-critic TD error against the clipped double-Q target with target policy smoothing."""
        cfg = self.cfg
        with torch.no_grad():
            noise = (torch.randn(act.shape, generator=self.gen) * self.target_noise).clamp(-cfg.noise_clip,
                                                                                        cfg.noise_clip)
            a2 = (self.actor_t(nxt) + noise).clamp(-1.0, 1.0) * self.mask
            q_t = torch.min(self.critic1_t(nxt, a2), self.critic2_t(nxt, a2))
            target = rew * cfg.reward_scale + cfg.gamma * (1.0 - done) * q_t
        return F.mse_loss(self.critic1(obs, act), target) + F.mse_loss(self.critic2(obs, act), target)

    def actor_loss(self, obs) -> torch.Tensor:
        """L_TD3: minus the first critic's value of the actor's action."""
        return -self.critic1(obs, self.actor(obs)).mean()

    def update(self, batch, actor_loss_fn=None, train_actor: bool = True) -> dict:
        """One critic step; every ``policy_delay``-th call an actor step (unless ``train_actor`` is
        false) and soft target updates."""
        obs, act, rew, nxt, done = batch
        loss_c = self.critic_loss(obs, act, rew, nxt, done)
        self.opt_critic.zero_grad(set_to_none=True)
        loss_c.backward()
        self.opt_critic.step()
        self.updates += 1
        out = {"critic_loss": float(loss_c.detach())}
        if self.updates % self.cfg.policy_delay == 0:
            if train_actor:
                loss_a = (actor_loss_fn or self.actor_loss)(obs)
                self.opt_actor.zero_grad(set_to_none=True)
                loss_a.backward()
                self.opt_actor.step()
                out["actor_loss"] = float(loss_a.detach())
            self._soft_update()
        return out

    @torch.no_grad()
    def _soft_update(self) -> None:
        tau = self.cfg.tau
        for net, tgt in ((self.actor, self.actor_t), (self.critic1, self.critic1_t), (self.critic2, self.critic2_t)):
            for p, q in zip(net.parameters(), tgt.parameters()):
                q.mul_(1.0 - tau).add_(p, alpha=tau)
