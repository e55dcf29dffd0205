"""The hybrid world-model TD3 agent of the method paper: L_actor = lam * L_TD3 + (1 - lam) * L_WM.

L_WM back-propagates through short imagined rollouts of a frozen, differentiable
world model (Dreamer-like, the value gradient of MAAC):

    L_WM = -mean over start points of [ sum_{j<H} gamma^j r_hat_j + gamma^H min(Q1, Q2)(s_H, pi(s_H)) ]

from history windows sampled from the replay buffer, actions from the actor (no
exploration noise), r_hat by IndPenSim's bookkeeping on the predicted V and P
(``operators.surrogate.step_yield_kg``, in the critics' units: times TD3's
reward scale). Neither the world model's nor the critics' weights take a
gradient from it: the world model is frozen, the critics are switched off
for the term. Both terms estimate the same discounted return in the same units;
the L_WM term is multiplied by the detached ratio mean|Q| / mean|G| (TD3+BC's
device) so that lam alone sets the two gradients' shares. lam = 1 is TD3
exactly (L_WM is not even computed).

What the actor sees (``ModelView``): the time and the world model's state
channels, each normalised by the world model's training statistics. On the
plant those are the measured channels and, for the unmeasured ones (X, P, S,
PAA, NH3, viscosity), the UKF's estimates of the ``estimated`` observation set;
in imagination they are the world model's own predictions. The two are the
same channels, so one actor reads both: an actor trained on the plant's full
observation could not be evaluated inside an imagined rollout, where only
the model's state exists.

``--model pensim-equations`` (``EquationsImagination``) puts IndPenSim's own equations in the world model's
place: ``operators.mechanistic.TorchPlant`` from the UKF's estimate of each buffered plant state (kept in
the buffer as the batch runs), differentiable in the actions; the method with a world model whose response
and gradient are right (``results/response-v1``), the ablation that separates the method from its models'
errors. Its warm-up batches are the equations' own (``_equations_warmup``: the population's mean plant,
stepped by the engine from t = 0); it has no weights to refit.

Stages (``train_hybrid``): a warm-up of imagined batches stepped by the frozen
model (or ensemble) from logged 8-h windows of its training data (no plant
batch), the imagined reward penalised by the members' disagreement on it
(MOPO) and an imagined batch cut where their states disagree (MOReL); then
online plant batches on the vector environment, the world model optionally
refit every ``refit_every`` plant batches on its training data plus the new
batches, as a new checkpoint.
"""
from __future__ import annotations

import copy
import math
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pendata.env import DEVIATION, ENV_ACTIONS, INPUTS, deviation_inputs
from pendata.parallel import set_threads
from pendata.schema import BATCH_HOURS, window_points

from .td3 import TD3, TD3Config

#: the PAA feed is the plant's loop's, not the agent's: imagination runs the loop on the model's PAA
_FPAA = INPUTS.index("Fpaa")


@dataclass(frozen=True)
class HybridConfig:
    """The hybrid agent's own settings (on top of TD3's and the training run's)."""

    model: str = field(default="fno-pensim-v1", metadata={
        "help": "world model (a zoo name or a checkpoint folder; an ensemble gives the warm-up its uncertainty; "
                "pensim-equations: IndPenSim's own equations, differentiable, from the UKF's estimate; its warm-up "
                "batches are the population's mean plant)"})
    root: str | None = field(default=None, metadata={
        "help": "root of the world model's training dataset, where the warm-up takes its logged windows from "
                "(default $PENDATA_HOME, else ./datasets)"})
    lam: float = field(default=0.5, metadata={"help": "weight of L_TD3 in the actor loss (1: TD3 exactly)"})
    lam_online: float | None = field(default=None, metadata={
        "help": "weight of L_TD3 from the first plant batch on (default: lam; 1: the warmed-up agent goes on as "
                "TD3, its critics fitted to the plant's batches, the world model still rating its snapshots)"})
    horizon: int = field(default=10, metadata={"help": "imagined steps H of the model-based actor loss"})
    wm_batch: int = field(default=64, metadata={"help": "start points of each model-based actor loss"})
    warmup_batches: int = field(default=32, metadata={"help": "imagined batches before any plant batch (0: none)"})
    warmup_envs: int = field(default=16, metadata={"help": "imagined batches stepped together"})
    warmup_updates_per_step: float = field(default=0.25, metadata={
        "help": "gradient updates per imagined transition"})
    #: chosen on the development seeds 201-220 (results/hybrid-penalty-dev-v1, three training seeds each over
    #: fno-pensim-v6): 0.25 gained +220.9 kg over the recipe, 1.0 (the default before) +138.5, none +182.7
    penalty: float = field(default=0.25, metadata={
        "help": "MOPO coefficient: imagined reward minus this times the members' std of it (0: none)"})
    cut: float = field(default=0.25, metadata={
        "help": "MOReL threshold: an imagined batch ends where the members' state std, in units of each "
                "channel's spread, averages above this (0: never)"})
    #: measured on the development seeds 201-220 (results/hybrid-refit-dev-v1, three training seeds over
    #: fno-pensim-v6): refits every 4 plant batches, one epoch each, gained +201.7 kg over the recipe, the frozen
    #: model +220.9; the new batches are 4-8 of the refit's 800-odd, so they weigh little in it
    refit_every: int = field(default=0, metadata={"help": "plant batches between world-model refits (0: never)"})
    refit_epochs: int = field(default=2, metadata={"help": "epochs of each refit, from the current weights"})
    #: with the actor trained from the first update, its gradient is an untrained critic's: in a
    #: measured run (2 warm-up batches, seeds 201-202) every action went to a corner of the box in
    #: 400 actor updates (Fs -1, Fg +1, pressure +1, ...) and the plant batch lost 500 kg; the critic
    #: first learns the recipe's neighbourhood from the imagined batches, as TD3's random steps do
    actor_start: int = field(default=2000, metadata={
        "help": "critic updates before the actor's first (the actor stays at the recipe meanwhile; 0: none)"})
    zero_init: bool = field(default=True, metadata={
        "help": "start the actor at the recipe (zero output layer): prior knowledge every method has"})
    #: the TD3 term follows critics fitted to a handful of plant batches; in results/agents-nofeed-v1 one
    #: training seed's actor left its first plant batch's +266 kg for -56 kg on the held-out seeds while its
    #: own world model rated that last actor at -122 kg: the model can tell the agent which snapshot to keep
    select: int = field(default=8, metadata={
        "help": "logged windows of the world model's training data on which its imagined batches score the "
                "actor's snapshots (the start, after the warm-up, after each plant episode) by the penalised "
                "gain over the recipe; the final policy is the best-rated one (0: the last actor; the "
                "equations' runs keep the last actor)"})
    #: in results/agents-warmup-v1 fno-pensim-v8 rated every snapshot of one actor (held in a corner of the box,
    #: aeration down) +162 kg, the plant gave -482 kg; mlp-pensim-v5 rated the three final policies in the
    #: plant's order: a model of another family does not share the own model's miss
    judges: str = field(default="", metadata={
        "help": "comma-separated world models (zoo names or folders) that also rate the snapshots, each on its "
                "own training data's windows; the kept snapshot is the one whose lowest rating over the own model "
                "and the judges is highest (pessimism across models; empty: the own model alone)"})

    def __post_init__(self) -> None:
        for name in ("lam", "lam_online"):
            v = getattr(self, name)
            if v is not None and not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1] (got {v})")
        for name in ("horizon", "wm_batch", "warmup_envs", "refit_epochs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer (got {v!r})")
        for name in ("warmup_batches", "refit_every", "actor_start", "select"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be a whole number >= 0 (got {v!r})")
        if not isinstance(self.judges, str) or any(not j.strip() for j in self.judges.split(",") if self.judges):
            raise ValueError(f"judges must be comma-separated world-model names (got {self.judges!r})")
        for name in ("penalty", "cut", "warmup_updates_per_step"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v})")

    def judge_names(self) -> list[str]:
        """The judges, in order, without repeats."""
        return list(dict.fromkeys(j.strip() for j in self.judges.split(","))) if self.judges else []


