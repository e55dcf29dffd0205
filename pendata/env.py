"""The plant as a gymnasium environment (one batch) and a vector environment (many).

Actions are the six manipulated inputs Fs, Foil, Fg, pressure, discharge, Fw.
By default an action is a deviation in [-1, 1] mapped to +-10 % of the recipe
value at that time (the safety rule of the published PenSimPy benchmark);
``action_mode="absolute"`` takes physical values within SMPL's bounds. The
PAA feed follows the recipe under IndPenSim's PAA loop, as in PenSimPy's
defaults, so the recipe policy reproduces ``pendata simulate`` exactly.

Observations (``obs``): ``online`` is what a plant measures online (time, pH,
T, DO2, V, Wt, off-gas O2 and CO2, OUR, CER and the flows); ``estimated``
adds a UKF's estimates and standard deviations of X, P, S, PAA, NH3,
viscosity and the dissolved CO2 from those measurements and the plant's
delayed assays;
``oracle`` adds the simulator's state. Reward: penicillin gained in the step
(kg). One episode is one batch; reset by seed is reproducible. A NaN or
out-of-bounds action is clipped and counted in ``info["constraint_violations"]``
(NaN holds the recipe; +-inf, like any value beyond the bounds, is clipped to
the bound); an action that is not a numeric array of the action space's shape
is a ``ValueError``, a step after the batch's end (or before ``reset``)
gymnasium's ``ResetNeeded``, a seed outside 0 .. ``MAX_SEED`` a ``ValueError``.

What agents and planners may read (both environments, ``PlantView``):
``obs_names``, ``num_batches``, ``dt_h``, ``n_steps``, ``k`` (steps taken),
``t_h``, ``recipe`` (the recipe's inputs per step, ``INPUTS`` order),
``rows`` (the plant's last recorded rows, ``ROW_NAMES`` order), ``seeds``,
``violations``, ``done`` and ``clone_plant`` (an engine holding copies of one
batch's current plant: a perfect model, for the reference MPC). The mapping of
actions onto the plant's inputs is ``deviation_inputs`` (numpy or torch, one
definition).
"""
from __future__ import annotations

import numpy as np

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.error import ResetNeeded
    from gymnasium.vector import AutoresetMode, VectorEnv
except ImportError as exc:  # pragma: no cover
    # AutoresetMode came with gymnasium 1.1 (d3rlpy 2.8.1, for one, pins 1.0.0)
    raise ImportError("pendata.env needs gymnasium>=1.1 (pip install 'gymnasium>=1.1'): " + str(exc)) from exc

from .sim import control as ctl
from .sim.disturbances import MAX_SEED, NOMINAL_BASE
from .sim.engine import RECORD, Engine
from .sim.recipes import Recipe

#: the agent's actions: the first six of the plant's manipulated inputs, in order
ENV_ACTIONS = ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw")
#: the plant's manipulated inputs (physical units), what ``deviation_inputs`` returns and ``recipe`` holds
INPUTS = ctl.MANIPULATED
assert INPUTS[:len(ENV_ACTIONS)] == ENV_ACTIONS
#: the plant's recorded row (``rows``), channel by channel
ROW_NAMES = RECORD
#: SMPL PenSimEnv's absolute bounds, in our order
ABS_LOW = np.array([7.0, 21.0, 29.0, 0.5, 0.0, 0.0])
ABS_HIGH = np.array([151.0, 36.0, 76.0, 1.2, 4100.0, 510.0])
DEVIATION = 0.10

ONLINE = ("t_h", "pH", "T", "DO2", "V", "Wt", "O2", "CO2outgas", "OUR", "CER",
          "Fs", "Foil", "Fg", "pressure", "discharge", "Fw", "Fpaa", "Fa", "Fb", "Fc", "Fh")
HIDDEN = ("S", "X", "P", "PAA", "NH3", "viscosity", "a0", "a1", "a3", "a4", "CO2_d", "culture_age", "mu_p", "mu_x")
_EST_CHANNELS = ("X", "P", "S", "PAA", "NH3", "viscosity", "CO2_d")   # pendata.estimation.OUTPUTS, in its order
ESTIMATED = tuple(f"{c}_{k}" for c in _EST_CHANNELS for k in ("hat", "std"))
#: column of each estimate in the filter's output: all estimates, then all standard deviations
_EST_COL = {f"{c}_{k}": j * len(_EST_CHANNELS) + i for i, c in enumerate(_EST_CHANNELS)
            for j, k in enumerate(("hat", "std"))}
