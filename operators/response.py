"""How a world model responds to every manipulated input, and its action gradient, against the plant's.

Open-loop accuracy under logged inputs does not say whether a model moves the
way the plant moves when a planner or an agent changes an input; this module
measures that directly.

**Response.** Held-out batches (``held_out_plans``: recipe and operator
batches of seeds the models never saw) run on the simulator under their own
inputs, and again with one input (Fs, Foil, Fg, pressure, discharge or Fw)
scaled by a factor (0.9, 1.1) from a switch time on (8, 50, 120 h), within
the input's bounds, the plant's loops reacting as they do. A model reads the
plant's true history window up to the switch and rolls out under each
run's commanded inputs (on the ``env`` plant the PAA feed set by the plant's
loop run on the model's own PAA, ``operators.surrogate.PaaLoop``, as every
imagined batch does); its yield change over a horizon after the
switch (10 h, 50 h, the end of the batch; IndPenSim's bookkeeping on V, P and
the discharge, ``operators.surrogate.step_yield_kg``) is compared with the
plant's. Per (input, factor, switch, horizon): the plant's mean change, the
model's, sign agreement over batches, the ratio predicted/true (median and
quartiles) and, for an ensemble, the spread of the members' mean changes.

**Gradient.** What a hybrid agent's model-based actor loss uses:
d(sum_{k<H} r_k)/d a over an H-step rollout from the plant's state at a
switch time, a the deviation actions of ``pendata.env.deviation_inputs``
(zero: the batch's own inputs). The model's by autograd through its
rollout; the plant's by central finite differences on engine clones of the
same state (``pendata.sim.Engine.clone``). Compared as cosine similarity and
magnitude ratio per batch, with the plant's own finite-difference
reproducibility (step eps against 2 eps) beside it.

**Step gains** (``step_gains``). The jump an input's step gives the next
state: at every point of a dataset where one input steps and no other does,
the least-squares slope of a state's relative one-step change on the input's
relative step, in the data and in the model's one-step prediction from the
data's own window (a 10 % cut in aeration raises the off-gas CO2 by about 8 %
within one 12-min step).

``PlantModel`` is the simulator itself in the place of a model: the same
scoring code must give it sign agreement 100 % and ratio 1 (tested).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from pendata.env import ENV_ACTIONS, deviation_inputs
from pendata.schema import window_points
from pendata.sim import control as ctl
from pendata.sim import model as mdl
from pendata.sim.engine import RECORD, Engine, Settings
from pendata.sim.recipes import BOUNDS
from pendata.strategies import Plan, plan_batches

from .base import History, ModelError, WorldModel
from .data import Trajectories, windows
from .surrogate import PaaLoop, step_yield_kg

#: the manipulated inputs an agent moves, the factors, switch times (h) and horizons (h; None: the batch's end)
INPUTS = ENV_ACTIONS
FACTORS = (0.9, 1.1)
SWITCH_H = (8.0, 50.0, 120.0)
HORIZONS_H = (10.0, 50.0, None)
PLANTS = ("dataset", "env")
_Y, _V, _P, _DIS = (RECORD.index(c) for c in ("yield_kg", "V", "P", "discharge"))
_U = [RECORD.index(c) for c in ctl.MANIPULATED]


@dataclass(frozen=True)
class ResponseConfig:
    """What the response measure runs; round-trips through JSON (``asdict``)."""

    inputs: tuple = INPUTS
    factors: tuple = FACTORS
    switch_h: tuple = SWITCH_H
    horizons_h: tuple = HORIZONS_H
    #: ``env``: the control environment's plant (IndPenSim's PAA loop on, as ``pendata/PenSim-v0``), where
    #: agents and planners act; ``dataset``: each batch under its strategy's own settings (recipe and operator
    #: batches without the PAA loop, as ``pendata generate`` makes them by default)
    plant: str = "env"
    dt_minutes: float = 12.0
    #: a batch whose plant change is smaller than this (kg) counts in neither sign agreement nor ratio
    min_change_kg: float = 1.0
    #: a plant effect below this (kg, mean over batches) is "near zero": the model should predict within it
    near_zero_kg: float = 25.0

    def __post_init__(self) -> None:
        bad = [c for c in self.inputs if c not in ctl.MANIPULATED]
        if bad:
            raise ModelError(f"unknown input(s) {', '.join(bad)} (choose {', '.join(ctl.MANIPULATED)})")
        if self.plant not in PLANTS:
            raise ModelError(f"unknown plant {self.plant!r} (choose {', '.join(PLANTS)})")
        if any(not (isinstance(f, (int, float)) and math.isfinite(f) and f > 0) for f in self.factors):
            raise ModelError(f"factors must be positive numbers (got {self.factors!r})")
        if any(not (0 < s < 230) for s in self.switch_h):
            raise ModelError(f"switch times must lie inside the batch (got {self.switch_h!r})")
        if any(h is not None and not h > 0 for h in self.horizons_h):
            raise ModelError(f"horizons must be positive hours or None (got {self.horizons_h!r})")

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def held_out_plans(seeds, strategies=("recipe", "operator"), dataset_seed: int = 0) -> list[Plan]:
    """Each seed as a batch of each strategy (``pendata.strategies``), in strategy-major order."""
    seeds = [int(s) for s in seeds]
    plans = []
    for strat in strategies:
        if strat not in ("recipe", "operator"):
            raise ModelError(f"held-out batches are recipe or operator batches (got {strat!r})")
        plans += plan_batches(seeds, [strat] * len(seeds), dataset_seed)
    return plans


def _settings(plans: list[Plan], plant: str, repeat: int = 1) -> Settings:
    paa = np.array([p.paa_control for p in plans]) if plant == "dataset" else np.ones(len(plans), dtype=bool)
    return Settings(fault=np.repeat([p.fault for p in plans], repeat), paa_control=np.repeat(paa, repeat))


@dataclass
class Runs:
    """The plant's runs: every batch under its own inputs, and every moved case."""

    plans: list
    cfg: ResponseConfig
    dt_h: float
    base_tables: np.ndarray     # (B, n_steps, 7) commanded inputs
    base_rows: np.ndarray       # (B, n_steps + 1, RECORD) the base runs, t = 0 row first
    cases: list                 # (input, factor, switch_h) per moved case
    case_yields: np.ndarray     # (C, B, n_steps) the plant's penicillin gained per step, per moved case

    def switch_step(self, s: float) -> int:
        return int(round(s / self.dt_h))

    def table(self, c: int) -> np.ndarray:
        """Commanded inputs (B, n_steps, 7) of moved case c."""
        name, f, s = self.cases[c]
        return moved_table(self.base_tables, name, f, self.switch_step(s))


