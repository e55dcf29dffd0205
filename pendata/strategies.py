"""How generated batches are controlled: recipe, operator, APC and fault batches.

IndPenSim's published 100-batch set mixes four kinds of batches, and so does
``pendata generate --strategy mix``:

- ``recipe``: the default sequential-batch-control recipe; PAA from the recipe.
- ``operator``: every set-point value of the recipe scaled by its own factor,
  uniform in [0.9, 1.1]; after 95 h the sugar and PAA feeds are held and,
  every 20 h from 120 h, stepped by a pseudo-random binary signal of 0 or
  +-15 L/h (sugar) and 0 or +-1 L/h (PAA), as IndPenSim's operator batches.
- ``apc``: the default recipe with PAA fed back to 1200 mg/L (IndPenSim's PAT
  loop) from a PAA estimate: a PLS calibration of the simulated Raman spectra
  when spectra are generated, otherwise the model's PAA.
- ``fault``: the default recipe under one of the fault modes 1-8 (cycled).
- ``excite``: plant trials for identification: each of the six inputs an agent
  moves (Fs, Foil, Fg, pressure, discharge, Fw) is the recipe's value times its
  own random steps, a factor uniform in [0.9, 1.1] held for a random 4-24 h,
  independently per input from t = 0 (the env's action space; PAA from the
  recipe). Not part of IndPenSim's set; ``--strategy mix-excite`` puts half of
  the batches here and the other half in IndPenSim's proportions.

Every random choice comes from a ``numpy.random.Generator`` seeded by the
dataset seed, the batch's simulator seed and a per-purpose stream tag.

The plant the batches run on (``PLANTS``): ``indpensim``, IndPenSim's published
set, where only APC batches run under the PAA loop (the others take the PAA
feed from their recipe); ``env``, the control environment's plant
(``pendata/PenSim-v0``, as PenSimPy), where every batch runs under the PAA
loop, so that offline learning sees the dynamics it is deployed on.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from .schema import BATCH_HOURS
from .sim import control as ctl
from .sim.recipes import BOUNDS, DEFAULT_PROFILES, Recipe

STRATEGIES = ("recipe", "operator", "apc", "fault", "excite")
#: IndPenSim's proportions: batches 1-30 recipe, 31-60 operator, 61-90 APC, 91-100 faults
MIX = {"recipe": 0.3, "operator": 0.3, "apc": 0.3, "fault": 0.1}
#: the named mixtures of strategies (``--strategy NAME``)
MIXES = {"mix": MIX, "mix-excite": {"recipe": 0.15, "operator": 0.15, "apc": 0.15, "fault": 0.05, "excite": 0.5}}
#: the inputs ``excite`` steps (the env's actions), the hold time of a step (h), the largest relative step
EXCITE_INPUTS = ("Fs", "Foil", "Fg", "pressure", "discharge", "Fw")
EXCITE_HOLD_H = (4.0, 24.0)
_STREAM_EXCITE = 0x4558  # "EX"
VARIATION = 0.10
PRBS_HOLD_H = 95.0
PRBS_FIRST_H = 120.0
PRBS_EVERY_H = 20.0
PRBS_STEP = {"Fs": 15.0, "Fpaa": 1.0}
_STREAM_OPERATOR = 0x4F50  # "OP"
PLANTS = ("indpensim", "env")


@dataclass(frozen=True)
class Plan:
    """How one batch is run."""

    seed: int
    strategy: str
    fault: int = 0
    paa_control: bool = False
    recipe: Recipe = field(default_factory=Recipe)
    prbs: tuple[tuple[float, float, float], ...] = ()   # (t_h, dFs, dFpaa)
    #: ``excite``: (input, t_h, factor): from t_h on (until the input's next step) the input is factor x recipe
    steps: tuple[tuple[str, float, float], ...] = ()

    def inputs(self, dt_h: float, n_steps: int) -> np.ndarray:
        """(n_steps, 7) manipulated inputs over the batch."""
        tab = self.recipe.table(dt_h, n_steps)
        if self.strategy == "operator":
            t_end = np.arange(1, n_steps + 1) * dt_h
            for name in ("Fs", "Fpaa"):
                j = ctl.MANIPULATED.index(name)
                hold = tab[np.searchsorted(t_end, PRBS_HOLD_H - 1e-9), j]
                col = np.full(n_steps, hold)
                for t, d_fs, d_fpaa in self.prbs:
                    col[t_end > t + 1e-9] += d_fs if name == "Fs" else d_fpaa
                lo, hi = BOUNDS[name]
                after = t_end > PRBS_HOLD_H + 1e-9
                tab[after, j] = np.clip(col[after], lo, hi)
        elif self.strategy == "excite":
            t_end = np.arange(1, n_steps + 1) * dt_h
            for name in EXCITE_INPUTS:
                j = ctl.MANIPULATED.index(name)
                factor = np.ones(n_steps)
                for who, t, f in self.steps:
                    if who == name:
                        factor[t_end > t + 1e-9] = f
                tab[:, j] = np.clip(tab[:, j] * factor, *BOUNDS[name])
        return tab

    def metadata(self) -> dict:
        """Per-batch table entries describing the plan."""
        default = Recipe()
        factors = {name: [round(v / dv, 12) if dv else 1.0 for (_, v), (_, dv) in
                          zip(self.recipe.profiles[name], default.profiles[name])]
                   for name in ctl.MANIPULATED}
        return {
            "strategy": self.strategy,
            "fault": self.fault,
            "paa_control": self.paa_control,
            "recipe_json": self.recipe.to_json(),
            "recipe_factors_json": json.dumps(factors),
            "prbs_json": json.dumps([list(p) for p in (self.steps if self.strategy == "excite" else self.prbs)]),
        }


def allocate(n: int, fractions: dict[str, float]) -> dict[str, int]:
    """Split n into integer counts by largest remainder, in the order given."""
    raw = {k: n * f for k, f in fractions.items()}
    counts = {k: int(np.floor(v)) for k, v in raw.items()}
    left = n - sum(counts.values())
    for k in sorted(raw, key=lambda k: (-(raw[k] - counts[k]), list(raw).index(k)))[:left]:
        counts[k] += 1
    return counts


def assign(n: int, strategy: str) -> list[str]:
    """Strategy of each of n batches, in IndPenSim's block order."""
    if strategy in MIXES:
        counts = allocate(n, MIXES[strategy])
        return [s for s in STRATEGIES for _ in range(counts.get(s, 0))]
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown strategy {strategy!r} (choose {', '.join(MIXES)}, {', '.join(STRATEGIES)})")
    return [strategy] * n