OBS_SETS = {"online": ONLINE, "estimated": ONLINE + ESTIMATED, "oracle": ONLINE + HIDDEN}
_YIELD, _FAILED = RECORD.index("yield_kg"), RECORD.index("failed")
# what the filter reads of a recorded row (pendata.estimation.Estimator.add_row's arguments)
_F_ONLINE = [RECORD.index(c) for c in ("DO2", "O2", "CO2outgas")]
_F_MEASURED = [RECORD.index(c) for c in ("V", "pH", "T", "Wt")]
_F_APPLIED = [RECORD.index(c) for c in ctl.APPLIED]
_F_ASSAYED = ("X", "P", "PAA", "NH3", "viscosity")
_V = RECORD.index("V")


def _assay_schedule(n_rows: int, dt_h: float) -> dict[int, int]:
    """Row at which each assay is reported -> row it was sampled at (IndPenSim's schedule, as `pendata simulate`)."""
    from .sim.assays import assay_rows

    report, sample = assay_rows(np.arange(n_rows) * dt_h)
    return dict(zip(report.tolist(), sample.tolist()))


def _assay(row: np.ndarray, sample: int, dt_h: float) -> tuple[float, dict]:
    return sample * dt_h, {c: float(row[RECORD.index(c)]) for c in _F_ASSAYED}


def filter_rows(rows: np.ndarray, dt_h: float, at) -> list[tuple[np.ndarray, np.ndarray]]:
    """The environment's UKF run over one batch's recorded rows (rows x ``RECORD``, t = 0 first) as the
    environment runs it online (the same measurements, the assays as they are reported); the filter's
    ``Estimator.plant_state()`` (model state, base parameters) at each row in ``at``. A batch that failed
    keeps its last estimate."""
    from .estimation import Estimator

    at = [int(k) for k in at]
    if not at or min(at) < 0 or max(at) >= rows.shape[0]:
        raise ValueError(f"rows to estimate at must lie in [0, {rows.shape[0] - 1}] (got {at})")
    due = _assay_schedule(rows.shape[0], dt_h)
    e = Estimator("ukf")
    e.begin(0.0, rows[0, _F_ONLINE], rows[0, _F_MEASURED])
    out = {0: e.plant_state()}
    for k in range(1, max(at) + 1):
        if np.isfinite(rows[k, _V]):
            sample = due.get(k)
            e.add_row(k * dt_h, rows[k, _F_APPLIED], rows[k, _F_ONLINE], rows[k, _F_MEASURED],
                      [] if sample is None else [_assay(rows[sample], sample, dt_h)])
        if k in at:
            out[k] = e.plant_state()
    return [out[k] for k in at]