def moved_table(tables: np.ndarray, name: str, factor: float, k0: int, until: int | None = None) -> np.ndarray:
    """Inputs (..., n_steps, 7) with one input scaled by ``factor`` on every step from k0 on (to step ``until``,
    exclusive; None: the end), within its bounds."""
    j = ctl.MANIPULATED.index(name)
    out = tables.copy()
    out[..., k0:until, j] = np.clip(out[..., k0:until, j] * factor, *BOUNDS[name])
    return out


def _simulate(plans, tables: np.ndarray, plant: str, dt_minutes: float) -> np.ndarray:
    """Rows (B, n_steps + 1, RECORD) of plans under tables (B, n_steps, 7)."""
    eng = Engine(dt_minutes)
    rows0 = eng.reset([p.seed for p in plans], _settings(plans, plant))
    return np.concatenate([rows0[:, None], eng.run(tables)], axis=1)


def plant_runs(plans: list[Plan], cfg: ResponseConfig = ResponseConfig()) -> Runs:
    """Simulate the base runs and every (input, factor, switch) case of ``cfg`` for ``plans``."""
    eng = Engine(cfg.dt_minutes)
    tables = np.stack([p.inputs(eng.dt_h, eng.n_steps) for p in plans])
    base = _simulate(plans, tables, cfg.plant, cfg.dt_minutes)
    cases = [(c, float(f), float(s)) for s in cfg.switch_h for c in cfg.inputs for f in cfg.factors]
    runs = Runs(plans, cfg, eng.dt_h, tables, base, cases, np.empty((len(cases), len(plans), eng.n_steps)))
    for i in range(len(cases)):
        runs.case_yields[i] = _simulate(plans, runs.table(i), cfg.plant, cfg.dt_minutes)[:, 1:, _Y]
    return runs


