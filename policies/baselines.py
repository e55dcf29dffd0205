"""Baseline policies: the recipe, a perfect-model MPC, and an MPC over a learned world model.

Both MPCs are receding-horizon shooting controllers with one planner: every
``every_h`` hours the cross-entropy method re-optimises the sugar feed
(optionally more inputs) as a deviation in [-1, 1] (+-10 % of the recipe) per
block of ``block_h`` hours for the rest of the batch, maximising the batch's
final yield. The recipe (zero deviation) and the current plan are always
candidates. They differ only in the model a candidate is scored by:

- ``MPCPolicy`` (the paper's "gold standard" reference) simulates clones of the
  plant itself: the simulator's exact current state and disturbances, so it is
  never worse than the recipe; ``knowledge="floor"`` or ``"nominal"`` makes the
  clones forget the batch's future disturbances or everything the seed fixed,
  the bounds of what a model could plan with;
- ``LearnedMPCPolicy`` reads nothing but the observations: it keeps the history
  of the world model's state channels (true values under ``obs="oracle"``,
  UKF estimates of the unmeasured ones under ``obs="estimated"``) and scores
  candidates by world-model rollouts to the end of the batch under the plan
  (the PAA feed set, as on the plant, by its loop run on the model's PAA:
  ``operators.surrogate.PaaLoop``). What
  either gains costs model batch-steps, counted in ``model_steps``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pendata.env import DEVIATION, ENV_ACTIONS, INPUTS, deviation_inputs
from pendata.schema import window_points
from pendata.sim.engine import RECORD

from .base import BasePolicy


class RecipePolicy(BasePolicy):
    """Zero deviation from the recipe."""

    name = "recipe"

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        return np.zeros((obs.shape[0], len(ENV_ACTIONS)), dtype=np.float32)


class ConstantPolicy(BasePolicy):
    """A fixed deviation of some inputs for the whole batch (e.g. the sugar feed at +10 %): a sanity reference."""

    def __init__(self, deviations: dict[str, float]) -> None:
        unknown = [i for i in deviations if i not in ENV_ACTIONS]
        if unknown:
            raise ValueError(f"inputs {unknown} are not actions ({', '.join(ENV_ACTIONS)})")
        self.a = np.zeros(len(ENV_ACTIONS), dtype=np.float32)
        for k, v in deviations.items():
            self.a[ENV_ACTIONS.index(k)] = v
        self.name = ",".join(f"{k}{v * DEVIATION * 100:+.0f}%" for k, v in deviations.items())

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        return np.tile(self.a, (obs.shape[0], 1))


@dataclass
class MPCConfig:
    """MPC settings (shared by the perfect-model and the learned-model MPC)."""

    inputs: tuple[str, ...] = ("Fs",)
    block_h: float = 20.0
    every_h: float = 20.0
    population: int = 24
    iterations: int = 3
    elite: int = 6
    sigma0: float = 0.6
    seed: int = 0


def plan_stride(minutes: float, plant_minutes: float = 12.0) -> int:
    """Plant intervals per model step of a learned-model MPC planning every ``minutes``; ValueError otherwise."""
    stride = round(minutes / plant_minutes) if math.isfinite(minutes) and minutes > 0 else 0
    if stride < 1 or abs(stride * plant_minutes - minutes) > 1e-9:
        raise ValueError(f"{minutes:g} min: not a multiple of the plant's {plant_minutes:g}-min interval")
    return stride


def plan_inputs(recipe: np.ndarray, k0: int, dt_h: float, plans: np.ndarray, cols: list[int],
                block_h: float) -> np.ndarray:
    """Input tables (candidates x steps k0.. x 7) of plans (candidates x blocks x inputs), deviations of the recipe."""
    steps = np.arange(k0, recipe.shape[0])
    blocks = np.minimum(plans.shape[1] - 1, ((steps * dt_h) // block_h).astype(int))  # block of each step's start
    a = np.zeros((plans.shape[0], steps.size, len(ENV_ACTIONS)))
    a[:, :, cols] = plans[:, blocks]
    return deviation_inputs(recipe[k0:][None], a)


class _ShootingMPC(BasePolicy):
    """The shared planner: vectorised CEM over the batches, each batch with its own seeded stream."""

    name = "mpc"

    def __init__(self, config: MPCConfig | None = None) -> None:
        self.cfg = config or MPCConfig()
        unknown = [i for i in self.cfg.inputs if i not in ENV_ACTIONS]
        if unknown:
            raise ValueError(f"MPC inputs {unknown} are not actions ({', '.join(ENV_ACTIONS)})")
        self.cols = [ENV_ACTIONS.index(i) for i in self.cfg.inputs]

    def reset(self, env) -> None:
        self.dt_h, self.n_steps, self.recipe = env.dt_h, env.n_steps, env.recipe
        self.n_blocks = int(np.ceil(self.n_steps * self.dt_h / self.cfg.block_h))
        self.plan = np.zeros((env.num_batches, self.n_blocks, len(self.cols)))
        self.next_plan_h = self.first_plan_h()
        self.model_steps = 0
        self.replans = 0

    def first_plan_h(self) -> float:
        return 0.0

    def _block(self, t_h: float) -> int:
        return min(self.n_blocks - 1, int(t_h // self.cfg.block_h))

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        k = int(round(float(obs[0, env.obs_names.index("t_h")]) / self.dt_h))
        self.observe(obs, env, k)
        t = k * self.dt_h
        if t >= self.next_plan_h - 1e-9:
            self._optimise(env, k)
            self.next_plan_h = t + self.cfg.every_h
            self.replans += 1
        a = np.zeros((obs.shape[0], len(ENV_ACTIONS)), dtype=np.float32)
        a[:, self.cols] = self.plan[:, self._block(t)]
        return a

    def observe(self, obs: np.ndarray, env, k: int) -> None:
        pass

    def evaluate(self, env, k: int, plans: np.ndarray) -> np.ndarray:
        """Predicted final yields (batches x candidates) of whole-batch plans (batches x candidates x blocks x inputs)."""
        raise NotImplementedError

    def _optimise(self, env, k: int) -> None:
        cfg, n, m = self.cfg, self.plan.shape[0], len(self.cols)
        first = self._block(k * self.dt_h)
        free = self.n_blocks - first
        seeds = env.seeds
        rngs = [np.random.default_rng([cfg.seed, int(s), self.replans]) for s in seeds]
        mu = self.plan[:, first:].copy()
        sigma = np.full_like(mu, cfg.sigma0)
        best_plan, best_y = self.plan.copy(), np.full(n, -np.inf)
        rows = np.arange(n)
        for _ in range(cfg.iterations):
            noise = np.stack([r.standard_normal((cfg.population, free, m)) for r in rngs])
            samples = np.clip(mu[:, None] + sigma[:, None] * noise, -1, 1)
            cand = np.concatenate([mu[:, None], np.zeros((n, 1, free, m)), samples], axis=1)
            full = np.repeat(self.plan[:, None], cand.shape[1], axis=1)
            full[:, :, first:] = cand
            y = self.evaluate(env, k, full)
            j = np.argmax(y, axis=1)
            better = y[rows, j] > best_y
            best_y[better] = y[rows, j][better]
            best_plan[better] = full[rows, j][better]
            order = np.argsort(y, axis=1)[:, -cfg.elite:]
            elite = np.take_along_axis(cand, order[:, :, None, None], axis=1)
            mu = elite.mean(axis=1)
            sigma = np.maximum(elite.std(axis=1), 0.05)
        self.plan = best_plan


#: what a mechanistic MPC knows of the batch (``MPCPolicy(knowledge=...)``)
KNOWLEDGE = ("perfect", "floor", "nominal", "estimated", "estimated-state")
_STREAM_FUTURES = 0x4655  # "FU"


class MPCPolicy(_ShootingMPC):
    """Receding-horizon CEM over clones of the plant (needs the environment's engine).

    ``knowledge`` is what the clones know of the batch, from its exact current state on:

    - ``"perfect"``: everything, the batch's future disturbances included (the paper's gold standard; no
      model that reads the batch's past can know its future disturbances);
    - ``"floor"``: the batch's own parameters and its disturbances so far; a candidate's yield is its
      mean over ``draws`` fresh futures of IndPenSim's disturbance process (the same futures for every
      candidate of a re-plan). The most a model of the past can know: the bound on planning with one;
    - ``"nominal"``: IndPenSim's equations at the population's mean parameters and without disturbances
      (a right-structure model that does not know the batch), still from the exact current state;
    - ``"estimated"``: what the plant's measurements tell: the state and the four seeded parameters
      (mu_p, mu_x,max, kLa, PAA_c) as the environment's UKF estimates them now, the other parameters
      nominal, no disturbances (``PlantView.estimated_plant``; needs ``obs="estimated"``). The only level
      that reads no hidden state: an IndPenSim-structured model with a state and parameter estimator, as
      industrial NMPC is built;
    - ``"estimated-state"``: the UKF's state, every parameter at the population's mean (the filter's
      parameters are the current ones, disturbances included; held for the rest of the batch they forecast
      worse than the mean on the development seeds).
    """

    def __init__(self, config: MPCConfig | None = None, knowledge: str = "perfect", draws: int = 4,
                 start_h: float = 0.0) -> None:
        super().__init__(config)
        if knowledge not in KNOWLEDGE:
            raise ValueError(f"unknown MPC knowledge {knowledge!r} (choose {', '.join(KNOWLEDGE)})")
        if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
            raise ValueError(f"draws must be a positive integer (got {draws!r})")
        if not (isinstance(start_h, (int, float)) and 0.0 <= start_h < 230.0):
            raise ValueError(f"start_h must be hours in [0, 230) (got {start_h!r})")
        self.knowledge, self.draws, self.start_h = knowledge, draws if knowledge == "floor" else 1, float(start_h)
        self.name = ("mpc" if knowledge == "perfect" else f"mpc-{knowledge}") + (
            f"-from-{start_h:g}h" if start_h else "")
        if knowledge.startswith("estimated"):
            self.obs = "estimated"              # it plans on the environment's filter

    def first_plan_h(self) -> float:
        """The recipe until ``start_h`` (a learned MPC's first plan waits for its history window)."""
        return self.start_h

    def reset(self, env) -> None:
        if self.knowledge.startswith("estimated") and "X_hat" not in env.obs_names:
            raise ValueError("the estimated-knowledge MPC reads the environment's filter: make it with "
                             "obs='estimated'")
        super().reset(env)

    def _clone(self, env, copies: int, i: int, k: int):
        """``copies`` candidates x ``self.draws`` futures of batch i's plant, as this MPC knows it."""
        from pendata.sim.disturbances import redraw_disturbances

        if self.knowledge.startswith("estimated"):
            return env.estimated_plant(copies, batch=i, parameters=self.knowledge == "estimated")
        sim = env.clone_plant(copies * self.draws, batch=i)
        if self.knowledge == "floor":
            rng = np.random.default_rng([self.cfg.seed, int(env.seeds[i]), k, _STREAM_FUTURES])
            futures = redraw_disturbances(np.repeat(sim.DIST[:1], self.draws, axis=0), k - 1, rng)
            sim.DIST[:] = np.tile(futures, (copies, 1, 1))            # candidate-major, draws inner
        elif self.knowledge == "nominal":
            sim.make_nominal()
        return sim

    def evaluate(self, env, k: int, plans: np.ndarray) -> np.ndarray:
        y = np.empty(plans.shape[:2])
        c, d = plans.shape[1], self.draws
        for i in range(plans.shape[0]):
            sim = self._clone(env, c, i, k)
            u = plan_inputs(self.recipe, k, self.dt_h, plans[i], self.cols, self.cfg.block_h)
            rec = sim.run(np.repeat(u, d, axis=0))
            self.model_steps += rec.shape[0] * rec.shape[1]
            yi = np.nansum(rec[:, :, RECORD.index("yield_kg")], axis=1).reshape(c, d)
            failed = np.isnan(rec[:, -1, RECORD.index("V")]).reshape(c, d).any(axis=1)
            y[i] = np.where(failed, -np.inf, yi.mean(axis=1))
        return y


class LearnedMPCPolicy(_ShootingMPC):
    """Receding-horizon CEM over open-loop rollouts of a world model, from the observations alone.

    The world model's unmeasured state channels come from the observations:
    the true values under ``obs="oracle"``, the UKF's estimates (``X_hat``,
    ...) under ``obs="estimated"``. Planning starts once a full history window
    has been observed; before that the policy follows the recipe.
    """

    def __init__(self, model, config: MPCConfig | None = None, name: str | None = None, stride: int = 1,
                 chunk: int = 512) -> None:
        super().__init__(config)
        if not (isinstance(stride, int) and stride >= 1):
            raise ValueError(f"the planning stride must be a whole number of plant intervals (got {stride!r})")
        step_h = stride * 12.0 / 60.0      # at the environment's 12-min interval
        if step_h > model.config.history_hours:
            raise ValueError(f"a model step of {step_h * 60:g} min is longer than the world model's "
                             f"{model.config.history_hours:g}-h history window")
        self.model = model.eval()
        self.name = name or "mpc-learned"
        self.stride = stride           # the model steps over this many plant intervals (an FNO reads any rate)
        self.chunk = chunk

    def first_plan_h(self) -> float:
        return ((self.n_hist - 1) * self.stride + 1) * self.dt_h    # the first window after the initial row

    def check_observations(self, obs_names) -> None:
        """Raise ValueError unless these observations hold every state channel and input of the world model."""
        self._columns(list(obs_names))

    def _columns(self, obs_names) -> tuple[list[int], list[int]]:
        missing = [a for a in self.model.config.actions if a not in obs_names]
        if missing:
            raise ValueError(f"the world model's inputs {missing} are not observed")
        idx = []
        for c in self.model.config.states:
            if c in obs_names:
                idx.append(obs_names.index(c))
            elif f"{c}_hat" in obs_names:
                idx.append(obs_names.index(f"{c}_hat"))
            else:
                raise ValueError(f"the world model needs {c!r}, which the observations do not hold: "
                                 "use obs 'estimated' or 'oracle'")
        return idx, [obs_names.index(a) for a in self.model.config.actions]

    def reset(self, env) -> None:
        self.n_hist = window_points(self.model.config.history_hours, env.dt_h * self.stride)
        super().reset(env)
        names = list(env.obs_names)
        self._state_idx, self._act_idx = self._columns(names)
        self._u_idx = [INPUTS.index(a) for a in self.model.config.actions]
        self.states, self.actions = [], []     # per observed row: states, and the inputs over the step before it

    def observe(self, obs: np.ndarray, env, k: int) -> None:
        self.states.append(obs[:, self._state_idx].astype(np.float64))
        self.actions.append(obs[:, self._act_idx].astype(np.float64))

    def _history(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """States at every stride-th row up to k, the mean inputs between them, their times."""
        s, h = self.stride, self.n_hist
        rows = np.arange(k - (h - 1) * s, k + 1, s)
        acts = np.stack(self.actions[rows[0] + 1:k + 1], axis=1)                # inputs over (rows[0], t_k]
        past = acts.reshape(acts.shape[0], h - 1, s, acts.shape[-1]).mean(axis=2)
        return np.stack([self.states[r] for r in rows], axis=1), past, rows * self.dt_h

    def _coarse(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plant-interval inputs (..., T, A) as stride means (..., ceil(T/s), A) and the intervals (h)."""
        s, T = self.stride, u.shape[-2]
        n = -(-T // s)
        pad = np.full(u.shape[:-2] + (n * s - T, u.shape[-1]), np.nan)
        fut = np.nanmean(np.concatenate([u, pad], axis=-2).reshape(u.shape[:-2] + (n, s, u.shape[-1])), axis=-2)
        dts = np.full(n, s * self.dt_h)
        dts[-1] = (T - (n - 1) * s) * self.dt_h
        return fut, dts

    def evaluate(self, env, k: int, plans: np.ndarray) -> np.ndarray:
        import torch

        from operators.base import History
        from operators.surrogate import PaaLoop, step_yield_kg

        cfg = self.model.config
        n, c = plans.shape[:2]
        states, past, t_hist = self._history(k)
        u = np.stack([plan_inputs(self.recipe, k, self.dt_h, plans[i], self.cols, self.cfg.block_h)
                      for i in range(n)])[..., self._u_idx]                     # (n, c, T, A)
        fut, dts = self._coarse(u.reshape(n * c, u.shape[2], -1))
        hs = np.repeat(states, c, axis=0)
        ha = np.concatenate([np.repeat(past, c, axis=0), fut[:, :1]], axis=1)    # the last slot: the first input
        t = np.repeat(t_hist[None], n * c, axis=0)
        iv, ip, idis = cfg.states.index("V"), cfg.states.index("P"), cfg.actions.index("discharge")
        dt = torch.tensor(dts, dtype=torch.float32)
        gain = np.empty(n * c)
        with torch.no_grad():
            for s in range(0, n * c, self.chunk):
                sl = slice(s, s + self.chunk)
                f = torch.tensor(fut[sl], dtype=torch.float32)
                hist = History(torch.tensor(hs[sl], dtype=torch.float32), torch.tensor(ha[sl], dtype=torch.float32),
                               torch.tensor(t[sl], dtype=torch.float32))
                loop = PaaLoop.for_model(cfg, hist, self.stride * self.dt_h)   # the plant's loop sets the PAA feed
                pred = self.model.rollout(hist, f, dt.expand(f.shape[0], -1), loop and loop.actions)
                prev = torch.cat([hist.states[:, -1:], pred[:, :-1]], dim=1)
                r = step_yield_kg(prev[..., iv], prev[..., ip], pred[..., iv], pred[..., ip], f[..., idis], dt)
                ok = torch.isfinite(pred).all(dim=2).all(dim=1)
                gain[sl] = torch.where(ok, r.sum(dim=1), torch.tensor(-float("inf"))).numpy()
        self.model_steps += n * c * fut.shape[1]
        return gain.reshape(n, c)