class ModelView:
    """The actor's observation: time and a world model's state channels, normalised by its statistics."""

    def __init__(self, model) -> None:
        cfg = model.config
        self.states = tuple(cfg.states)
        self.names = ("t_h",) + self.states
        st = cfg.stats
        s_mean = np.asarray(st.get("state_mean", [0.0] * len(self.states)), dtype=np.float64)
        s_std = np.asarray(st.get("state_std", [1.0] * len(self.states)), dtype=np.float64)
        # the culture time is uniform over the batch
        self.mean = np.concatenate([[BATCH_HOURS / 2], s_mean]).astype(np.float32)
        self.std = np.concatenate([[BATCH_HOURS / math.sqrt(12)], s_std]).astype(np.float32)
        self._mean_t, self._std_t = torch.from_numpy(self.mean), torch.from_numpy(self.std)
        self.model_inputs = [INPUTS.index(a) for a in cfg.actions]
        self.iv, self.ip = self.states.index("V"), self.states.index("P")
        self.idis = list(cfg.actions).index("discharge")

    def columns(self, obs_names) -> list[int]:
        """Columns of an observation set holding each view channel (a state, else its ``_hat`` estimate)."""
        obs_names = list(obs_names)
        cols = []
        for c in self.names:
            if c in obs_names:
                cols.append(obs_names.index(c))
            elif f"{c}_hat" in obs_names:
                cols.append(obs_names.index(f"{c}_hat"))
            else:
                raise ValueError(f"the world model's state {c!r} is not observed: use obs 'estimated' or 'oracle'")
        return cols

    def encode(self, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """z (B, 1 + S) of physical states (B, S) at times t (B)."""
        return (torch.cat([t[:, None], s], dim=-1) - self._mean_t) / self._std_t


@contextmanager
def _frozen(critics):
    """The critics take no gradient from the model-based term (their weights' requires_grad off inside)."""
    for c in critics:
        c.requires_grad_(False)
    try:
        yield
    finally:
        for c in critics:
            c.requires_grad_(True)


class Imagination:
    """Rollouts of a frozen world model under the actor: the model-based actor loss and imagined batches."""

    def __init__(self, model, view: ModelView, recipe: np.ndarray, dt_h: float, gamma: float, reward_scale: float,
                 horizon: int, batch: int) -> None:
        if isinstance(model, torch.nn.Module):                              # frozen (the equations have no weights)
            model = model.eval().requires_grad_(False)
        self.model, self.view, self.dt_h = model, view, dt_h
        self.recipe = torch.from_numpy(recipe.astype(np.float32))           # (T, 7) INPUTS order
        self.T = recipe.shape[0]
        self.gamma, self.reward_scale, self.H, self.batch = gamma, reward_scale, horizon, batch
        self.n_hist = self._history_points(model, dt_h)
        self.model_steps = 0

    @staticmethod
    def _history_points(model, dt_h: float) -> int:
        """Rows of history a rollout starts from: the world model's window."""
        return window_points(model.config.history_hours, dt_h)

    def members(self, h, dt: torch.Tensor, memory=None) -> tuple[torch.Tensor, object]:
        """Next states of every member (K, B, S), an ensemble's members or the one model, from one shared
        window; and the memory the next step reads (``operators.base.WorldModel.advance``)."""
        per = getattr(self.model, "member_advance", None)
        if per is not None:
            return per(h, dt, memory)
        nxt, memory = self.model.advance(h, dt, memory)
        return nxt[None], memory

    def inputs(self, k: torch.Tensor, a: torch.Tensor, loop, s: torch.Tensor, tk: torch.Tensor) -> torch.Tensor:
        """The plant's inputs (B, 7) at steps k under actions a from states s at times tk: the recipe's
        deviations, the PAA feed the plant's loop (``operators.surrogate.PaaLoop``; None: the recipe's) sets."""
        u = deviation_inputs(self.recipe[k.clamp(max=self.T - 1)], a)
        if loop is None:
            return u
        fpaa = loop(tk, s[:, loop.state_index], u[:, _FPAA])
        return torch.cat([u[:, :_FPAA], fpaa[:, None], u[:, _FPAA + 1:]], dim=-1)

    def loop(self, history):
        """The PAA loop started from a history's last points (model-order inputs), or None."""
        from operators.base import MODEL_INPUTS
        from operators.surrogate import PaaLoop

        assert MODEL_INPUTS.index("Fpaa") == _FPAA
        return PaaLoop.for_model(self.model.config, history, self.dt_h)

    def loss(self, buf, rng: np.random.Generator, actor, critics) -> tuple[torch.Tensor, torch.Tensor]:
        """L_WM on ``batch`` start points from the buffer, and the mean |return| it estimates (detached)."""
        from operators.base import History
        from operators.surrogate import step_yield_kg

        v = self.view
        e, k = buf.sample_steps(self.batch, rng, first=self.n_hist - 1)
        rows = k[:, None] + np.arange(-self.n_hist + 1, 1)[None]
        states = torch.from_numpy(buf.states[e[:, None], rows])
        acts = torch.from_numpy(buf.inputs[e[:, None], rows][..., v.model_inputs])
        t = torch.from_numpy(buf.t[e[:, None], rows])
        kk = torch.from_numpy(k)
        loop = self.loop(History(states, acts, t))
        dt = torch.full((len(k),), self.dt_h)
        with _frozen(critics):
            s, tk, G = states[:, -1], t[:, -1], torch.zeros(len(k))
            alive, disc = torch.ones(len(k)), 1.0
            roll = self.model.start(History(states, acts, t))
            for j in range(self.H):
                a = actor(v.encode(s, tk))
                u = self.inputs(kk + j, a, loop, s, tk)
                um = u[:, v.model_inputs]
                nxt, roll = self.model.step(roll, um, dt)
                r = step_yield_kg(s[:, v.iv], s[:, v.ip], nxt[:, v.iv], nxt[:, v.ip], um[:, v.idis], self.dt_h)
                G = G + disc * alive * r * self.reward_scale
                alive = alive * ((kk + j + 1) < self.T).float()
                disc *= self.gamma
                tk = tk + self.dt_h
                s = nxt
            z = v.encode(s, tk)
            a = actor(z)
            q = torch.min(critics[0](z, a), critics[1](z, a))
            G = G + disc * alive * q
        self.model_steps += self.H * len(k)
        return -G.mean(), G.detach().abs().mean()

    def episodes(self, history, k0: int, act, penalty: float, cut: float, on_step=None,
                 until: int | None = None) -> dict:
        """Imagined batches from logged windows ending at row k0 to the batch's end (or their cut; or short
        rollouts: to step ``until``, the last transition not done).

        ``history``: operators.base.History of the windows (B, n_hist, .), physical units, the
        inputs after each point (the last one's is the first imagined step's and is replaced);
        ``act(z, k)`` gives actions (B, 6). Returns the rows and steps for an EpisodeBuffer, the
        penalised rewards, the mean disagreement and where each batch was cut. ``on_step(k, step)``
        is called after each step (the trainer's updates).
        """
        from operators.base import History
        from operators.surrogate import step_yield_kg

        v = self.view
        B, T = history.states.shape[0], self.T
        states, acts, t = history.states.clone(), history.actions[..., :].clone(), history.t.clone()
        loop = self.loop(history)
        dt = torch.full((B,), self.dt_h)
        std = torch.as_tensor(np.asarray(self.model.config.stats.get("state_std", [1.0] * len(v.states)),
                                         dtype=np.float32))
        alive = np.ones(B, dtype=bool)
        cut_at = np.full(B, -1)
        disagreement = []
        s, tk = states[:, -1], t[:, -1]
        with torch.no_grad():
            memory = self.model.start(history).memory       # a stateful model's read of the window (else None)
        for k in range(k0, T if until is None else min(T, until)):
            with torch.no_grad():
                a = torch.as_tensor(act(v.encode(s, tk), k), dtype=torch.float32)
                u = self.inputs(torch.full((B,), k), a, loop, s, tk)
                um = u[:, v.model_inputs]
                acts = torch.cat([acts[:, :-1], um[:, None]], dim=1)
                m, memory = self.members(History(states, acts, t), dt, memory)   # (K, B, S)
                nxt = m.mean(0)
                r_m = step_yield_kg(s[:, v.iv], s[:, v.ip], m[..., v.iv], m[..., v.ip], um[:, v.idis], self.dt_h)
                spread_r = r_m.std(0, unbiased=False) if m.shape[0] > 1 else torch.zeros(B)
                d = (m.std(0, unbiased=False) / std).mean(-1) if m.shape[0] > 1 else torch.zeros(B)
                r = r_m.mean(0) - penalty * spread_r
            done = np.zeros(B, dtype=bool)
            if k == T - 1:
                done[:] = True
            if cut > 0:
                stop = (d.numpy() > cut) & alive
                cut_at[stop] = k
                done |= stop
            disagreement.append(float(d[torch.from_numpy(alive)].mean()) if alive.any() else float("nan"))
            tk = tk + self.dt_h
            step = {"k": k, "live": alive.copy(), "z_next": v.encode(nxt, tk).numpy(), "act": a.numpy(),
                    "rew": r.numpy(), "done": done.astype(np.float32), "states_next": nxt.numpy(),
                    "inputs": u.numpy(), "t_next": tk.numpy()}
            self.model_steps += int(alive.sum()) * m.shape[0]
            if on_step is not None:
                on_step(k, step)
            alive &= ~done
            if not alive.any():
                break
            states = torch.cat([states[:, 1:], nxt[:, None]], dim=1)
            acts = torch.cat([acts[:, 1:], um[:, None]], dim=1)
            t = torch.cat([t[:, 1:], tk[:, None]], dim=1)
            s = nxt
        return {"cut_at": cut_at, "disagreement": disagreement}


class EquationsImagination(Imagination):
    """The model-based actor loss through IndPenSim's own equations (``operators.mechanistic``): imagined
    rollouts of ``TorchPlant`` from the plant states the buffer keeps (on the plant, the UKF's estimate of the
    state with the population's mean parameters; the equations' loops set the PAA feed), differentiable in
    the actions. The actor sees the plant's channels (``view_states``), as it sees the UKF's on the plant.
    Start points are drawn over the stored steps; one less than H steps before the batch's end starts H
    steps before it. The torch plant integrates at ``SUBSTEPS`` = 3 ETDRK4 sub-steps per 12-min step (half
    the cost of its default 6; the step's yield within about 1 % of the engine's on the first step from an
    estimate, 0.1 % after it; ``tests/test_mechanistic.py``)."""

    SUBSTEPS = 3

    @staticmethod
    def _history_points(model, dt_h: float) -> int:
        return 1                                                # a plant state, not a window

    def loss(self, buf, rng: np.random.Generator, actor, critics) -> tuple[torch.Tensor, torch.Tensor]:
        from operators.mechanistic import TorchPlant, view_states

        v = self.view
        e, k = buf.sample_steps(self.batch, rng)
        k = np.minimum(k, self.T - self.H)
        plant = TorchPlant.unpack(buf.plant[e, k], k, self.SUBSTEPS)
        kk = torch.from_numpy(k)
        tk = torch.from_numpy(buf.t[e, k])
        s = view_states(plant, v.states).float()
        with _frozen(critics):
            G, disc = torch.zeros(len(k)), 1.0
            for j in range(self.H):
                a = actor(v.encode(s, tk))
                u = deviation_inputs(self.recipe[kk + j], a)
                G = G + disc * plant.step(u).float() * self.reward_scale
                disc *= self.gamma
                tk = tk + self.dt_h
                s = view_states(plant, v.states).float()
            z = v.encode(s, tk)
            a = actor(z)
            G = G + disc * torch.min(critics[0](z, a), critics[1](z, a))
        self.model_steps += self.H * len(k)
        return -G.mean(), G.detach().abs().mean()

    def episodes(self, *args, **kwargs):
        raise NotImplementedError("the equations' imagined batches start from a plant state, not a logged window: "
                                  "policies.hybrid._equations_warmup")


class HybridTD3(TD3):
    """TD3 whose actor loss blends in the model-based term; lam = 1 is TD3 update for update."""

    def __init__(self, n_obs: int, n_act: int, cfg: TD3Config, hyb: HybridConfig, seed: int = 0,
                 mask: torch.Tensor | None = None) -> None:
        super().__init__(n_obs, n_act, cfg, seed=seed, mask=mask)
        self.hyb = hyb
        self.imagination: Imagination | None = None
        self.buffer = None
        self.rng: np.random.Generator | None = None
        self.last = {}
        #: the actor loss's weight of L_TD3 now: lam, lam_online once the plant batches begin (``online``)
        self.lam = hyb.lam
        if hyb.zero_init:
            with torch.no_grad():
                last = self.actor.net[-1]
                last.weight.zero_()
                last.bias.zero_()
            self.actor_t.load_state_dict(self.actor.state_dict())
            self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr_actor)

    def attach(self, imagination: Imagination, buffer, rng: np.random.Generator) -> None:
        """Where the model-based term draws its windows and its randomness from."""
        self.imagination, self.buffer, self.rng = imagination, buffer, rng

    def online(self) -> None:
        """The plant's batches begin: the actor loss takes ``lam_online`` from here on (if set)."""
        if self.hyb.lam_online is not None:
            self.lam = self.hyb.lam_online

    def hybrid_actor_loss(self, obs: torch.Tensor) -> torch.Tensor:
        l_td3 = self.actor_loss(obs)
        lam = self.lam
        if lam == 1.0 or self.imagination is None:
            return l_td3
        l_wm, g_abs = self.imagination.loss(self.buffer, self.rng, self.actor, (self.critic1, self.critic2))
        scale = l_td3.detach().abs() / g_abs.clamp_min(1e-8)
        self.last = {"l_td3": float(l_td3.detach()), "l_wm": float(l_wm.detach()), "scale": float(scale)}
        return lam * l_td3 + (1.0 - lam) * scale * l_wm

    def update(self, batch, actor_loss_fn=None) -> dict:
        # the critics alone (their targets following as in TD3) until actor_start updates are done
        return super().update(batch, actor_loss_fn or self.hybrid_actor_loss,
                              train_actor=self.updates >= self.hyb.actor_start)


