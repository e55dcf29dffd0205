"""Conservative Q-learning (Kumar et al. 2020) on TD3's twin critics and deterministic actor.

The critics minimise TD3's clipped double-Q TD error plus the CQL(H) penalty

    alpha * ( T * logsumexp_i [ Q(s, a_i) / T - log mu(a_i) ]  -  Q(s, a_data) )

for each critic, over ``samples`` actions from each of three proposals (as
CORL and d3rlpy do for SAC): uniform on [-1, 1]^6, and the actor's action at
s and at s' with Gaussian noise of std ``sample_noise`` (clipped to the
bounds; the clip is ignored in the density). The importance weights 1/mu make
the logsumexp an estimate of log of the integral of exp(Q) over the action
box. It pushes Q down on actions the data does not support and up on the
data's, so an actor that maximises Q stays near the data. The actor is TD3's
(deterministic; its loss is -Q1(s, pi(s))), as the method paper's TD3-based
agents are, or with ``actor = "gaussian"`` SAC's tanh-Gaussian actor, as
CQL's paper and d3rlpy have it (its own samples then are the proposals, and
the deployed action is its mean). ``alpha = 0`` with the deterministic actor
is TD3 exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from .checkpoint import load_optimizer_state, optimizer_state
from .networks import GaussianActor
from .td3 import TD3, TD3Config

ACTORS = ("deterministic", "gaussian")
#: d3rlpy's CQLConfig defaults in our units (TD3Config and CQLConfig overrides): the Gaussian actor updated
#: with the targets every critic step, gamma 0.99, actor learning rate 1e-4; the penalty at our reward scale
#: (0.1): weight 5 and a logsumexp over raw Q values are alpha 0.5 at temperature 0.1 here; CQL-Lagrange from
#: there, its threshold 10 per critic on raw rewards 2 summed over our two critics, alpha's rate 1e-4; its
#: initial entropy temperature 1 on raw rewards our 0.1 (``scripts/ablate_cql.py``'s "sac" variant)
D3RLPY = ({"gamma": 0.99, "lr_actor": 1e-4, "policy_delay": 1},
          {"actor": "gaussian", "alpha": 0.5, "temperature": 0.1, "target_gap": 2.0, "alpha_lr": 1e-4,
           "entropy_temperature": 0.1})


@dataclass(frozen=True)
class CQLConfig:
    """CQL's own settings, on top of TD3's (the defaults follow CORL's CQL: alpha 10, 10 samples)."""

    dataset: str = field(default="pensim/indpensim", metadata={
        "help": "offline dataset: id (newest version without -v<N>) or folder; its train split"})
    root: str | None = field(default=None, metadata={"help": "dataset root (default $PENDATA_HOME, else ./datasets)"})
    #: CORL's 10 (d3rlpy's 5) is for rewards of about 1-10 per step; ours are 0.1 kg-units (TD3's reward
    #: scale), ten times smaller, so the same balance of penalty and reward is alpha about 1 here. The
    #: logsumexp is not scale-free: d3rlpy's objective exactly is alpha 0.5 at temperature 0.1 here
    #: (scripts/ablate_cql.py's "scale" variant, results/cql-ablation-v1)
    alpha: float = field(default=1.0, metadata={
        "help": "weight of the conservative penalty (CORL's 10 and d3rlpy's 5, rescaled to our reward scale)"})
    samples: int = field(default=10, metadata={"help": "sampled actions per proposal in the logsumexp"})
    temperature: float = field(default=1.0, metadata={"help": "temperature of the logsumexp"})
    sample_noise: float = field(default=0.3, metadata={"help": "std of the Gaussian proposals around the actor"})
    #: the penalty costs 3 x samples critic evaluations per state: estimating its mean on part of the
    #: mini-batch (which is drawn at random anyway) cuts that cost in proportion
    penalty_batch: int = field(default=0, metadata={
        "help": "states of each mini-batch the penalty is estimated on (0: all of them)"})
    #: CQL-Lagrange (Kumar et al. 2020, d3rlpy's default): alpha is learned so that the penalty (the gap
    #: between the sampled actions' soft maximum and the data's Q) settles at this value, instead of
    #: growing without bound (measured here with a fixed alpha: Q(data) at -200 against Monte-Carlo
    #: returns of +30)
    target_gap: float = field(default=0.0, metadata={
        "help": "CQL-Lagrange: learn alpha so that the penalty settles at this gap (0: a fixed --alpha)"})
    #: CQL as Kumar et al. built it (and d3rlpy runs it) is SAC-based: a tanh-Gaussian actor trained on
    #: temp * log pi - min(Q1, Q2) with its entropy temperature learned toward an entropy of -|A|, the
    #: penalty's policy proposals its own samples with their densities; the deployed action is its mean.
    #: "deterministic" is TD3's actor (the method paper's agents are TD3-based)
    actor: str = field(default="deterministic", metadata={
        "help": "the offline actor: deterministic (TD3's) or gaussian (SAC's tanh-Gaussian with a learned "
                "entropy temperature, as CQL's paper; it acts by its mean)"})
    #: d3rlpy's initial temperature 1.0 is on raw rewards; ours are scaled by TD3's reward scale (0.1)
    entropy_temperature: float = field(default=0.1, metadata={
        "help": "with --actor gaussian: the initial entropy temperature (learned from there)"})
    alpha_lr: float = field(default=0.0, metadata={
        "help": "CQL-Lagrange: learning rate of alpha (0: the critics' rate; d3rlpy's is 1e-4)"})
    init: str | None = field(default=None, metadata={
        "help": "cql-td3: start from this cql run's folder (its networks, targets and optimisers) instead of "
                "training the offline stage again"})
    updates: int = field(default=20_000, metadata={"help": "offline gradient updates on the dataset"})
    #: the offline stage's TD targets bootstrap from the target actor's own action: with TD3's
    #: smoothing noise (0.2) the targets read the actions the penalty pushes down, and the values
    #: spiral downward (measured on the default dataset: Q(data) near -200 where the Monte-Carlo
    #: returns are +6 to +70); online fine-tuning (cql-td3) uses TD3's own smoothing
    target_noise: float = field(default=0.0, metadata={
        "help": "target policy smoothing std of the offline stage (TD3's --policy-noise online)"})
    #: CQL's online fine-tuning is TD3's (alpha 0 online); a positive value keeps some conservatism
    online_alpha: float = field(default=0.0, metadata={"help": "penalty weight in online fine-tuning (cql-td3)"})
    #: a logged input beyond the env's +-10 % is clipped to the bound in the encoding, so its transition
    #: credits the bound with what the larger move did (the default dataset's operator batches: Fs on 9,703 of
    #: 92,000 steps); dropped, the data holds only moves the agent can make
    drop_clipped: bool = field(default=False, metadata={
        "help": "drop the dataset's transitions whose logged inputs the env's actions cannot reproduce"})
    offline_ratio: float = field(default=0.5, metadata={
        "help": "fraction of each online mini-batch drawn from the offline data (cql-td3; Cal-QL uses 0.5)"})
    #: COMBO (Yu et al. 2021): a world model learned from the same dataset adds short rollouts of the actor
    #: from the data's states; the critics' TD loss reads both, and the penalty pushes Q down at the mixed
    #: batch's states (a logsumexp over sampled actions there) and up at the data's own (s, a) alone
    #: (``policies.combo``; from the default dataset it did worse than CQL alone, results/agents-combo-v1)
    model: str | None = field(default=None, metadata={
        "help": "COMBO: a world model (zoo name or folder) trained on --dataset whose short rollouts of the actor "
                "from the data's states join the offline stage (needs --obs estimated or oracle; none: CQL alone)"})
    model_ratio: float = field(default=0.5, metadata={
        "help": "COMBO: fraction of each offline mini-batch drawn from the model's rollouts (COMBO's 1 - f, 0.5)"})
    rollout_length: int = field(default=5, metadata={"help": "COMBO: steps of each model rollout (COMBO's 5)"})
    rollout_starts: int = field(default=1000, metadata={
        "help": "COMBO: rollouts started from the data's states each round"})
    rollout_every: int = field(default=1000, metadata={"help": "COMBO: offline updates between rollout rounds"})
    rollout_retain: int = field(default=5, metadata={"help": "COMBO: rounds of rollouts the model buffer keeps"})

    def __post_init__(self) -> None:
        if self.actor not in ACTORS:
            raise ValueError(f"actor must be one of {', '.join(ACTORS)} (got {self.actor!r})")
        for name in ("alpha", "online_alpha", "sample_noise", "target_gap", "target_noise", "alpha_lr"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v})")
        for name in ("temperature", "entropy_temperature"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number (got {v})")
        if not 0.0 <= self.offline_ratio <= 1.0:
            raise ValueError(f"offline_ratio must be in [0, 1] (got {self.offline_ratio})")
        if not 0.0 <= self.model_ratio < 1.0:
            raise ValueError(f"model_ratio must be in [0, 1) (got {self.model_ratio})")
        if self.model is not None and (not isinstance(self.model, str) or not self.model.strip()):
            raise ValueError(f"model must be a world-model name or folder (got {self.model!r})")
        for name in ("rollout_length", "rollout_starts", "rollout_every", "rollout_retain"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer (got {v!r})")
        if isinstance(self.penalty_batch, bool) or not isinstance(self.penalty_batch, int) or self.penalty_batch < 0:
            raise ValueError(f"penalty_batch must be a whole number >= 0 (got {self.penalty_batch!r})")
        for name in ("samples", "updates"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer (got {v!r})")


class CQL(TD3):
    """TD3 whose critics carry the CQL(H) penalty (weight ``alpha``, settable between stages)."""

    def __init__(self, n_obs: int, n_act: int, cfg: TD3Config, cql: CQLConfig, seed: int = 0,
                 mask: torch.Tensor | None = None) -> None:
        #: SAC's actor and losses (the offline stage of ``--actor gaussian``; online fine-tuning is TD3's)
        self.soft = cql.actor == "gaussian"
        if self.soft:
            self.actor_class = GaussianActor
        super().__init__(n_obs, n_act, cfg, seed=seed, mask=mask)
        self.cql = cql
        self.alpha = cql.alpha
        self.target_noise = cql.target_noise
        self.last_penalty = float("nan")
        self.log_alpha = torch.tensor(math.log(max(cql.alpha, 1e-8)), requires_grad=True)
        self.opt_alpha = torch.optim.Adam([self.log_alpha], lr=cql.alpha_lr or cfg.lr_critic)
        self.lagrange = cql.target_gap > 0
        self.log_temp = torch.tensor(math.log(cql.entropy_temperature), requires_grad=True)
        self.opt_temp = torch.optim.Adam([self.log_temp], lr=cfg.lr_actor)
        self.target_entropy = -float(self.mask.sum())        # SAC's -|A|, over the actions it moves
        self.last_temp = cql.entropy_temperature
        #: COMBO: rows of each mini-batch that are the dataset's (the rest are a world model's rollouts; 0: all)
        self.split = 0

    def _proposal(self, obs: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """n actions per state (B, n, A) around the actor and their log density: the Gaussian actor's own
        samples, else the deterministic actor's action with Gaussian noise."""
        if self.soft:
            with torch.no_grad():
                return self.actor.sample(obs, n, self.gen)
        s = self.cql.sample_noise
        with torch.no_grad():
            mean = self.actor(obs)
        eps = torch.randn((obs.shape[0], n, mean.shape[-1]), generator=self.gen)
        a = (mean[:, None] + s * eps).clamp(-1.0, 1.0) * self.mask
        logp = (((-0.5 * eps ** 2 - math.log(s * math.sqrt(2 * math.pi))) * self.mask).sum(-1) if s > 0
                else torch.zeros(eps.shape[:2]))
        return a, logp

    def penalty(self, obs, act, nxt) -> torch.Tensor:
        """The CQL(H) penalty of both critics (a scalar; its gradient reaches the critics only).

        With ``split`` > 0 (COMBO) the mini-batch's first ``split`` rows are the dataset's and the rest a world
        model's rollouts: the logsumexp is taken at the states of the whole mixed batch (COMBO's rho "mix",
        OfflineRL-Kit's default), Q is pushed up at the data's own (s, a) alone."""
        up_obs, up_act = obs, act
        B, m = obs.shape[0], self.cql.penalty_batch
        if 0 < self.split < B:
            up_obs, up_act = obs[:self.split], act[:self.split]
            if 0 < m < B:                  # the penalty's states: the data's and the rollouts' in their shares
                r = int(round(m * self.split / B))
                pick = torch.cat([torch.arange(r), torch.arange(self.split, self.split + m - r)])
                obs, act, nxt = obs[pick], act[pick], nxt[pick]
        elif 0 < m < B:
            obs, act, nxt = obs[:m], act[:m], nxt[:m]
        b, n, d = obs.shape[0], self.cql.samples, act.shape[-1]
        # uniform on the box of the actions the agent moves (the others at the recipe's 0)
        rand = (torch.rand((b, n, d), generator=self.gen) * 2.0 - 1.0) * self.mask
        logp_rand = torch.full((b, n), -float(self.mask.sum()) * math.log(2.0))
        a_pi, logp_pi = self._proposal(obs, n)
        a_nx, logp_nx = self._proposal(nxt, n)
        acts = torch.cat([rand, a_pi, a_nx], dim=1)                         # (B, 3n, A)
        logp = torch.cat([logp_rand, logp_pi, logp_nx], dim=1)
        o = obs[:, None].expand(-1, acts.shape[1], -1)
        t = self.cql.temperature
        total = torch.zeros(())
        for critic in (self.critic1, self.critic2):
            q = critic(o, acts)                                               # (B, 3n)
            lse = t * torch.logsumexp(q / t - logp, dim=1)
            if self.split:
                total = total + lse.mean() - critic(up_obs, up_act).mean()
            else:
                total = total + (lse - critic(obs, act)).mean()
        return total

    def critic_loss(self, obs, act, rew, nxt, done) -> torch.Tensor:
        loss = super().critic_loss(obs, act, rew, nxt, done)
        if self.alpha == 0:
            return loss
        pen = self.penalty(obs, act, nxt)
        self.last_penalty = float(pen.detach())
        if not self.lagrange:
            return loss + self.alpha * pen
        # the dual step: alpha grows while the penalty is above the target gap, shrinks below it
        alpha = self.log_alpha.exp().clamp(0.0, 1e6)
        loss_alpha = -(alpha * (pen.detach() - self.cql.target_gap))
        self.opt_alpha.zero_grad(set_to_none=True)
        loss_alpha.backward()
        self.opt_alpha.step()
        self.last_alpha = float(alpha.detach())
        return loss + alpha.detach() * (pen - self.cql.target_gap)

    def actor_loss(self, obs) -> torch.Tensor:
        """TD3's, or with the Gaussian actor SAC's: temp * log pi(a|s) - min(Q1, Q2)(s, a), a ~ pi, after a
        step of the temperature toward the target entropy."""
        if not self.soft:
            return super().actor_loss(obs)
        a, logp = self.actor.sample(obs, None, self.gen)
        loss_t = -(self.log_temp.exp() * (logp.detach() + self.target_entropy)).mean()
        self.opt_temp.zero_grad(set_to_none=True)
        loss_t.backward()
        self.opt_temp.step()
        temp = float(self.log_temp.detach().exp())
        self.last_temp = temp
        return (temp * logp - torch.min(self.critic1(obs, a), self.critic2(obs, a))).mean()

    def training_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        tensors, meta = super().training_state()
        tensors["log_alpha"] = self.log_alpha.detach().clone().reshape(1)
        t, meta["opt_alpha"] = optimizer_state(self.opt_alpha, "opt_alpha")
        tensors.update(t)
        tensors["log_temp"] = self.log_temp.detach().clone().reshape(1)
        t, meta["opt_temp"] = optimizer_state(self.opt_temp, "opt_temp")
        tensors.update(t)
        meta["alpha"] = self.alpha
        return tensors, meta

    def load_training_state(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        super().load_training_state(tensors, meta)
        if "log_alpha" in tensors:
            with torch.no_grad():
                self.log_alpha.copy_(tensors["log_alpha"].reshape(()))
            load_optimizer_state(self.opt_alpha, "opt_alpha", tensors, meta["opt_alpha"])
        if "log_temp" in tensors:
            with torch.no_grad():
                self.log_temp.copy_(tensors["log_temp"].reshape(()))
            load_optimizer_state(self.opt_temp, "opt_temp", tensors, meta["opt_temp"])