def plan_batches(seeds: list[int], strategies: list[str], dataset_seed: int) -> list[Plan]:
    """One plan per batch; random choices are seeded per batch."""
    plans = []
    n_fault = 0
    for seed, strategy in zip(seeds, strategies):
        if strategy == "recipe":
            plans.append(Plan(seed, "recipe"))
        elif strategy == "apc":
            plans.append(Plan(seed, "apc", paa_control=True))
        elif strategy == "fault":
            plans.append(Plan(seed, "fault", fault=n_fault % 8 + 1))
            n_fault += 1
        elif strategy == "excite":
            rng = np.random.default_rng([dataset_seed, seed, _STREAM_EXCITE])
            steps = []
            for name in EXCITE_INPUTS:
                t = 0.0
                while t < BATCH_HOURS - 1e-9:
                    steps.append((name, t, float(1.0 + VARIATION * rng.uniform(-1.0, 1.0))))
                    t += float(rng.uniform(*EXCITE_HOLD_H))
            plans.append(Plan(seed, "excite", steps=tuple(steps)))
        else:
            rng = np.random.default_rng([dataset_seed, seed, _STREAM_OPERATOR])
            profiles = {}
            for name in ctl.MANIPULATED:
                lo, hi = BOUNDS[name]
                profiles[name] = tuple((t, float(np.clip(v * rng.uniform(1 - VARIATION, 1 + VARIATION), lo, hi)))
                                       for t, v in DEFAULT_PROFILES[name])
            prbs = []
            t = PRBS_FIRST_H
            while t < BATCH_HOURS - 1e-9:
                steps = rng.integers(0, 3, size=2)   # 0: none, 1: up, 2: down
                sign = np.where(steps == 0, 0.0, np.where(steps == 1, 1.0, -1.0))
                prbs.append((t, float(sign[0] * PRBS_STEP["Fs"]), float(sign[1] * PRBS_STEP["Fpaa"])))
                t += PRBS_EVERY_H
            plans.append(Plan(seed, "operator", recipe=Recipe(profiles), prbs=tuple(prbs)))
    return plans


