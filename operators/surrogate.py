"""A world model as a batched environment, with the simulator engine's reset/step interface.

``reset(seeds)`` runs the real plant (pendata's simulator, default recipe)
for the model's first ``history_hours`` to give each batch a true history;
``step(u)`` then advances every batch with the world model under the
manipulated inputs u (batches x 7) and returns the predicted state rows and
the penicillin gained in the step (kg, IndPenSim's bookkeeping). An agent can
warm up here before it meets the plant.
"""
from __future__ import annotations

import numpy as np
import torch

from pendata import Engine, Recipe
from pendata.schema import batch_steps, window_points
from pendata.sim.engine import RECORD

from .base import History, ModelError, WorldModel


def step_yield_kg(v0, p0, v1, p1, discharge, dt_h: float):
    """Penicillin gained over a step (kg): IndPenSim's bookkeeping, V [L], P [g/L], discharge [L/h] over the step."""
    return (v1 * p1 - v0 * p0 + discharge * p1 * dt_h) / 1000.0


class SurrogateEnv:
    """Many batches stepped by a world model."""

    def __init__(self, model: WorldModel, dt_minutes: float | None = None) -> None:
        self.model = model.eval()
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
        self.history = History(torch.tensor(states, dtype=torch.float32), torch.tensor(actions, dtype=torch.float32),
                               torch.tensor(t, dtype=torch.float32))
        self.k = k
        self.recipe = tab
        return states[:, -1]

    @torch.no_grad()
    def step(self, u) -> tuple[np.ndarray, np.ndarray]:
        """Advance every batch one interval under u (batches x 7); return (states, yield_kg)."""
        if self.k >= self.n_steps:
            raise ModelError("the batch is over: reset() first")
        cfg = self.model.config
        u = torch.as_tensor(np.asarray(u, dtype=np.float32))
        if u.shape != (self.history.states.shape[0], len(cfg.actions)):
            raise ModelError(f"actions have shape {tuple(u.shape)}, expected "
                             f"{(self.history.states.shape[0], len(cfg.actions))}")
        h = self.history
        actions = torch.cat([h.actions[:, :-1], u[:, None]], dim=1)
        dt = torch.full((u.shape[0],), self.dt_h)
        nxt = self.model(History(h.states, actions, h.t), dt)
        iv, ip = cfg.states.index("V"), cfg.states.index("P")
        reward = step_yield_kg(h.states[:, -1, iv], h.states[:, -1, ip], nxt[:, iv], nxt[:, ip],
                               u[:, cfg.actions.index("discharge")], self.dt_h)
        self.history = History(torch.cat([h.states[:, 1:], nxt[:, None]], 1),
                               torch.cat([actions[:, 1:], u[:, None]], 1),
                               torch.cat([h.t[:, 1:], h.t[:, -1:] + self.dt_h], 1))
        self.k += 1
        return nxt.numpy(), reward.numpy()