def describe() -> str:
    """One line on the action encoding the hybrid's imagination uses (for cards)."""
    return (f"actions: deviations in [-1, 1] of {', '.join(ENV_ACTIONS)} (±{DEVIATION:.0%} of the recipe), "
            "the PAA feed set by the plant's PAA loop run on the model's own PAA")


def warmup_windows(model, n: int, n_hist: int, rng: np.random.Generator, root):
    """n logged windows (the first n_hist points of batches of the model's own training data): History, k0."""
    from operators.base import History
    from operators.data import load_for_model

    from .networks import PolicyError

    did = model.config.dataset.get("id")
    if not did:
        raise PolicyError("the world model names no training dataset to start its imagined batches from")
    try:
        tr = load_for_model(did, "train", model.config, root)
    except ValueError as exc:      # ModelError: the dataset is not under the root
        raise PolicyError(f"the warm-up starts from the world model's training data: {' '.join(str(exc).split())}"
                          ) from None
    fp = model.config.dataset.get("fingerprint")
    if fp and tr.source.get("fingerprint") != fp:
        raise PolicyError(f"{did} under the root is not the data the world model was trained on (fingerprint "
                          f"{tr.source.get('fingerprint', '')[:12]}, the model's {fp[:12]})")
    b = rng.integers(0, tr.n_batches, n)
    hist = History(torch.from_numpy(tr.states[b, :n_hist]), torch.from_numpy(tr.actions[b, :n_hist]),
                   torch.from_numpy(tr.t[b, :n_hist].astype(np.float32)))
    return hist, n_hist - 1, tr.source