def on_plant(plans: list[Plan], plant: str) -> list[Plan]:
    """The plans run on a plant of ``PLANTS``: ``env`` puts every batch under the PAA loop."""
    if plant not in PLANTS:
        raise ValueError(f"unknown plant {plant!r} (choose {', '.join(PLANTS)})")
    if plant == "indpensim":
        return plans
    from dataclasses import replace

    return [replace(p, paa_control=True) for p in plans]


# ---------------------------------------------------------------- running plans
_STREAM_CALIBRATION = 0x43414C  # "CAL"
CALIBRATION_BATCHES = 4


def calibrate_paa(dataset_seed: int, dt_minutes: float):
    """PLS calibration of PAA from Raman spectra, on seeded operator-style batches.

    Returns the model (a ``raman.PLS``) and its prediction error (RMSE, mg/L) on a held-out batch.
    """
    from .sim import raman

    base = 2_000_000_000 + (dataset_seed % 100_000) * 10
    seeds = [base + i for i in range(CALIBRATION_BATCHES + 1)]
    plans = plan_batches(seeds, ["operator"] * len(seeds), dataset_seed ^ _STREAM_CALIBRATION)
    res = run_plans(plans, dt_minutes, raman_spectra=True)
    paa = np.asarray(res.table.column("PAA")).reshape(len(seeds), -1)
    spec = res.raman
    model = raman.PLS.fit(spec[:-1].reshape(-1, spec.shape[-1]), paa[:-1].ravel())
    rmse = float(np.sqrt(np.mean((model.predict(spec[-1]) - paa[-1]) ** 2)))
    return model, rmse


def run_plans(plans: list[Plan], dt_minutes: float, raman_spectra: bool = False, pls=None):
    """Simulate batches by their plans; one SimResult in plan order.

    APC batches with a PAA calibration (``pls``) run step by step: before every
    step the PAA loop reads the calibration's estimate from the latest spectrum.
    """
    from .sim import Engine, Settings
    from .sim.simulate import finish

    eng = Engine(dt_minutes)
    seeds = [p.seed for p in plans]
    settings = Settings(fault=np.array([p.fault for p in plans]),
                        paa_control=np.array([p.paa_control for p in plans]))
    rows0 = eng.reset(seeds, settings)
    inputs = np.stack([p.inputs(eng.dt_h, eng.n_steps) for p in plans])
    estimated = np.array([p.strategy == "apc" for p in plans]) & (pls is not None)
    if not estimated.any():
        return finish(eng, rows0, eng.run(inputs), raman_spectra)
    return finish(eng, rows0, *_run_with_estimates(eng, rows0, inputs, estimated, pls, raman_spectra))


def _run_with_estimates(eng, rows0, inputs, estimated, pls, raman_spectra):
    from .sim import raman
    from .sim.engine import RECORD

    cols = [RECORD.index(c) for c in ("S", "PAA", "P", "X", "viscosity")]
    names = ("S", "PAA", "P", "X", "viscosity")
    n = rows0.shape[0]
    n_rows = eng.n_steps + 1
    spectra = np.zeros((n, n_rows, raman.N_WAVENUMBERS), dtype=np.float32) if raman_spectra else None
    rec = np.zeros((n, eng.n_steps, rows0.shape[1]))
    last = rows0
    for k in range(eng.n_steps):
        meas = np.full(n, np.nan)
        for b in np.nonzero(estimated)[0]:
            spec = raman.spectra({c: last[b:b + 1, i] for c, i in zip(names, cols)}, int(eng.seeds[b]),
                                 first_row=k)
            if spectra is not None:
                spectra[b, k] = spec[0]
            meas[b] = pls.predict(spec)[0] if np.isfinite(last[b, cols[1]]) else np.nan
        last = eng.step(inputs[:, k], paa_measurement=meas)
        rec[:, k] = last
    if spectra is not None:
        for b in np.nonzero(estimated)[0]:
            spectra[b, -1] = raman.spectra({c: rec[b, -1:, i] for c, i in zip(names, cols)}, int(eng.seeds[b]),
                                           first_row=n_rows - 1)[0]
        for b in np.nonzero(~estimated)[0]:
            both = np.concatenate([rows0[b:b + 1], rec[b]])
            spectra[b] = raman.spectra({c: both[:, i] for c, i in zip(names, cols)}, int(eng.seeds[b]))
    return rec, spectra if spectra is not None else False