def _window(rows: np.ndarray, k0: int, n_hist: int, states, actions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The plant's history window ending at row k0: states, applied inputs after each point, times."""
    sel = np.arange(k0 - n_hist + 1, k0 + 1)
    if sel[0] < 0:
        raise ModelError(f"a switch at row {k0} comes before the model's {n_hist}-point history window ends")
    s = rows[:, sel][:, :, [RECORD.index(c) for c in states]].copy()
    first = np.isnan(s[:, 0])        # the loops' flows have not acted at t = 0: take the first step's
    s[:, 0][first] = rows[:, 1][:, [RECORD.index(c) for c in states]][first]
    nxt = np.minimum(sel + 1, rows.shape[1] - 1)
    a = rows[:, nxt][:, :, [RECORD.index(c) for c in actions]]
    return s, a, np.broadcast_to(sel.astype(np.float64), s.shape[:2])


class PlantModel:
    """The simulator in the place of a model: re-simulates every case (the response measure's identity check)."""

    name = "plant"

    def __init__(self, runs: Runs) -> None:
        self.runs = runs

    def gains(self, tables: np.ndarray, k0: int, steps: int) -> np.ndarray:
        """Per-step penicillin gains (1, M, B, steps) after row k0 under tables (M, B, n_steps, 7), re-simulated."""
        r = self.runs
        m, b = tables.shape[:2]
        rows = _simulate(r.plans * m, tables.reshape((m * b,) + tables.shape[2:]), r.cfg.plant, r.cfg.dt_minutes)
        seg = rows[:, k0:k0 + steps + 1]
        g = step_yield_kg(seg[:, :-1, _V], seg[:, :-1, _P], seg[:, 1:, _V], seg[:, 1:, _P], seg[:, 1:, _DIS], r.dt_h)
        return g.reshape(1, m, b, steps)


#: what ``MechanisticModel`` knows of a batch
MECHANISTIC = ("nominal", "floor", "estimated")
_STREAM_FUTURES = 0x4655  # "FU"


class MechanisticModel:
    """IndPenSim's own equations in the place of a model, from the plant's exact state at the switch, knowing
    less of the batch than the plant: ``"nominal"``, the population's mean parameters and no disturbances (a
    right-structure model that does not know the batch); ``"floor"``, the batch's own parameters and its
    disturbances up to the switch, the gains averaged over ``draws`` fresh futures of the disturbance process
    (the most a model of the batch's past can know). The bounds of the response measure: where even these
    miss a cell, the acceptance asks more than a model of the batch's past can know. ``"estimated"`` reads no
    hidden state: the state and four seeded parameters as the control environment's UKF estimates them from
    the plant's measurements up to the switch (``pendata.env.filter_rows``), the rest nominal, no
    disturbances: a right-structure model identified in context, as an industrial NMPC would have it."""

    def __init__(self, runs: Runs, knowledge: str = "nominal", draws: int = 4, seed: int = 0) -> None:
        if knowledge not in MECHANISTIC:
            raise ModelError(f"unknown knowledge {knowledge!r} (choose {', '.join(MECHANISTIC)})")
        self.runs, self.knowledge, self.seed = runs, knowledge, seed
        self.draws = draws if knowledge == "floor" else 1
        self.name = f"equations ({knowledge})"
        self._estimates: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def estimates(self, k0: int) -> tuple[np.ndarray, np.ndarray]:
        """The filter's model states (B, N_STATES) and base parameters (B, 5) at row k0 (one filter pass per
        batch gives every switch of the config at once)."""
        from pendata.env import filter_rows

        if k0 not in self._estimates:
            at = sorted({self.runs.switch_step(s) for s in self.runs.cfg.switch_h} | {k0})
            est = [filter_rows(rows, self.runs.dt_h, at) for rows in self.runs.base_rows]
            for j, k in enumerate(at):
                self._estimates[k] = (np.stack([e[j][0] for e in est]), np.stack([e[j][1] for e in est]))
        return self._estimates[k0]

    def gains(self, tables: np.ndarray, k0: int, steps: int) -> np.ndarray:
        """Per-step gains (1, M, B, steps) after row k0 under tables (M, B, n_steps, 7)."""
        from pendata.sim.disturbances import redraw_disturbances

        r, d = self.runs, self.draws
        m, b = tables.shape[:2]
        flat = np.repeat(tables.reshape((m * b,) + tables.shape[2:]), d, axis=0)     # (case, batch, draw)
        eng = Engine(r.cfg.dt_minutes)
        plans = r.plans * m
        last = eng.reset(np.repeat([p.seed for p in plans], d), _settings(plans, r.cfg.plant, repeat=d))
        for k in range(k0):                                      # the plant itself up to the switch
            last = eng.step(flat[:, k])
        if self.knowledge == "nominal":
            eng.make_nominal()
        elif self.knowledge == "estimated":                      # d = 1: case-major, as tables
            y, base = self.estimates(k0)
            eng.make_estimated(np.tile(y, (m, 1)), np.tile(base, (m, 1)))
            last = last.copy()
            last[:, _P] = eng.Y[:, mdl.P]                        # the yield's bookkeeping starts from the estimate
        else:                                                    # the same futures for every case of a batch
            rng = np.random.default_rng([self.seed, k0, _STREAM_FUTURES])
            fut = redraw_disturbances(eng.DIST.reshape(m, b, d, *eng.DIST.shape[1:])[0], k0 - 1, rng)
            eng.DIST[:] = np.tile(fut, (m, 1, 1, 1)).reshape(eng.DIST.shape)
        rec = eng.run(flat[:, k0:])[:, :steps]
        seg = np.concatenate([last[:, None], rec], axis=1)
        g = step_yield_kg(seg[:, :-1, _V], seg[:, :-1, _P], seg[:, 1:, _V], seg[:, 1:, _P], seg[:, 1:, _DIS], r.dt_h)
        with np.errstate(all="ignore"):                          # a batch whose every draw failed stays NaN
            return np.nanmean(g.reshape(m, b, d, steps), axis=2)[None]


class ModelResponder:
    """A world model (or an ensemble: every member) rolled out from the plant's window under commanded inputs."""

    def __init__(self, model: WorldModel, runs: Runs, chunk: int = 256) -> None:
        self.model, self.runs, self.chunk = model.eval(), runs, chunk
        self.name = getattr(model, "family", "model")
        cfg = model.config
        self.n_hist = window_points(cfg.history_hours, runs.dt_h)
        self._a = [ctl.MANIPULATED.index(c) for c in cfg.actions]
        self._iv, self._ip = cfg.states.index("V"), cfg.states.index("P")

    @torch.no_grad()
    def gains(self, tables: np.ndarray, k0: int, steps: int) -> np.ndarray:
        """Per-step predicted gains (K, M, B, steps) after row k0 under tables (M, B, n_steps, 7); K = 1 for one model."""
        r, cfg = self.runs, self.model.config
        m, b = tables.shape[:2]
        s, a, t = _window(r.base_rows, k0, self.n_hist, cfg.states, cfg.actions)
        s, a, t = (np.tile(x, (m,) + (1,) * (x.ndim - 1)) for x in (s, a, t))      # case-major, as tables
        flat = tables.reshape((m * b,) + tables.shape[2:])
        fut = flat[:, k0:k0 + steps][:, :, self._a]
        dis = flat[:, k0:k0 + steps, ctl.MANIPULATED.index("discharge")]
        members = getattr(self.model, "member_rollouts", None)
        out = []
        for i in range(0, m * b, self.chunk):
            sl = slice(i, i + self.chunk)
            h = History(torch.tensor(s[sl], dtype=torch.float32), torch.tensor(a[sl], dtype=torch.float32),
                        torch.tensor(t[sl] * r.dt_h, dtype=torch.float32))
            f = torch.tensor(fut[sl], dtype=torch.float32)
            dts = torch.full(f.shape[:2], r.dt_h)
            loop = PaaLoop.for_model(cfg, h, r.dt_h) if r.cfg.plant == "env" else None  # the env plant's PAA loop
            fb = loop and loop.actions
            pred = (members(h, f, dts, fb) if members else self.model.rollout(h, f, dts, fb)[None]).double()
            prev = torch.cat([h.states[None, :, -1:].double().expand(pred.shape[0], -1, -1, -1), pred[:, :, :-1]],
                             dim=2)
            g = step_yield_kg(prev[..., self._iv], prev[..., self._ip], pred[..., self._iv], pred[..., self._ip],
                              torch.from_numpy(dis[sl]), r.dt_h)
            out.append(g.numpy())
        g = np.concatenate(out, axis=1)
        return g.reshape(g.shape[0], m, b, steps)


def _horizon_steps(runs: Runs, k0: int, hours) -> int:
    n_left = runs.base_tables.shape[1] - k0
    return n_left if hours is None else min(n_left, int(round(hours / runs.dt_h)))


def predicted_changes(responder, runs: Runs) -> dict:
    """Per case, horizon and batch the true and predicted yield changes: {"true": (C, H, B), "pred": (K, C, H, B)}."""
    cfg = runs.cfg
    nh = len(cfg.horizons_h)
    true = np.empty((len(runs.cases), nh, len(runs.plans)))
    pred = None
    for s in cfg.switch_h:
        k0 = runs.switch_step(s)
        steps = [_horizon_steps(runs, k0, h) for h in cfg.horizons_h]
        T = max(steps)
        idx = [c for c, (_, _, cs) in enumerate(runs.cases) if cs == s]
        g = responder.gains(np.stack([runs.base_tables] + [runs.table(c) for c in idx]), k0, T)   # (K, 1 + n, B, T)
        d = np.cumsum(g[:, 1:] - g[:, :1], axis=3)
        dy = np.cumsum(runs.case_yields[idx, :, k0:k0 + T] - runs.base_rows[None, :, 1 + k0:1 + k0 + T, _Y], axis=2)
        if pred is None:
            pred = np.empty((g.shape[0], len(runs.cases), nh, len(runs.plans)))
        for i, n in enumerate(steps):
            pred[:, idx, i] = d[:, :, :, n - 1]
            true[idx, i] = dy[:, :, n - 1]
    return {"true": true, "pred": pred}


def summarise(true: np.ndarray, pred: np.ndarray, cfg: ResponseConfig) -> dict:
    """One cell's figures from true (B,) and predicted (K, B) changes (kg); the model's is the members' mean."""
    mean_pred = pred.mean(axis=0)
    keep = np.isfinite(true) & np.isfinite(mean_pred)
    t, p = true[keep], mean_pred[keep]
    big = np.abs(t) >= cfg.min_change_kg
    ratio = p[big] / t[big]
    q = np.percentile(ratio, [25, 50, 75]) if ratio.size else [np.nan] * 3
    member_means = pred[:, keep].mean(axis=1)
    plant_mean = float(t.mean()) if t.size else float("nan")
    model_mean = float(p.mean()) if p.size else float("nan")
    near_zero = abs(plant_mean) < cfg.near_zero_kg
    rec = {"batches": int(keep.sum()), "plant_mean_kg": plant_mean, "model_mean_kg": model_mean,
           "plant_batches_nonzero": int(big.sum()),
           "sign_agreement": float(np.mean(np.sign(p[big]) == np.sign(t[big]))) if big.any() else float("nan"),
           "ratio_median": float(q[1]), "ratio_q25": float(q[0]), "ratio_q75": float(q[2]),
           "member_spread_kg": float(member_means.std(ddof=1)) if pred.shape[0] > 1 else 0.0,
           "members": pred.shape[0], "near_zero": bool(near_zero),
           "model_within_near_zero": float(np.mean(np.abs(p) <= cfg.near_zero_kg)) if p.size else float("nan")}
    if near_zero:
        rec["pass"] = bool(abs(model_mean) <= cfg.near_zero_kg)
    else:
        ok_mean = abs(model_mean - plant_mean) <= 0.25 * abs(plant_mean)
        ok_spread = rec["member_spread_kg"] <= 0.25 * abs(model_mean) if pred.shape[0] > 1 else True
        rec["pass"] = bool(rec["sign_agreement"] >= 0.9 and ok_mean and ok_spread)
    return rec


def response(responder, runs: Runs) -> dict:
    """The response record: per (input, factor, switch, horizon) cell, ``summarise``'s figures and the raw changes."""
    ch = predicted_changes(responder, runs)
    cfg = runs.cfg
    cells = []
    for c, (name, f, s) in enumerate(runs.cases):
        for i, h in enumerate(cfg.horizons_h):
            rec = {"input": name, "factor": f, "switch_h": s, "horizon_h": h,
                   **summarise(ch["true"][c, i], ch["pred"][:, c, i], cfg)}
            rec["true_kg"] = ch["true"][c, i].tolist()
            rec["pred_kg"] = ch["pred"][:, c, i].mean(axis=0).tolist()
            if ch["pred"].shape[0] > 1:
                rec["member_pred_kg"] = ch["pred"][:, c, i].tolist()
            cells.append(rec)
    return {"model": responder.name, "config": cfg.to_dict(), "seeds": [p.seed for p in runs.plans],
            "strategies": [p.strategy for p in runs.plans], "cells": cells}


def input_response(model: WorldModel, seeds, cfg: ResponseConfig = ResponseConfig(),
                   strategies=("recipe", "operator"), runs: Runs | None = None) -> dict:
    """The response of ``model`` to every input of ``cfg`` on held-out batches of ``seeds`` (both strategies)."""
    runs = runs or plant_runs(held_out_plans(seeds, strategies), cfg)
    return response(ModelResponder(model, runs), runs)


# ------------------------------------------------------------------------------------------ the gradient
def cosine(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 else float("nan")


def plant_gradients(plans: list[Plan], switch_h, steps: int, eps: float = 0.1, plant: str = "env",
                    dt_minutes: float = 12.0, knowledge: str | None = None, draws: int = 4, seed: int = 0,
                    autograd: bool = False) -> dict:
    """Central finite differences d(sum of the next ``steps`` gains)/d a (B, steps, 6) on engine clones.

    ``knowledge`` None: the plant's own (clones of its exact state). Else IndPenSim's equations knowing less
    of the batch, as ``MechanisticModel``: ``"nominal"`` (mean parameters, no disturbances), ``"estimated"``
    (the state and parameters as the env's UKF estimates them from the rows up to the switch) or ``"floor"``
    (the batch's own parameters, its disturbances to the switch, the gradient averaged over ``draws`` fresh
    futures, the same future for the + and - clone of a pair). ``autograd``: the gradient instead by autograd
    through ``operators.mechanistic.TorchPlant`` from the same state (nominal or estimated; no disturbance).
    Also returns the plant's base rows up to the last switch (the models' windows) and the base tables.
    """
    from pendata.env import filter_rows
    from pendata.sim.disturbances import redraw_disturbances

    from .mechanistic import TorchPlant

    if knowledge is not None and knowledge not in MECHANISTIC:
        raise ModelError(f"unknown knowledge {knowledge!r} (choose {', '.join(MECHANISTIC)})")
    if autograd and knowledge not in ("nominal", "estimated"):
        raise ModelError("autograd gradients are of the equations without disturbances: nominal or estimated")
    d = draws if knowledge == "floor" else 1
    eng = Engine(dt_minutes)
    tables = np.stack([p.inputs(eng.dt_h, eng.n_steps) for p in plans])
    rows = [eng.reset([p.seed for p in plans], _settings(plans, plant))]
    n_act = len(ENV_ACTIONS)
    out = {}
    for s in sorted(switch_h):
        k0 = int(round(s / eng.dt_h))
        while eng.k < k0:
            rows.append(eng.step(tables[:, eng.k]))
        k_end = min(k0 + steps, eng.n_steps)
        grads = np.empty((len(plans), k_end - k0, n_act))
        plants = []
        for b in range(len(plans)):
            base = tables[b, k0:k_end]
            n = (k_end - k0) * n_act
            a = np.zeros((2 * n, k_end - k0, n_act))
            idx = np.arange(n)
            a[idx, idx // n_act, idx % n_act] = eps
            a[n + idx, idx // n_act, idx % n_act] = -eps
            a = np.tile(a, (d, 1, 1))                            # (draw, +/-, element)
            clone = eng.clone(1 if autograd else 2 * n * d, batch=b)
            if knowledge == "nominal":
                clone.make_nominal()
            elif knowledge == "estimated":
                ((y, pb),) = filter_rows(np.stack(rows, axis=1)[b], eng.dt_h, [k0])
                clone.make_estimated(y, pb)
            elif knowledge == "floor":
                rng = np.random.default_rng([seed, k0, b, _STREAM_FUTURES])
                fut = redraw_disturbances(clone.DIST[::2 * n], k0 - 1, rng)
                clone.DIST[:] = np.repeat(fut, 2 * n, axis=0)
            if autograd:
                plants.append(TorchPlant.from_engine(clone))
                continue
            total = np.zeros(2 * n * d)
            for j in range(k_end - k0):
                total += clone.step(deviation_inputs(base[j], a[:, j]))[:, _Y]
            total = total.reshape(d, 2, n)
            with np.errstate(all="ignore"):                     # a draw that failed is left out
                fd = np.nanmean((total[:, 0] - total[:, 1]) / (2 * eps), axis=0)
            grads[b] = fd.reshape(k_end - k0, n_act)
        if autograd:                                             # every batch in one differentiable rollout
            tp = TorchPlant.cat(plants)
            act = torch.zeros(len(plans), k_end - k0, n_act, dtype=torch.float64, requires_grad=True)
            u = deviation_inputs(torch.tensor(tables[:, k0:k_end]), act)
            total = sum(tp.step(u[:, j]).sum() for j in range(k_end - k0))
            grads = torch.autograd.grad(total, act)[0].numpy()
        out[s] = grads
    return {"grads": out, "rows": np.stack(rows, axis=1), "tables": tables, "dt_h": eng.dt_h, "plant": plant}


def model_gradients(model: WorldModel, plant: dict, switch_h: float, steps: int) -> np.ndarray:
    """d(sum of the next ``steps`` predicted gains)/d a (B, steps, 6) by autograd through ``model.rollout``."""
    cfg, dt_h = model.config, plant["dt_h"]
    k0 = int(round(switch_h / dt_h))
    k_end = min(k0 + steps, plant["tables"].shape[1])
    n_hist = window_points(cfg.history_hours, dt_h)
    s, a, t = _window(plant["rows"], k0, n_hist, cfg.states, cfg.actions)
    h = History(torch.tensor(s, dtype=torch.float32), torch.tensor(a, dtype=torch.float32),
                torch.tensor(t * dt_h, dtype=torch.float32))
    tab = plant["tables"][:, k0:k_end].copy()
    loop = PaaLoop.for_model(cfg, h, dt_h) if plant.get("plant") == "env" else None    # as in the response measure
    base = torch.tensor(tab, dtype=torch.float32)
    act = torch.zeros(base.shape[:2] + (len(ENV_ACTIONS),), requires_grad=True)
    u = deviation_inputs(base, act)[..., [ctl.MANIPULATED.index(c) for c in cfg.actions]]
    dts = torch.full(u.shape[:2], dt_h)
    pred = model.rollout(h, u, dts, loop and loop.actions)
    iv, ip = cfg.states.index("V"), cfg.states.index("P")
    prev = torch.cat([h.states[:, -1:], pred[:, :-1]], dim=1)
    r = step_yield_kg(prev[..., iv], prev[..., ip], pred[..., iv], pred[..., ip],
                      u[..., cfg.actions.index("discharge")], dt_h)
    (g,) = torch.autograd.grad(r.sum(), act)
    return g.numpy().astype(np.float64)


def _compare(gm: np.ndarray, g: np.ndarray) -> dict:
    """A model's gradients (B, steps, 6) against the plant's: cosine and norm ratio per batch, their medians."""
    cos = [cosine(gm[b].ravel(), g[b].ravel()) for b in range(len(g))]
    mag = [float(np.linalg.norm(gm[b]) / np.linalg.norm(g[b])) if np.linalg.norm(g[b]) > 0 else float("nan")
           for b in range(len(g))]
    return {"cosine": cos, "magnitude_ratio": mag, "cosine_median": float(np.nanmedian(cos)),
            "magnitude_ratio_median": float(np.nanmedian(mag)), "per_input": gm.sum(axis=1).tolist()}


#: the key of the torch plant's autograd gradient from the UKF's estimate in ``equation_gradient_check``
TORCH_ESTIMATED = "estimated, torch autograd"


def equation_gradient_check(plans: list[Plan], switch_h=SWITCH_H, horizons=(10, 50), eps: float = 0.1,
                            plant: str = "env", knowledge=MECHANISTIC, draws: int = 4) -> dict:
    """The bounds of the gradient measure: IndPenSim's equations knowing less of the batch than the plant
    (``plant_gradients`` with ``knowledge``), each against the plant's gradient, as ``gradient_check`` scores
    a model; with ``"estimated"`` also the autograd gradient of ``operators.mechanistic.TorchPlant`` from the
    same estimate (key ``TORCH_ESTIMATED``), a differentiable world model of that knowledge."""
    out = {"eps": eps, "plant": plant, "draws": draws, "seeds": [p.seed for p in plans], "cells": []}
    for H in horizons:
        ref = plant_gradients(plans, switch_h, H, eps, plant)
        eq = {k: plant_gradients(plans, switch_h, H, eps, plant, knowledge=k, draws=draws) for k in knowledge}
        if "estimated" in knowledge:                             # the differentiable twin of the same equations
            eq[TORCH_ESTIMATED] = plant_gradients(plans, switch_h, H, eps, plant, knowledge="estimated",
                                                  autograd=True)
        for s in switch_h:
            out["cells"].append({"steps": H, "switch_h": s,
                                 "equations": {k: _compare(e["grads"][s], ref["grads"][s]) for k, e in eq.items()}})
    return out


def gradient_check(models: dict, plans: list[Plan], switch_h=SWITCH_H, horizons=(10, 50), eps: float = 0.1,
                   plant: str = "env") -> dict:
    """Cosine similarity and magnitude ratio of each model's action gradient against the plant's, per batch.

    ``horizons`` in steps. The plant's reproducibility: its eps gradient against its 2 eps gradient.
    """
    out = {"eps": eps, "plant": plant, "seeds": [p.seed for p in plans], "strategies": [p.strategy for p in plans],
           "cells": []}
    for H in horizons:
        ref = plant_gradients(plans, switch_h, H, eps, plant)
        ref2 = plant_gradients(plans, switch_h, H, 2 * eps, plant)
        for s in switch_h:
            g, g2 = ref["grads"][s], ref2["grads"][s]
            cell = {"steps": H, "switch_h": s,
                    "plant_repro_cosine": [cosine(g[b].ravel(), g2[b].ravel()) for b in range(len(plans))],
                    "plant_norm": [float(np.linalg.norm(g[b])) for b in range(len(plans))],
                    "plant_per_input": g.sum(axis=1).tolist(), "models": {}}
            for name, model in models.items():
                cell["models"][name] = _compare(model_gradients(model, ref, s, H), g)
            cell["plant_repro_cosine_median"] = float(np.nanmedian(cell["plant_repro_cosine"]))
            out["cells"].append(cell)
    return out


#: the (input, state) pairs of ``step_gains`` by default: aeration on the off-gas and the dissolved CO2, back
#: pressure on the dissolved CO2 and O2 (it raises their solubility)
STEP_PAIRS = (("Fg", "CO2outgas"), ("Fg", "CO2_d"), ("pressure", "CO2_d"), ("pressure", "DO2"))


@torch.no_grad()
def step_gains(model: WorldModel, tr: Trajectories, pairs=STEP_PAIRS, min_step: float = 0.02,
               chunk: int = 1024) -> dict:
    """Per (input, state) of ``pairs``: at every point of ``tr`` (in the model's channels) where the input's
    action steps by more than ``min_step`` of its level from the action before and no other input moves, the
    least-squares slope (through the origin) of the state's relative change over the next interval on the input's
    relative step, in the data and in the model's one-step prediction from the data's window; ``ratio`` the
    model's over the data's (None where fewer than 5 steps). Keys ``"Fg->CO2outgas"``, each {n, data, model,
    ratio}, or None where the model lacks the input or the state."""
    cfg = model.config
    n_hist = window_points(cfg.history_hours, tr.dt_h)
    a = tr.actions.astype(np.float64)
    prev, cur = a[:, n_hist - 2:-2], a[:, n_hist - 1:-1]          # the action before point k and after it
    rel = (cur - prev) / np.maximum(np.abs(prev), 1e-9)
    moved = np.abs(cur - prev) > 1e-9
    out = {}
    for inp, state in pairs:
        if inp not in cfg.actions or state not in cfg.states:
            out[f"{inp}->{state}"] = None                   # not a channel of this model
            continue
        j, i = cfg.actions.index(inp), cfg.states.index(state)
        only = (np.abs(rel[..., j]) > min_step) & (moved.sum(-1) == 1)
        b, k = np.nonzero(only)
        k = k + n_hist - 1
        x = rel[only][:, j]
        true = tr.states[b, k + 1, i] / np.maximum(tr.states[b, k, i], 1e-9) - 1.0
        pred = []
        for c in range(0, b.size, chunk):
            w = windows(tr, n_hist, k[c:c + chunk], b[c:c + chunk], 1)
            pred.append(model(History(w["states"], w["actions"], w["t"]), w["dts"][:, 0])[:, i].double().numpy())
        pred = np.concatenate(pred) if pred else np.zeros(0)
        pred = pred / np.maximum(tr.states[b, k, i], 1e-9) - 1.0
        xx = float(x @ x)
        d = float(x @ true) / xx if b.size >= 5 else None
        m = float(x @ pred) / xx if b.size >= 5 else None
        out[f"{inp}->{state}"] = {"n": int(b.size), "data": d, "model": m,
                                  "ratio": m / d if d not in (None, 0.0) else None}
    return out