def check_seed(seed) -> int:
    """A batch seed as an int, or a ValueError naming the range (PenSimPy's seeding scheme's)."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seed {seed!r} is out of range: batch seeds are integers in 0 .. {MAX_SEED}")
    return int(seed)


def check_action(action, shape: tuple[int, ...]) -> np.ndarray:
    """An action as a float64 array of ``shape``, or one ValueError saying what is wrong with it."""
    try:
        a = np.asarray(action)
    except (ValueError, TypeError) as exc:          # ragged nesting
        raise ValueError(f"action must be a numeric array of shape {shape} ({' '.join(str(exc).split())})") from None
    if a.dtype.kind not in "iuf":
        raise ValueError(f"action must be a numeric array of shape {shape} (got {type(action).__name__} "
                         f"of dtype {a.dtype})")
    if a.shape != shape:
        raise ValueError(f"action must be a numeric array of shape {shape} (got shape {a.shape})")
    return np.array(a, dtype=np.float64)


def deviation_inputs(base, action):
    """The plant's inputs (..., 7) under deviation actions (..., 6) from the recipe's inputs ``base`` (..., 7).

    Each action in [-1, 1] moves its input by up to ``DEVIATION`` (10 %) of the
    recipe's value; the PAA feed keeps the recipe's. The one definition of the
    encoding: numpy arrays or torch tensors (differentiable in the action);
    clipping to [-1, 1] is the caller's.
    """
    n = len(ENV_ACTIONS)
    scaled = base[..., :n] * (1.0 + DEVIATION * action)
    rest = base[..., n:]
    if isinstance(scaled, np.ndarray):
        return np.concatenate([scaled, np.broadcast_to(rest, scaled.shape[:-1] + rest.shape[-1:])], axis=-1)
    import torch

    rest = torch.as_tensor(rest, dtype=scaled.dtype)
    return torch.cat([scaled, rest.expand(scaled.shape[:-1] + rest.shape[-1:])], dim=-1)


def deviation_of_inputs(base: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The deviation actions (..., 6) that ``deviation_inputs`` maps onto the inputs ``u`` (..., >= 6).

    The inverse of ``deviation_inputs`` from the recipe's inputs ``base``
    (numpy, float64, unclipped: a logged input beyond +-10 % gives |a| > 1).
    Where the recipe's value is 0 no action can move the input, and the action is 0.
    """
    n = len(ENV_ACTIONS)
    b = np.asarray(base, dtype=np.float64)[..., :n]
    x = np.asarray(u, dtype=np.float64)[..., :n]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (x / b - 1.0) / DEVIATION
    return np.where(b != 0.0, a, 0.0)


class _Batches:
    """The shared mechanism: many batches, actions mapped to inputs, observations assembled."""

    def __init__(self, n: int, obs: str, action_mode: str, dt_minutes: float) -> None:
        if obs not in OBS_SETS:
            raise ValueError(f"unknown observation set {obs!r} (choose {', '.join(OBS_SETS)})")
        if action_mode not in ("deviation", "absolute"):
            raise ValueError(f"unknown action mode {action_mode!r} (choose deviation or absolute)")
        self.n, self.obs_names, self.action_mode = n, OBS_SETS[obs], action_mode
        self.engine = Engine(dt_minutes)
        self.recipe = Recipe().table(self.engine.dt_h, self.engine.n_steps)
        self.estimators = None
        if action_mode == "deviation":
            self._lo, self._hi = np.full(len(ENV_ACTIONS), -1.0), np.full(len(ENV_ACTIONS), 1.0)
        else:
            self._lo, self._hi = ABS_LOW, ABS_HIGH
        # where each observation comes from: the time, a recorded channel or the estimator's output
        names = self.obs_names
        self._obs_t = [i for i, c in enumerate(names) if c == "t_h"]
        self._obs_rec = [i for i, c in enumerate(names) if c in RECORD]
        self._rec_cols = [RECORD.index(names[i]) for i in self._obs_rec]
        self._obs_est = [i for i, c in enumerate(names) if c in _EST_COL]
        self._est_cols = [_EST_COL[names[i]] for i in self._obs_est]
        assert len(self._obs_t) + len(self._obs_rec) + len(self._obs_est) == len(names)

    def reset(self, seeds) -> np.ndarray:
        seeds = [check_seed(s) for s in seeds]
        rows = self.engine.reset(seeds)
        self.violations = np.zeros(self.n, dtype=np.int64)
        self.last_rows = rows
        self._report = _assay_schedule(self.engine.n_steps + 1, self.engine.dt_h)
        self._rows_seen = [rows]
        if "X_hat" in self.obs_names:
            from .estimation import OUTPUTS, Estimator

            assert OUTPUTS == _EST_CHANNELS, "the estimator's outputs changed: update pendata.env"
            self.estimators = [Estimator("ukf") for _ in range(self.n)]
            self.est = np.array([np.concatenate(e.begin(0.0, rows[i, _F_ONLINE], rows[i, _F_MEASURED]))
                                 for i, e in enumerate(self.estimators)])
        return self._obs(rows)

    def inputs(self, action: np.ndarray) -> np.ndarray:
        """Manipulated inputs (n x 7) of actions (n x 6); clipping counts as a violation."""
        a = check_action(action, (self.n, len(ENV_ACTIONS)))
        bad = np.isnan(a)                         # no direction: the recipe's value; +-inf is clipped below
        a[bad] = 0.0
        clipped = np.minimum(np.maximum(a, self._lo), self._hi)
        self.violations += (bad | (clipped != a)).any(axis=1)
        base = self.recipe[self.engine.k]
        if self.action_mode == "deviation":
            return deviation_inputs(base, clipped)
        u = np.repeat(base[None], self.n, axis=0)
        u[:, :len(ENV_ACTIONS)] = clipped
        return u

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "violations"):
            raise ResetNeeded("cannot step the plant before reset(): call reset() first")
        if self.done:
            raise ResetNeeded(f"the batch ended at {self.engine.n_steps * self.engine.dt_h:g} h: call reset() "
                              "to start another")
        rows = self.engine.step(self.inputs(action))
        self.last_rows = rows
        self._rows_seen.append(rows)
        if self.estimators is not None:
            for i, e in enumerate(self.estimators):
                if np.isfinite(rows[i, _V]):
                    r = rows[i]
                    self.est[i] = np.concatenate(e.add_row(self.engine.k * self.engine.dt_h, r[_F_APPLIED],
                                                           r[_F_ONLINE], r[_F_MEASURED], self._assays(i)))
        reward = rows[:, _YIELD].copy()
        reward[np.isnan(reward)] = 0.0            # a failed batch gains nothing
        return self._obs(rows), reward

    # -- observations
    def _obs(self, rows: np.ndarray) -> np.ndarray:
        """Observations (n x len(obs_names)), float32; NaN (a failed batch, no input yet) reads 0."""
        obs = np.empty((self.n, len(self.obs_names)), dtype=np.float32)
        obs[:, self._obs_t] = self.engine.k * self.engine.dt_h
        obs[:, self._obs_rec] = rows[:, self._rec_cols]
        if self._obs_est:
            obs[:, self._obs_est] = self.est[:, self._est_cols]
        obs[np.isnan(obs)] = 0.0
        return obs

    def _assays(self, i: int) -> list:
        """The plant's assays reported at this row: IndPenSim's schedule, as in `pendata simulate`."""
        sample = self._report.get(self.engine.k)
        return [] if sample is None else [_assay(self._rows_seen[sample][i], sample, self.engine.dt_h)]

    @property
    def done(self) -> bool:
        return self.engine.k >= self.engine.n_steps