#: the equations' imagined batches start from the initial states of these seeds (not plant or evaluation seeds)
WARMUP_SEED0 = 3_000_000


def _equations_warmup(model, view: ModelView, buf, recipe: np.ndarray, hyb: HybridConfig, seed: int, act,
                      updates, log) -> dict:
    """The warm-up in IndPenSim's equations: imagined batches of the population's mean plant (its mean
    parameters, no disturbances: the equations' knowledge of a batch before it starts; the initial states of
    seeds from ``WARMUP_SEED0``), stepped by the engine itself under the actor, from t = 0 to the batch's end.
    The buffer keeps their exact plant states, so the model-based actor loss starts from them as it starts
    from the UKF's estimates on the plant. One model, so no disagreement: no penalty and no cut.

    ``act(z)`` gives the exploring actions (B, 6); ``updates(n)`` does the updates n new transitions earn."""
    from operators.mechanistic import TorchPlant
    from pendata.sim.engine import RECORD, Engine

    from .buffer import EpisodeBuffer

    assert isinstance(buf, EpisodeBuffer) and buf.plant is not None
    s_cols = [RECORD.index(c) for c in view.states]
    u_cols = [RECORD.index(c) for c in INPUTS]
    i_yield = RECORD.index("yield_kg")
    seeds_all = [WARMUP_SEED0 + 10_000 * seed + i for i in range(hyb.warmup_batches)]
    out = {"batches": 0, "imagined_steps": 0, "cut": 0, "mean_yield_kg": [], "disagreement": [], "seeds": seeds_all}
    for c0 in range(0, hyb.warmup_batches, hyb.warmup_envs):
        seeds = seeds_all[c0:c0 + hyb.warmup_envs]
        n = len(seeds)
        eng = Engine(12.0)
        rows = eng.reset(seeds)
        eng.make_nominal()

        def row0(rows, k, dt_h=eng.dt_h):   # the loops' flows are NaN before the first step: 0, as the env's
            s = np.nan_to_num(rows[:, s_cols].astype(np.float32))
            t = np.full(rows.shape[0], k * dt_h, dtype=np.float32)
            return s, t, view.encode(torch.from_numpy(s), torch.from_numpy(t)).numpy()

        s, t, z = row0(rows, 0)
        slots = buf.begin(n, {"z": z[:, None], "states": s[:, None], "t": t[:, None],
                              "inputs": np.zeros((n, 1, len(INPUTS))), "plant": TorchPlant.pack(eng)[:, None]},
                          first=0, imagined=True)
        live = np.ones(n, dtype=bool)
        gained = np.zeros(n)
        for k in range(eng.n_steps):
            with torch.no_grad():
                a = act(torch.from_numpy(z))
            rows = eng.step(deviation_inputs(recipe[k], a))
            r = np.nan_to_num(rows[:, i_yield])
            done = np.full(n, k == eng.n_steps - 1) | ~np.isfinite(rows[:, s_cols]).all(1)
            s, t, z = row0(rows, k + 1)
            buf.write(slots, k, live, z, a, r.astype(np.float32), done.astype(np.float32), s,
                      rows[:, u_cols], t, TorchPlant.pack(eng))
            gained[live] += r[live]
            updates(int(live.sum()))
            live &= ~done
            if not live.any():
                break
        out["batches"] += n
        out["mean_yield_kg"].append(float(gained.mean()))
        out["disagreement"].append(0.0)
        log(f"warm-up batches {c0 + n}/{hyb.warmup_batches} in the equations: mean imagined yield "
            f"{gained.mean():.0f} kg")
    out["imagined_steps"] = int(buf.transitions)
    return out


