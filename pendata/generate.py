"""``pendata generate``: versioned batch datasets of simulated IndPenSim batches.

A :class:`GenerateConfig` fixes the content; :class:`GenerateSpec` plans the
batches (strategies, seeds, splits) and simulates them unit by unit for the
shared build machinery of :mod:`pendata.build`.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import __version__, schema, store
from .build import ConfigError, Outcome, Spec, build
from .strategies import (
    MIXES,
    PLANTS,
    STRATEGIES,
    Plan,
    allocate,
    assign,
    calibrate_paa,
    on_plant,
    plan_batches,
    run_plans,
)

MAX_BATCHES = 1_000_000
UNIT_BATCHES = 50
UNIT_BATCHES_RAMAN = 8
_STREAM_SPLIT = 0x53504C  # "SPL"


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a dataset's content (and nothing else)."""

    batches: int = 100
    seed: int = 0
    strategy: str = "mix"
    dt_minutes: float = 12.0
    raman: bool = False
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    schema_version: int = schema.SCHEMA_VERSION
    generator: str = f"pendata {__version__}"
    #: the plant the batches run on (strategies.PLANTS); left out of the manifest when the default
    plant: str = "indpensim"

    def __post_init__(self) -> None:
        if not isinstance(self.batches, int) or isinstance(self.batches, bool) or self.batches <= 0:
            raise ConfigError(f"--batches must be a positive integer (got {self.batches})")
        if self.batches > MAX_BATCHES:
            raise ConfigError(f"--batches {self.batches} is more than {MAX_BATCHES}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 4000:
            raise ConfigError(f"--seed must be an integer in 0..3999 (got {self.seed})")
        if self.strategy not in MIXES and self.strategy not in STRATEGIES:
            raise ConfigError(f"unknown strategy {self.strategy!r} (choose {', '.join(MIXES)}, {', '.join(STRATEGIES)})")
        if self.plant not in PLANTS:
            raise ConfigError(f"unknown plant {self.plant!r} (choose {', '.join(PLANTS)})")
        from .sim.engine import SimulationError, check_dt_minutes
        try:
            check_dt_minutes(self.dt_minutes)
        except SimulationError as exc:
            raise ConfigError(f"--dt-minutes: {exc}") from None
        split = tuple(float(f) for f in self.split)
        if len(split) != 3 or not all(np.isfinite(split)) or min(split) < 0 or abs(sum(split) - 1) > 1e-9:
            raise ConfigError(f"--split needs three non-negative fractions that sum to 1 (got {self.split})")
        object.__setattr__(self, "split", split)
        object.__setattr__(self, "dt_minutes", float(self.dt_minutes))

    def to_dict(self) -> dict:
        """JSON-ready form (the manifest's ``config``)."""
        d = asdict(self)
        d["split"] = list(self.split)
        if d["plant"] == "indpensim":   # datasets built before the option existed keep their config (and reuse)
            del d["plant"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> GenerateConfig:
        """Inverse of :meth:`to_dict`."""
        return cls(**{**d, "split": tuple(d["split"])})

    @property
    def seeds(self) -> list[int]:
        """Simulator seeds of the batches (seed 0 gives PenSimPy seeds 1..N)."""
        base = 1 + self.seed * MAX_BATCHES
        return list(range(base, base + self.batches))

    @property
    def unit_batches(self) -> int:
        return UNIT_BATCHES_RAMAN if self.raman else UNIT_BATCHES


def splits_of(config: GenerateConfig, strategies: list[str]) -> list[str]:
    """Split of each batch: by batch, seeded, stratified by strategy.

    Split sizes are allocated over all batches (so a small dataset still gets a
    test batch), then spread over the strategies by their largest remaining
    share; within a strategy the batches are shuffled.
    """
    rng = np.random.default_rng([config.seed, _STREAM_SPLIT])
    fractions = dict(zip(store.SPLITS, config.split))
    sizes = allocate(len(strategies), fractions)
    n_of = {s: strategies.count(s) for s in STRATEGIES if s in strategies}
    counts = {s: dict.fromkeys(store.SPLITS, 0) for s in n_of}
    left = dict(n_of)
    for split in reversed(store.SPLITS[1:]):
        for _ in range(sizes[split]):
            cands = [s for s in n_of if left[s] > 0]
            best = max(cands, key=lambda s: (n_of[s] * fractions[split] - counts[s][split],
                                             -sum(counts[s][x] for x in store.SPLITS[1:])))
            counts[best][split] += 1
            left[best] -= 1
    out = [""] * len(strategies)
    for strat in n_of:
        counts[strat][store.SPLITS[0]] = left[strat]
        idx = [i for i, s in enumerate(strategies) if s == strat]
        names = [name for name in store.SPLITS for _ in range(counts[strat][name])]
        for j, p in enumerate(rng.permutation(len(idx))):
            out[idx[p]] = names[j]
    return out


# ---------------------------------------------------------------- simulating batches
_BATCH_FIELDS = ("batch", "strategy", "fault", "paa_control", "split", "yield_kg", "harvested_kg", "failed",
                 "failed_at_h", "final_P", "final_X", "final_V", "paa_estimate_rmse")


def compute_unit(config: GenerateConfig, plans: list[Plan], splits: list[str], pls) -> tuple:
    """Simulate batches by their plans; return (steps table, batches table, spectra or None)."""
    from .sim.disturbances import seeded

    res = run_plans(plans, config.dt_minutes, raman_spectra=config.raman, pls=pls)
    steps = res.table
    n = len(plans)
    rows = steps.num_rows // n
    cols = {c: np.asarray(steps.column(c)).reshape(n, rows) for c in ("P", "X", "V", "discharge", "dt_h", "PAA")}
    harvested = np.nansum(cols["discharge"][:, 1:] * cols["P"][:, 1:] * cols["dt_h"][:, 1:], axis=1) / 1000
    rmse = np.full(n, np.nan)
    if res.raman is not None and pls is not None:
        for i, p in enumerate(plans):
            if p.strategy == "apc":
                rmse[i] = float(np.sqrt(np.nanmean((pls.predict(res.raman[i]) - cols["PAA"][i]) ** 2)))
    batch_cols: dict[str, list] = {k: [] for k in _BATCH_FIELDS}
    extra: dict[str, list] = {}
    for i, p in enumerate(plans):
        meta = p.metadata()
        vals = {"batch": p.seed, "strategy": p.strategy, "fault": p.fault, "paa_control": p.paa_control,
                "split": splits[i], "yield_kg": res.yields[i], "harvested_kg": harvested[i],
                "failed": bool(np.isfinite(res.failed_at_h[i])), "failed_at_h": res.failed_at_h[i],
                "final_P": cols["P"][i, -1], "final_X": cols["X"][i, -1], "final_V": cols["V"][i, -1],
                "paa_estimate_rmse": rmse[i]}
        for k in _BATCH_FIELDS:
            batch_cols[k].append(vals[k])
        for k in ("recipe_json", "recipe_factors_json", "prbs_json"):
            extra.setdefault(k, []).append(meta[k])
        for k, v in seeded(p.seed).initial_conditions().items():
            extra.setdefault(f"ic_{k}", []).append(float(v))
    types = {"batch": pa.int64(), "strategy": pa.string(), "fault": pa.int8(), "paa_control": pa.bool_(),
             "split": pa.string(), "failed": pa.bool_()}
    arrays = {k: pa.array(v, type=types.get(k, pa.float64())) for k, v in batch_cols.items()}
    arrays.update({k: pa.array(v, type=pa.string() if k.endswith("_json") else pa.float64())
                   for k, v in extra.items()})
    return steps, pa.table(arrays), res.raman



class GenerateSpec(Spec):
    """The batches of a :class:`GenerateConfig`, planned."""

    def __init__(self, config: GenerateConfig) -> None:
        self.cfg = config
        strategies = assign(config.batches, config.strategy)
        self.plans = on_plant(plan_batches(config.seeds, strategies, config.seed), config.plant)
        self.splits = splits_of(config, strategies)
        self.pls = None
        self.pls_rmse = float("nan")

    def describe(self) -> str:
        c = self.cfg
        plant = " on the control environment's plant (`--plant env`)" if c.plant == "env" else ""
        return (f"Generated by `pendata generate` ({c.generator}) with strategy `{c.strategy}`, seed {c.seed}, "
                f"a {c.dt_minutes:g}-min control interval{', with Raman spectra' if c.raman else ''}{plant}.")

    def config(self) -> dict:
        return self.cfg.to_dict()

    def units(self) -> list[list[int]]:
        n, u = self.cfg.batches, self.cfg.unit_batches
        return [list(range(i, min(n, i + u))) for i in range(0, n, u)]

    def prepare(self) -> None:
        if self.cfg.raman and any(p.strategy == "apc" for p in self.plans):
            self.pls, self.pls_rmse = calibrate_paa(self.cfg.seed, self.cfg.dt_minutes)

    def compute(self, u: int):
        idx = self.units()[u]
        return compute_unit(self.cfg, [self.plans[i] for i in idx], [self.splits[i] for i in idx], self.pls)

    def extra_summary(self, batches: pa.Table) -> dict:
        rmse = self.pls_rmse
        return {"raman_paa_calibration_rmse": None if not np.isfinite(rmse) else round(rmse, 3)}

    def card_sections(self, summary: dict) -> list[str]:
        lines = ["Strategies: `recipe` (IndPenSim's default recipe, PAA from the recipe); `operator` (every "
                 "recipe set-point scaled by a factor in [0.9, 1.1], sugar and PAA feeds held after 95 h and "
                 "stepped by a pseudo-random binary signal every 20 h from 120 h); `apc` (PAA fed back to "
                 "1200 mg/L by IndPenSim's PAT loop, from a Raman PLS estimate when spectra are generated, else "
                 "from the model's PAA); `fault` (default recipe under one of PenSimPy's fault modes 1-8)"
                 + ("; `excite` (plant trials: each of Fs, Foil, Fg, pressure, discharge and Fw times its own "
                    "random steps, a factor uniform in [0.9, 1.1] held 4-24 h)" if "excite" in self.cfg.strategy
                    else "") + ".", ""]
        if self.cfg.plant == "env":
            from .sim import control as ctl

            sp, start = f"{ctl.PAA_SETPOINT:g}", f"{ctl.PAA_LOOP_START_H:g}"
            lines += ["Plant: `env`, the control environment's (`pendata/PenSim-v0`, as PenSimPy): every batch "
                      f"runs under IndPenSim's PAA loop (PAA fed back to {sp} mg/L from {start} h; the loop sets "
                      f"the PAA feed, so recipe variations and PRBS steps of Fpaa have no effect after {start} h), so its "
                      "transitions (`pendata.transitions`) follow the dynamics an agent is deployed on. Recipe "
                      "batches are the env's recipe policy, batch for batch.", ""]
        else:
            lines += ["Plant: `indpensim`, IndPenSim's published set: only the `apc` batches run under the PAA "
                      "loop; the others take the PAA feed from their recipe. The control environment "
                      "(`pendata/PenSim-v0`) runs every batch under the loop, so an offline RL stage that should "
                      "learn the deployed dynamics needs a dataset built with `--plant env`.", ""]
        if summary.get("raman_paa_calibration_rmse") is not None:
            lines += [f"Raman PAA calibration (PLS, 6 components, on seeded calibration batches): RMSE "
                      f"{summary['raman_paa_calibration_rmse']:.1f} mg/L on a held-out calibration batch.", ""]
        return lines


def generate(config: GenerateConfig, root: Path, name: str = "indpensim", workers: int | None = None,
             resume: bool = False, backend: str = "local", address: str | None = None,
             progress: Callable[[int], None] | None = None, log: Callable[[str], None] = lambda s: None) -> Outcome:
    """Build (or find) the dataset of ``config`` under ``root`` as ``pensim/<name>-v<N>``."""
    return build(GenerateSpec(config), root, name, workers=workers, resume=resume, backend=backend,
                 address=address, progress=progress, log=log)