class PlantView:
    """What agents and planners read of an environment (both envs); nothing else of its state is public."""

    _b: _Batches

    @property
    def obs_names(self) -> tuple[str, ...]:
        """The observation's channels, in order."""
        return self._b.obs_names

    @property
    def num_batches(self) -> int:
        return self._b.n

    @property
    def dt_h(self) -> float:
        """The control interval (h)."""
        return self._b.engine.dt_h

    @property
    def n_steps(self) -> int:
        """Steps in a batch."""
        return self._b.engine.n_steps

    @property
    def k(self) -> int:
        """Steps taken in the current batch."""
        return self._b.engine.k

    @property
    def t_h(self) -> float:
        return self._b.engine.k * self._b.engine.dt_h

    @property
    def recipe(self) -> np.ndarray:
        """The recipe's inputs (n_steps x 7, ``INPUTS`` order); row k is held over (t_k, t_k+1]."""
        return self._b.recipe

    @property
    def rows(self) -> np.ndarray:
        """The plant's last recorded rows (batches x ``ROW_NAMES``): the truth, for evaluation and planners."""
        return self._b.last_rows

    @property
    def seeds(self) -> np.ndarray:
        """The current batches' seeds."""
        return self._b.engine.seeds

    @property
    def violations(self) -> np.ndarray:
        """Steps with a clipped (NaN or out-of-range) action, per batch, this batch."""
        return self._b.violations

    @property
    def done(self) -> bool:
        """The batch has run its last step."""
        return self._b.done

    def clone_plant(self, copies: int, batch: int = 0) -> Engine:
        """An engine of ``copies`` copies of one batch's current plant (exact state and disturbances)."""
        return self._b.engine.clone(copies, batch=batch)

    def filter_state(self, batch: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The environment's UKF estimate of one batch now (observation set ``estimated``): IndPenSim's model
        state and the engine's base parameters (``Estimator.plant_state``)."""
        if self._b.estimators is None:
            raise ValueError("the estimated plant needs the environment's filter: make it with obs='estimated'")
        return self._b.estimators[batch].plant_state()

    def estimated_plant(self, copies: int, batch: int = 0, parameters: bool = True) -> Engine:
        """An engine of ``copies`` copies of one batch's plant as its measurements know it: the state and the
        four seeded parameters the environment's UKF estimates (``Estimator.plant_state``; observation set
        ``estimated``; without ``parameters``, every parameter at the population's mean), the other parameters
        nominal, no disturbances; the plant's own controllers as they are."""
        y, base = self.filter_state(batch)
        sim = self._b.engine.clone(copies, batch=batch)
        sim.make_estimated(y, base if parameters else NOMINAL_BASE)
        return sim


def _spaces(obs: str, action_mode: str):
    n_obs = len(OBS_SETS[obs])
    obs_space = spaces.Box(-1e7, 1e7, shape=(n_obs,), dtype=np.float32)
    if action_mode == "deviation":
        act_space = spaces.Box(-1.0, 1.0, shape=(len(ENV_ACTIONS),), dtype=np.float32)
    else:
        act_space = spaces.Box(ABS_LOW.astype(np.float32), ABS_HIGH.astype(np.float32), dtype=np.float32)
    return obs_space, act_space


class PenSimEnv(PlantView, gym.Env):
    """One IndPenSim batch per episode."""

    metadata = {"render_modes": []}

    def __init__(self, obs: str = "online", action_mode: str = "deviation", dt_minutes: float = 12.0) -> None:
        self._b = _Batches(1, obs, action_mode, dt_minutes)
        self.observation_space, self.action_space = _spaces(obs, action_mode)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            check_seed(seed)
        super().reset(seed=seed)
        batch_seed = seed if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        obs = self._b.reset([batch_seed])
        return obs[0], {"seed": batch_seed, "t_h": 0.0}

    def step(self, action):
        if hasattr(self._b, "violations") and not self._b.done:
            action = check_action(action, (len(ENV_ACTIONS),))[None]
        obs, reward = self._b.step(action)
        terminated = self._b.done
        failed = bool(self._b.last_rows[0, _FAILED] > 0.5)
        info = {"constraint_violations": int(self._b.violations[0]), "t_h": self._b.engine.k * self._b.engine.dt_h,
                "failed": failed, "plant_steps": self._b.engine.k}
        return obs[0], float(reward[0]), bool(terminated or failed), False, info


class PenSimVectorEnv(PlantView, VectorEnv):
    """Many batches stepped together by the batched engine (one kernel call per step)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, obs: str = "online", action_mode: str = "deviation",
                 dt_minutes: float = 12.0) -> None:
        self.num_envs = num_envs
        self._b = _Batches(num_envs, obs, action_mode, dt_minutes)
        self.single_observation_space, self.single_action_space = _spaces(obs, action_mode)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._needs_reset = False

    def reset(self, *, seed=None, options=None):
        if seed is None:
            rng = np.random.default_rng()
            seeds = rng.integers(0, 2**31 - 1, self.num_envs)
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            seeds = [check_seed(seed) + i for i in range(self.num_envs)]
        else:
            try:
                seeds = [check_seed(s) for s in seed]
            except TypeError:                  # not a list: a bool, a float, ...
                check_seed(seed)
                raise
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset got {len(seeds)} seeds for {self.num_envs} batches")
        self._seeds = np.asarray(seeds)
        self._needs_reset = False
        return self._b.reset(seeds), {"seed": self._seeds.copy()}

    def step(self, actions):
        if self._needs_reset:     # NEXT_STEP autoreset: every batch ends at the same step
            obs, info = self.reset(seed=[int(s) + self.num_envs for s in self._seeds])
            zeros = np.zeros(self.num_envs, dtype=bool)
            return obs, np.zeros(self.num_envs), zeros, zeros, info
        obs, reward = self._b.step(actions)
        failed = self._b.last_rows[:, _FAILED] > 0.5
        terminated = np.full(self.num_envs, self._b.done) | failed
        self._needs_reset = bool(self._b.done)
        info = {"constraint_violations": self._b.violations.copy(), "failed": failed}
        return obs, reward, terminated, np.zeros(self.num_envs, dtype=bool), info


gym.register(id="pendata/PenSim-v0", entry_point="pendata.env:PenSimEnv", max_episode_steps=None)
