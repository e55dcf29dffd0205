"""Baseline policies: the recipe, and a perfect-model MPC.

The MPC is the paper's "gold standard" reference with a perfect model: every
``every_h`` hours it re-optimises the sugar feed (optionally more inputs) as a
deviation in [-1, 1] (+-10 % of the recipe) per block of ``block_h`` hours for
the rest of the batch, by the cross-entropy method over clones of the plant
itself (the simulator's exact current state and disturbances), maximising the
batch's final yield. The recipe (zero deviation) and the current plan are
always candidates, so with the perfect model the MPC is never worse than the
recipe; what it gains costs simulated batches, counted in ``model_steps``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pendata.env import ACTIONS, DEVIATION
from pendata.sim import control as ctl
from pendata.sim.engine import RECORD


class RecipePolicy:
    """Zero deviation from the recipe."""

    name = "recipe"

    def reset(self, env) -> None:
        pass

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        return np.zeros((obs.shape[0], len(ACTIONS)), dtype=np.float32)


@dataclass
class MPCConfig:
    """Perfect-model MPC settings."""

    inputs: tuple[str, ...] = ("Fs",)
    block_h: float = 20.0
    every_h: float = 20.0
    population: int = 24
    iterations: int = 3
    elite: int = 6
    sigma0: float = 0.6
    seed: int = 0


class MPCPolicy:
    """Receding-horizon CEM over clones of the plant (needs the environment's engine: a perfect model)."""

    name = "mpc"

    def __init__(self, config: MPCConfig | None = None) -> None:
        self.cfg = config or MPCConfig()
        unknown = [i for i in self.cfg.inputs if i not in ACTIONS]
        if unknown:
            raise ValueError(f"MPC inputs {unknown} are not actions ({', '.join(ACTIONS)})")
        self.cols = [ACTIONS.index(i) for i in self.cfg.inputs]

    def reset(self, env) -> None:
        b = env._b
        self.n_blocks = int(np.ceil(230.0 / self.cfg.block_h))
        self.plan = np.zeros((b.n, self.n_blocks, len(self.cols)))
        self.next_plan_h = 0.0
        self.model_steps = 0
        self.replans = 0

    def _block(self, t_h: float) -> int:
        return min(self.n_blocks - 1, int(t_h // self.cfg.block_h))

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        b = env._b
        t = b.engine.k * b.engine.dt_h
        if t >= self.next_plan_h - 1e-9:
            for i in range(b.n):
                self._optimise(b, i, t)
            self.next_plan_h = t + self.cfg.every_h
            self.replans += 1
        a = np.zeros((b.n, len(ACTIONS)), dtype=np.float32)
        a[:, self.cols] = self.plan[:, self._block(t)]
        return a

    def _inputs(self, b, plans: np.ndarray) -> np.ndarray:
        """Input tables (candidates x remaining steps x 7) of candidate plans (candidates x blocks x inputs)."""
        k0 = b.engine.k
        steps = np.arange(k0, b.engine.n_steps)
        t_start = steps * b.engine.dt_h               # the step from t_start to t_start + dt
        blocks = np.minimum(self.n_blocks - 1, (t_start // self.cfg.block_h).astype(int))
        base = b.recipe[k0:]
        u = np.repeat(base[None], plans.shape[0], axis=0)
        man = [ctl.MANIPULATED.index(ACTIONS[c]) for c in self.cols]
        for j, col in enumerate(man):
            u[:, :, col] = base[None, :, col] * (1.0 + DEVIATION * plans[:, blocks, j])
        return u

    def _evaluate(self, b, i: int, plans: np.ndarray) -> np.ndarray:
        sim = b.engine.clone(plans.shape[0], batch=i)
        rec = sim.run(self._inputs(b, plans))
        self.model_steps += rec.shape[0] * rec.shape[1]
        y = np.nansum(rec[:, :, RECORD.index("yield_kg")], axis=1)
        return np.where(np.isnan(rec[:, -1, RECORD.index("V")]), -np.inf, y)

    def _optimise(self, b, i: int, t: float) -> None:
        cfg = self.cfg
        first = self._block(t)
        rng = np.random.default_rng([cfg.seed, int(b.engine.seeds[i]), self.replans])
        free = self.n_blocks - first
        mu = self.plan[i, first:].copy()
        sigma = np.full_like(mu, cfg.sigma0)
        best_plan, best_y = None, -np.inf
        for it in range(cfg.iterations):
            samples = np.clip(mu + sigma * rng.standard_normal((cfg.population, free, len(self.cols))), -1, 1)
            cand = np.concatenate([mu[None], np.zeros((1, free, len(self.cols))), samples])
            full = np.repeat(self.plan[i][None], cand.shape[0], axis=0)
            full[:, first:] = cand
            y = self._evaluate(b, i, full)
            j = int(np.argmax(y))
            if y[j] > best_y:
                best_y, best_plan = y[j], full[j].copy()
            elite = cand[np.argsort(y)[-cfg.elite:]]
            mu = elite.mean(axis=0)
            sigma = np.maximum(elite.std(axis=0), 0.05)
        self.plan[i] = best_plan
