"""TD3 (Fujimoto et al. 2018): twin critics, target policy smoothing, delayed actor and target updates.

The actor's loss is kept separate (``actor_loss``) so that a hybrid agent can
blend it with a model-based term, ``λ·L_TD3 + (1−λ)·L_model``.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .networks import Actor, Critic


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters (the paper's defaults, a 256-wide two-layer MLP)."""

    hidden: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    lr_actor: float = 3e-4
    lr_critic: float = 3e-4
    batch_size: int = 256
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    exploration_noise: float = 0.1
    reward_scale: float = 0.1          # rewards are kg per 12-min step (about 0-6); Q stays near 10-30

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

    def __init__(self, n_obs: int, n_act: int, cfg: TD3Config, seed: int = 0) -> None:
        self.cfg = cfg
        with torch.random.fork_rng():     # seeded initialisation that leaves the global stream alone
            torch.manual_seed(seed)
            self.actor = Actor(n_obs, n_act, cfg.hidden)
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

    def modules(self) -> dict:
        """The modules a checkpoint stores."""
        return {"actor": self.actor, "critic1": self.critic1, "critic2": self.critic2}

    def critic_loss(self, obs, act, rew, nxt, done) -> torch.Tensor:
        """Twin-critic TD error against the clipped double-Q target with target policy smoothing."""
        cfg = self.cfg
        with torch.no_grad():
            noise = (torch.randn(act.shape, generator=self.gen) * cfg.policy_noise).clamp(-cfg.noise_clip,
                                                                                        cfg.noise_clip)
            a2 = (self.actor_t(nxt) + noise).clamp(-1.0, 1.0)
            q_t = torch.min(self.critic1_t(nxt, a2), self.critic2_t(nxt, a2))
            target = rew * cfg.reward_scale + cfg.gamma * (1.0 - done) * q_t
        return F.mse_loss(self.critic1(obs, act), target) + F.mse_loss(self.critic2(obs, act), target)

    def actor_loss(self, obs) -> torch.Tensor:
        """L_TD3: minus the first critic's value of the actor's action."""
        return -self.critic1(obs, self.actor(obs)).mean()

    def update(self, batch, actor_loss_fn=None) -> dict:
        """One critic step; every ``policy_delay``-th call an actor step and soft target updates."""
        obs, act, rew, nxt, done = batch
        loss_c = self.critic_loss(obs, act, rew, nxt, done)
        self.opt_critic.zero_grad(set_to_none=True)
        loss_c.backward()
        self.opt_critic.step()
        self.updates += 1
        out = {"critic_loss": float(loss_c.detach())}
        if self.updates % self.cfg.policy_delay == 0:
            loss_a = (actor_loss_fn or self.actor_loss)(obs)
            self.opt_actor.zero_grad(set_to_none=True)
            loss_a.backward()
            self.opt_actor.step()
            self._soft_update()
            out["actor_loss"] = float(loss_a.detach())
        return out

    @torch.no_grad()
    def _soft_update(self) -> None:
        tau = self.cfg.tau
        for net, tgt in ((self.actor, self.actor_t), (self.critic1, self.critic1_t), (self.critic2, self.critic2_t)):
            for p, q in zip(net.parameters(), tgt.parameters()):
                q.mul_(1.0 - tau).add_(p, alpha=tau)
