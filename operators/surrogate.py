"""A world model as a batched environment, with the simulator engine's reset/step interface.

``reset(seeds)`` runs the real plant (pendata's simulator, default recipe)
for the model's first ``history_hours`` to give each batch a true history;
``step(u)`` then advances every batch with the world model under the
manipulated inputs u (batches x 7) and returns the predicted state rows and
the penicillin gained in the step (kg, IndPenSim's bookkeeping). An agent can
warm up here before it meets the plant.

``PaaLoop`` is the plant's PAA loop run on a world model's own PAA: the plant
overrides the recipe's PAA feed from 10 h on, the models learnt the feed it
applied, so every imagined batch (this env, the hybrid agent's rollouts, the
MPC over a world model) feeds its model through it.
"""
from __future__ import annotations

import numpy as np
import torch

from pendata import Engine, Recipe
from pendata.schema import batch_steps, window_points
from pendata.sim.control import PAA_FEED_MAX, PAA_KP, PAA_LOOP_START_H, PAA_SETPOINT, PAA_TI_H
from pendata.sim.engine import RECORD

from .base import History, ModelError, WorldModel


def step_yield_kg(v0, p0, v1, p1, discharge, dt_h: float):
    """Penicillin gained over a step (kg): IndPenSim's bookkeeping, V [L], P [g/L], discharge [L/h] over the step."""
    return (v1 * p1 - v0 * p0 + discharge * p1 * dt_h) / 1000.0


#: how an imagined batch feeds a world model the PAA on the env plant, which no config records; caches of
#: results that roll a model out under new inputs key on it (1: the recipe's feed plus its recent offset over
#: the history window; 2: ``PaaLoop``)
PAA_FEED_VERSION = 2


def reads_paa_feed(config) -> bool:
    """Whether a model config takes the PAA feed as an input and has the PAA state the plant's loop reads
    (the models ``PaaLoop`` feeds; one that predicts the feed has no input for it)."""
    return "PAA" in config.states and "Fpaa" in config.actions