def train_hybrid(cfg, out, log=print, progress: bool = False, resume: bool = False) -> tuple:
    """Warm up in the frozen world model, then train on the plant; evaluate, write the policy folder."""
    import time
    from dataclasses import asdict

    from operators import load_pretrained
    from operators.base import ModelError
    from operators.mechanistic import EQUATIONS, EquationsWorld, TorchPlant
    from pendata.env import OBS_SETS, PenSimVectorEnv

    from .buffer import EpisodeBuffer
    from .evaluate import recipe_run, run_policy, versus, write_evaluation
    from .networks import ActorPolicy, PolicyConfig, PolicyError, explore, random_actions, save_policy
    from .registry import agent_spec
    from .train import TRAIN_SEED0, code_fingerprint, policy_card

    if resume:
        raise PolicyError("--resume: the hybrid agent does not resume mid-run (scripts/agents.py caches whole runs)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PolicyError(f"--out {out}: exists and is not an empty folder")
    from pendata import store

    try:
        store.check_writable(out, folder=True)
    except store.StoreError as exc:
        raise PolicyError(f"--out {exc}") from None
    hyb = cfg.hybrid
    equations = hyb.model == EQUATIONS
    if equations:
        if hyb.refit_every:
            raise PolicyError(f"--model {EQUATIONS}: the equations have no weights to refit (--refit-every 0)")
        if cfg.obs != "estimated":
            raise PolicyError(f"--model {EQUATIONS} starts from the UKF's estimate: use --obs estimated")
        model = EquationsWorld()
    else:
        try:
            model = load_pretrained(hyb.model)
        except ModelError as exc:
            raise PolicyError(f"--model {exc}") from None
    view = ModelView(model)
    try:
        view.columns(OBS_SETS[cfg.obs])
    except ValueError as exc:
        raise PolicyError(f"--obs {cfg.obs}: {exc}") from None
    judges = _load_judges(hyb, view, equations)
    set_threads(cfg.threads)
    rng = np.random.default_rng([cfg.seed, 7])
    env = PenSimVectorEnv(cfg.envs, obs=cfg.obs)
    T, n_act = env.n_steps, len(ENV_ACTIONS)
    cols = view.columns(env.obs_names)
    input_cols = [list(env.obs_names).index(c) for c in INPUTS]
    agent = agent_spec("hybrid").make(len(view.names), n_act, cfg, cfg.seed)
    n_eps = hyb.warmup_batches + -(-cfg.steps // T)          # imagined and plant batches
    buf = EpisodeBuffer(len(view.names), n_act, len(view.states), len(INPUTS), T,
                        capacity=max(1, min(n_eps + cfg.envs, -(-cfg.buffer // T) + cfg.envs)),
                        n_plant=TorchPlant.PACKED if equations else 0)
    imag = (EquationsImagination if equations else Imagination)(
        model, view, env.recipe, env.dt_h, cfg.td3.gamma, cfg.td3.reward_scale, hyb.horizon, hyb.wm_batch)

    def estimates() -> np.ndarray | None:
        """The UKF's estimate of every plant now, packed (mean parameters: on development seeds they planned
        better than the filter's, scripts/probe_estimated_mpc.py)."""
        if not equations:
            return None
        return np.concatenate([TorchPlant.pack(env.estimated_plant(1, b, parameters=False))
                               for b in range(cfg.envs)])
    agent.attach(imag, buf, rng)
    pcfg = PolicyConfig(algo="hybrid", obs=cfg.obs, obs_names=tuple(env.obs_names), n_act=n_act,
                        hidden=cfg.td3.hidden, obs_mean=tuple(map(float, view.mean)),
                        obs_std=tuple(map(float, view.std)), training=asdict(cfg), inputs=view.names,
                        moves=cfg.moved())
    policy = ActorPolicy(pcfg, agent.actor)
    losses: list[float] = []
    debt = [0.0]

    def updates(n_new: float, per: float) -> None:
        debt[0] += n_new * per
        while debt[0] >= 1.0 and buf.transitions >= cfg.td3.batch_size:
            info = agent.update(buf.sample(cfg.td3.batch_size, rng))
            losses.append(info["critic_loss"])
            debt[0] -= 1.0
        del losses[:-200]

    def noisy(a: np.ndarray) -> np.ndarray:
        return explore(agent.actor, a, cfg.td3.exploration_noise, rng)

    t0 = time.perf_counter()
    record: dict = {"world_model": {"name": str(hyb.model), "family": model.config.family,
                                    "dataset": dict(model.config.dataset)}}
    select = hyb.select if not equations else 0
    snapshots: list[tuple[str, dict]] = []

    def snapshot(name: str) -> None:
        if select:
            snapshots.append((name, {k: v.clone() for k, v in agent.actor.state_dict().items()}))
    snapshot("start")
    # -- the warm-up: imagined batches only, from logged windows of the model's training data
    warm = {"batches": 0, "imagined_steps": 0, "cut": 0, "mean_yield_kg": [], "disagreement": []}
    if hyb.warmup_batches and equations:
        warm.update(_equations_warmup(model, view, buf, env.recipe, hyb, cfg.seed,
                                      lambda z: noisy(agent.actor(z).numpy()),
                                      lambda n: updates(n, hyb.warmup_updates_per_step), log))
        record["warmup_windows"] = {"id": EQUATIONS, "seeds": warm.pop("seeds")}
        warm["seconds"] = time.perf_counter() - t0
    elif hyb.warmup_batches:
        hist, k0, source = warmup_windows(model, hyb.warmup_batches, imag.n_hist, rng,
                                           Path(hyb.root) if hyb.root else None)
        record["warmup_windows"] = source
        for c0 in range(0, hyb.warmup_batches, hyb.warmup_envs):
            sl = slice(c0, min(c0 + hyb.warmup_envs, hyb.warmup_batches))
            from operators.base import History

            h = History(hist.states[sl], hist.actions[sl], hist.t[sl])
            n = h.states.shape[0]
            z0 = torch.stack([view.encode(h.states[:, i], h.t[:, i]) for i in range(k0 + 1)], dim=1)
            slots = buf.begin(n, {"z": z0.numpy(), "states": h.states.numpy(), "t": h.t.numpy(),
                                  "inputs": plant_inputs(h.actions.numpy(), model)[:, :k0 + 1]}, first=k0,
                              imagined=True)
            gained = np.zeros(n)

            def act(z, k):
                with torch.no_grad():
                    return noisy(agent.actor(z).numpy())

            def on_step(k, st, slots=slots, gained=gained):
                live = st["live"]
                buf.write(slots, k, live, st["z_next"], st["act"], st["rew"], st["done"], st["states_next"],
                          st["inputs"], st["t_next"])
                gained[live] += st["rew"][live]
                updates(int(live.sum()), hyb.warmup_updates_per_step)

            res = imag.episodes(h, k0, act, hyb.penalty, hyb.cut, on_step)
            warm["batches"] += n
            warm["cut"] += int((res["cut_at"] >= 0).sum())
            warm["mean_yield_kg"].append(float(gained.mean()))
            warm["disagreement"].append(float(np.nanmean(res["disagreement"])))
            log(f"warm-up batches {c0 + n}/{hyb.warmup_batches}: imagined gain after {k0 * env.dt_h:g} h "
                f"{gained.mean():.0f} kg{' (penalised)' if hyb.penalty else ''}, {warm['cut']} cut, {agent.updates:,} updates"
                + (f", critic loss {np.mean(losses):.4g}" if losses else ""))
        warm["imagined_steps"] = int(buf.transitions)
        warm["seconds"] = time.perf_counter() - t0
    record["warmup"] = warm
    if hyb.warmup_batches:
        snapshot("warm-up")
    # -- the online stage: plant batches
    agent.online()
    t1 = time.perf_counter()
    done_steps, episode, returns, batch_yields = 0, 0, [], []
    plant_rows, refits = [], []            # the plant batches so far (the refit's new data), the refit models
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, unit="step", desc="hybrid")
    while done_steps < cfg.steps:
        seeds = [TRAIN_SEED0 + episode * cfg.envs + i for i in range(cfg.envs)]
        o, _ = env.reset(seed=seeds)
        rows = [env.rows]
        x = o[:, cols]
        p0 = estimates()
        slots = buf.begin(cfg.envs, {"z": policy.normalise(o).numpy()[:, None], "states": x[:, None, 1:],
                                     "t": x[:, None, 0], "inputs": np.zeros((cfg.envs, 1, len(INPUTS))),
                                     "plant": None if p0 is None else p0[:, None]}, first=0)
        ep_ret = np.zeros(cfg.envs)
        alive = np.ones(cfg.envs, dtype=bool)
        while not env.done and done_steps < cfg.steps:
            k = env.k
            z = policy.normalise(o)
            if done_steps < cfg.start_steps:
                a = random_actions(agent.actor, cfg.envs, rng)
            else:
                with torch.no_grad():
                    a = noisy(agent.actor(z).numpy())
            o2, r, term, _, _ = env.step(a)
            rows.append(env.rows)
            x2 = o2[:, cols]
            buf.write(slots, k, alive, policy.normalise(o2).numpy(), a, r.astype(np.float32),
                      term.astype(np.float32), x2[:, 1:], o2[:, input_cols], x2[:, 0], estimates())
            ep_ret += r * alive
            n_live = int(alive.sum())
            alive &= ~term
            o = o2
            done_steps += cfg.envs
            if bar is not None:
                bar.update(cfg.envs)
            if done_steps >= cfg.start_steps:
                updates(n_live, cfg.updates_per_step)
        returns.append(float(ep_ret.mean()))
        if env.done:
            batch_yields.append(ep_ret.tolist())
            plant_rows.append((np.stack(rows, axis=1), seeds))
            n_plant = sum(len(sd) for _, sd in plant_rows)
            if hyb.refit_every and n_plant // hyb.refit_every > len(refits) and done_steps < cfg.steps:
                model = _refit(model, plant_rows, hyb, cfg.seed + len(refits), log)
                refits.append(model)
                imag.model = model
        log(f"plant episode {episode}: mean batch yield {ep_ret.mean():.1f} kg over {cfg.envs} batches, "
            f"{done_steps:,} steps, {agent.updates:,} updates"
            + (f", critic loss {np.mean(losses):.4g}" if losses else "")
            + (f", L_WM x{agent.last.get('scale', float('nan')):.3g}" if agent.last else ""))
        snapshot(f"episode {episode}")
        episode += 1
    if bar is not None:
        bar.close()
    seeds = list(cfg.eval_seeds)
    if select:
        sel = record["selection"] = _select(agent.actor, snapshots, imag, hyb, cfg.seed, log, judges)
    train_s = time.perf_counter() - t0
    if select and sel["chosen"] != snapshots[-1][0]:     # the last actor's held-out yield, beside the chosen one's
        sel["last_eval_yield_kg"] = run_policy(policy, seeds, obs=cfg.obs)["summary"]["yield_kg"]["mean"]
        agent.actor.load_state_dict(dict(snapshots)[sel["chosen"]])
    if judges and sel["own_choice"] != sel["chosen"]:     # what the judges changed: the own model's pick's yield
        if sel["own_choice"] == snapshots[-1][0]:
            sel["own_eval_yield_kg"] = sel["last_eval_yield_kg"]
        else:
            agent.actor.load_state_dict(dict(snapshots)[sel["own_choice"]])
            sel["own_eval_yield_kg"] = run_policy(policy, seeds, obs=cfg.obs)["summary"]["yield_kg"]["mean"]
            agent.actor.load_state_dict(dict(snapshots)[sel["chosen"]])
    ev = run_policy(policy, seeds, obs=cfg.obs)
    rec = recipe_run(seeds)
    if select:
        sel.setdefault("last_eval_yield_kg", ev["summary"]["yield_kg"]["mean"])
    record.update({"train_seconds": train_s, "online_seconds": time.perf_counter() - t1, "plant_steps": done_steps,
                   "episodes": episode, "updates": agent.updates, "model_steps": imag.model_steps,
                   "episode_mean_yield_kg": returns, "batch_yields_kg": batch_yields, "eval_seeds": seeds,
                   "eval_yield_kg": ev["summary"]["yield_kg"]["mean"],
                   "recipe_yield_kg": rec["summary"]["yield_kg"]["mean"], "versus_recipe": versus(ev, rec),
                   "eval_summary": ev["summary"],
                   "constraint_violations": ev["summary"]["constraint_violations"]["mean"]})
    record["refits"] = [dict(m.config.dataset.get("refit", {})) for m in refits]
    record["code"] = code_fingerprint()
    pcfg = PolicyConfig(**{**asdict(pcfg), "training": {**asdict(cfg), "record": record}})

    def save_refits(tmp):
        for i, m in enumerate(refits):        # each refit world model, a checkpoint naming what it was refit on
            m.save(tmp / "world-models" / f"refit-{i + 1}")
        write_evaluation(tmp, ev)

    folder = save_policy(out, pcfg, agent.modules(), policy_card(out.name, pcfg, record), extra=save_refits)
    return folder, record


def _refit(model, plant_rows, hyb: HybridConfig, seed: int, log):
    """The world model refit on its training data plus the plant batches so far, from its current weights."""
    from operators.data import load_for_model, simulated_trajectories
    from operators.train import fine_tune

    root = Path(hyb.root) if hyb.root else None
    did = model.config.dataset.get("id")
    base = load_for_model(did, "train", model.config, root)
    val = load_for_model(did, "validation", model.config, root)
    rows = np.concatenate([r for r, _ in plant_rows])
    seeds = [s for _, sd in plant_rows for s in sd]
    new = simulated_trajectories(rows, base.dt_h, seeds, model.config.states, model.config.actions)
    ok = np.isfinite(new.states).all(axis=(1, 2))                 # a failed batch teaches nothing
    import dataclasses

    new = dataclasses.replace(new, states=new.states[ok], actions=new.actions[ok], t=new.t[ok],
                              discharge=new.discharge[ok], batch_ids=new.batch_ids[ok])
    refit, rec = fine_tune(model, [base, new], val, epochs=hyb.refit_epochs, seed=seed, log=log,
                           note={"plant_batches": [int(s) for s in np.asarray(seeds)[ok]],
                                 "base": {"id": did, "fingerprint": model.config.dataset.get("fingerprint")}})
    log(f"world model refit on {base.n_batches} + {new.n_batches} plant batches in {rec['seconds']:.0f} s "
        f"(validation {rec['best_val_loss']})")
    return refit


def _load_judges(hyb: HybridConfig, view: ModelView, equations: bool) -> list[tuple[str, object]]:
    """The judges' world models, each checked to predict every channel the actor reads; PolicyError else."""
    from operators import load_pretrained
    from operators.base import ModelError

    from .networks import PolicyError

    names = hyb.judge_names()
    if names and (equations or not hyb.select):
        raise PolicyError("--judges rate the snapshots the selection keeps: they need --select > 0 and a world "
                          "model other than the equations")
    out = []
    for name in names:
        try:
            judge = load_pretrained(name)
        except ModelError as exc:
            raise PolicyError(f"--judges {exc}") from None
        missing = [c for c in view.names if c not in ModelView(judge).names]
        if missing:
            raise PolicyError(f"--judges {name}: it does not predict {', '.join(missing)}, which the actor reads")
        out.append((name, judge))
    return out


def _ratings(actor, snapshots: list[tuple[str, dict]], imag: Imagination, hyb: HybridConfig, seed: int,
             to_actor=None) -> tuple[list[float], dict, int]:
    """Every snapshot's mean penalised imagined gain over the recipe on ``hyb.select`` windows of ``imag``'s
    model's training data; ``to_actor`` maps that model's view to the actor's (None: the same view)."""
    hist, k0, source = warmup_windows(imag.model, hyb.select, imag.n_hist, np.random.default_rng([seed, 11]),
                                       Path(hyb.root) if hyb.root else None)
    # the recipe and every snapshot in one imagined rollout of the windows repeated, a group of rows each:
    # one world-model call per step instead of one per snapshot (the rows do not interact)
    from operators.base import History

    n, groups = hist.states.shape[0], len(snapshots) + 1
    actors = []
    for _, sd in snapshots:
        a = copy.deepcopy(actor)
        a.load_state_dict(sd)
        actors.append(a)
    n_act = len(ENV_ACTIONS)

    def act(z, k):
        out = np.zeros((z.shape[0], n_act), np.float32)           # group 0: the recipe
        z = z if to_actor is None else to_actor(z)
        with torch.no_grad():
            for j, a in enumerate(actors, start=1):
                out[j * n:(j + 1) * n] = a(z[j * n:(j + 1) * n]).numpy()
        return out

    rep = History(*(torch.cat([x] * groups) for x in (hist.states, hist.actions, hist.t)))
    total = imagined_yield(imag, rep, k0, act, hyb.penalty).reshape(groups, n)
    gains = [float(np.mean(total[j] - total[0])) for j in range(1, groups)]
    return gains, source, k0


def _view_map(src: ModelView, dst: ModelView):
    """z in ``src``'s normalised channels -> z in ``dst``'s (every channel of dst in src)."""
    cols = [src.names.index(c) for c in dst.names]
    return lambda z: ((z * src._std_t + src._mean_t)[:, cols] - dst._mean_t) / dst._std_t


def _select(actor, snapshots: list[tuple[str, dict]], imag: Imagination, hyb: HybridConfig, seed: int,
            log, judges: list[tuple[str, object]] = ()) -> dict:
    """The snapshot the world model (its latest refit) rates best: the mean over ``hyb.select`` logged
    windows of its training data (drawn by their own generator: training is the same with or without this)
    of the imagined yield to the batch's end, MOPO-penalised, minus the recipe's on the same windows.
    With ``judges`` (name, world model) each also rates every snapshot so, on its own training data's
    windows, reading its predictions through the actor's view; the kept snapshot maximises the lowest
    rating over the own model and the judges. Leaves ``actor`` as it found it; the record names every
    snapshot's ratings and the chosen one."""
    import time

    t0 = time.perf_counter()
    gains, source, k0 = _ratings(actor, snapshots, imag, hyb, seed)
    names = [n for n, _ in snapshots]
    log("snapshots rated by the world model (penalised imagined gain, kg): "
        + ", ".join(f"{n} {g:+.0f}" for n, g in zip(names, gains)))
    rated = {}
    for name, judge in judges:
        jview = ModelView(judge)
        jimag = Imagination(judge, jview, imag.recipe.numpy(), imag.dt_h, imag.gamma, imag.reward_scale, 1, 1)
        rated[name], _, _ = _ratings(actor, snapshots, jimag, hyb, seed, _view_map(jview, imag.view))
        log(f"snapshots rated by the judge {name}: "
            + ", ".join(f"{n} {g:+.0f}" for n, g in zip(names, rated[name])))
    score = np.min([gains, *rated.values()], axis=0)
    best = int(np.argmax(score))
    log(f"keeping {names[best]}" + (f" (its lowest rating {score[best]:+.0f} kg)" if rated else ""))
    out = {"windows": {**source, "n": hyb.select}, "from_h": k0 * imag.dt_h, "snapshots": names,
           "gain_kg": gains, "chosen": names[best], "seconds": time.perf_counter() - t0}
    if rated:
        out.update({"judges": rated, "score_kg": score.tolist(), "own_choice": names[int(np.argmax(gains))]})
    return out


def imagined_yield(imag: Imagination, history, k0: int, act, penalty: float) -> np.ndarray:
    """Each window's imagined yield (kg) from row k0 to the batch's end under ``act``, uncut."""
    total = np.zeros(history.states.shape[0])

    def on_step(k, st):
        total[st["live"]] += st["rew"][st["live"]]

    imag.episodes(history, k0, act, penalty, 0.0, on_step)
    return total


def plant_inputs(actions: np.ndarray, model) -> np.ndarray:
    """A world model's inputs (..., A, its order) as the plant's seven (``INPUTS`` order; absent ones 0)."""
    names = list(model.config.actions)
    u = np.zeros(actions.shape[:-1] + (len(INPUTS),), dtype=np.float32)
    for j, c in enumerate(names):
        u[..., INPUTS.index(c)] = actions[..., j]
    return u


def imagined_gain(policy, model, seeds) -> dict:
    """How much a world model believes a policy gains over the recipe: its yield from the end of the
    history window to the batch's end, the policy's actions against zero deviations, in the model's
    rollouts from the simulator's first hours under the recipe (``operators.surrogate.SurrogateEnv``).

    ``policy``: an ActorPolicy that names its inputs (a hybrid agent's), read by name from the model's
    view and normalised as the policy was (so another world model can rate it, if it predicts every
    channel the policy reads; else a ValueError); returns the per-seed imagined yields and the mean
    predicted gain (kg). Compare with the plant's gain on the same seeds to see how far an agent exploits
    its model's errors.
    """
    from operators.surrogate import SurrogateEnv
    from pendata.env import PenSimVectorEnv

    view = ModelView(model)
    inputs = tuple(policy.config.inputs) or tuple(policy.config.obs_names)   # none named: its whole observation
    missing = [c for c in inputs if c not in view.names]
    if missing:
        raise ValueError(f"the world model does not predict {', '.join(missing)}, which the policy reads")
    cols = [view.names.index(c) for c in inputs]
    p_mean, p_std = (torch.tensor(policy.config.obs_mean, dtype=torch.float32),
                     torch.tensor(policy.config.obs_std, dtype=torch.float32))

    same = inputs == view.names and torch.equal(p_mean, view._mean_t) and torch.equal(p_std, view._std_t)

    def actor_on(z: torch.Tensor) -> np.ndarray:
        if same:                                                            # its own model's view
            return policy.actor(z).numpy()
        x = z * view._std_t + view._mean_t                                  # the view's physical channels
        return policy.actor((x[:, cols] - p_mean) / p_std).numpy()

    seeds = [int(s) for s in seeds]
    env = PenSimVectorEnv(1)
    sur = SurrogateEnv(model)
    sur.reset(seeds)
    imag = Imagination(model, view, env.recipe, env.dt_h, 1.0, 1.0, 1, 1)
    with torch.no_grad():
        pol = imagined_yield(imag, sur.history, sur.k, lambda z, k: actor_on(z), 0.0)
        rec = imagined_yield(imag, sur.history, sur.k,
                              lambda z, k: np.zeros((z.shape[0], len(ENV_ACTIONS)), np.float32), 0.0)
    return {"seeds": seeds, "from_h": sur.k * env.dt_h, "policy_kg": pol.tolist(), "recipe_kg": rec.tolist(),
            "gain_kg": float(np.mean(pol - rec))}