class PaaLoop:
    """IndPenSim's PAA loop on a world model's predicted PAA: batched torch, differentiable.

    The plant's loop (``pendata.sim.control``) is a velocity-form PI on the PAA
    it measures, from 10 h on: the feed over [t, t + dt] is the last feed plus
    ``kp * ((e_t - e_{t-dt}) + e_t * dt / ti)``, e = setpoint - PAA, held in
    [0, 150] L/h; before 10 h the commanded feed acts. At IndPenSim's 12 min
    interval this is the plant's loop step for step; at a coarser model
    interval the PI samples once per interval (an approximation of its five
    or more updates).

    ``for_model(config, history, dt_h)`` starts it from a history's last two
    points (their PAA, and the feed applied between them); None when the
    model has no PAA state or PAA feed input.
    """

    def __init__(self, dt_h: float, paa_prev: torch.Tensor, feed_prev: torch.Tensor,
                 setpoint: float = PAA_SETPOINT) -> None:
        self.dt_h, self.setpoint = float(dt_h), float(setpoint)
        self.e_prev = self.setpoint - paa_prev
        self.feed = feed_prev

    @classmethod
    def for_model(cls, config, history: History, dt_h: float) -> PaaLoop | None:
        if not reads_paa_feed(config):
            return None
        i, j = list(config.states).index("PAA"), list(config.actions).index("Fpaa")
        loop = cls(dt_h, history.states[..., -2, i], history.actions[..., -2, j])
        loop.state_index, loop.action_index = i, j
        return loop

    def __call__(self, t_h: torch.Tensor, paa: torch.Tensor, commanded: torch.Tensor) -> torch.Tensor:
        """The feed acting over the interval from t_h (B) given the PAA then (B) and the commanded feed (B)."""
        e = self.setpoint - paa
        pi = (self.feed + PAA_KP * ((e - self.e_prev) + e * (self.dt_h / PAA_TI_H))).clamp(0.0, PAA_FEED_MAX)
        feed = torch.where(torch.as_tensor(t_h) >= PAA_LOOP_START_H - 1e-6, pi, commanded)
        self.e_prev, self.feed = e, feed
        return feed

    def actions(self, t_h: torch.Tensor, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Model-order actions (B, A) with the PAA feed the loop applies, from the model-order states (B, S)."""
        j = self.action_index
        feed = self(t_h, states[..., self.state_index], actions[..., j])
        return torch.cat([actions[..., :j], feed[..., None], actions[..., j + 1:]], dim=-1)


class SurrogateEnv:
    """Many batches stepped by a world model; with ``paa_control`` (the plant's default) the PAA loop
    sets the PAA feed from 10 h on, as the engine's loop does, whatever u's PAA feed says."""

    def __init__(self, model: WorldModel, dt_minutes: float | None = None, paa_control: bool = True) -> None:
        self.model = model.eval()
        self.paa_control = bool(paa_control)
        self.dt_h = (dt_minutes / 60.0) if dt_minutes else model.config.train_dt_h
        self.n_hist = window_points(model.config.history_hours, self.dt_h)
        self.n_steps = batch_steps(self.dt_h)
        self.k = 0

    def reset(self, seeds) -> np.ndarray:
        """True histories of the first hours; return the current states (batches x S)."""
        cfg = self.model.config
        eng = Engine(self.dt_h * 60.0)
        rows0 = eng.reset(seeds)
        tab = Recipe().table(eng.dt_h, eng.n_steps)
        k = self.n_hist - 1
        rec = [rows0] + [eng.step(np.tile(tab[j], (len(eng.seeds), 1))) for j in range(k)]
        rec = np.stack(rec, axis=1)                       # (B, n_hist, RECORD)
        states = rec[:, :, [RECORD.index(c) for c in cfg.states]]
        states[:, 0] = np.where(np.isnan(states[:, 0]), states[:, 1], states[:, 0])
        u = rec[:, :, [RECORD.index(c) for c in cfg.actions]]
        actions = np.concatenate([u[:, 1:], u[:, -1:]], axis=1)
        t = np.tile(np.arange(self.n_hist) * self.dt_h, (len(eng.seeds), 1))
        self.roll = self.model.start(History(torch.tensor(states, dtype=torch.float32),
                                             torch.tensor(actions, dtype=torch.float32),
                                             torch.tensor(t, dtype=torch.float32)))
        self.k = k
        self.recipe = tab
        self.loop = PaaLoop.for_model(cfg, self.history, self.dt_h) if self.paa_control else None
        return states[:, -1]

    @property
    def history(self) -> History:
        """The window the model reads next (physical units; its last action slot is the last step's)."""
        return self.roll.history

    @torch.no_grad()
    def step(self, u) -> tuple[np.ndarray, np.ndarray]:
        """Advance every batch one interval under u (batches x 7); return (states, yield_kg).

        ``applied`` holds the inputs that acted (u, with the PAA loop's feed)."""
        if self.k >= self.n_steps:
            raise ModelError("the batch is over: reset() first")
        cfg = self.model.config
        u = torch.as_tensor(np.asarray(u, dtype=np.float32))
        if u.shape != (self.history.states.shape[0], len(cfg.actions)):
            raise ModelError(f"actions have shape {tuple(u.shape)}, expected "
                             f"{(self.history.states.shape[0], len(cfg.actions))}")
        h = self.history
        if self.loop is not None:
            u = self.loop.actions(h.t[:, -1], h.states[:, -1], u)
        nxt, self.roll = self.model.step(self.roll, u, torch.full((u.shape[0],), self.dt_h))
        iv, ip = cfg.states.index("V"), cfg.states.index("P")
        reward = step_yield_kg(h.states[:, -1, iv], h.states[:, -1, ip], nxt[:, iv], nxt[:, ip],
                               u[:, cfg.actions.index("discharge")], self.dt_h)
        self.k += 1
        self.applied = u.numpy()
        return nxt.numpy(), reward.numpy()
