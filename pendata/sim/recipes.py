"""Recipes: piecewise-constant set-point tables for the manipulated inputs.

A recipe channel is a list of set-points ``{"time": t_i, "value": v_i}``; value
v_i applies on (t_{i-1}, t_i] (IndPenSim's ``k <= Tk`` semantics; before the
first set-point the first value applies, after the last the last value holds).
A control step ending at time t takes the value that applies at t.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .control import MANIPULATED

#: IndPenSim's default sequential-batch-control profiles (PenSimPy 1.2.5)
DEFAULT_PROFILES: dict[str, tuple[tuple[float, float], ...]] = {
    "Fs": ((3, 8), (12, 15), (16, 30), (20, 75), (24, 150), (28, 30), (32, 37), (36, 43), (40, 47),
           (44, 51), (48, 57), (52, 61), (56, 65), (60, 72), (64, 76), (68, 80), (72, 84), (76, 90),
           (80, 116), (160, 90), (230, 80)),
    "Foil": ((4, 22), (16, 30), (56, 35), (60, 34), (64, 33), (68, 32), (72, 31), (76, 30), (80, 29),
             (230, 23)),
    "Fg": ((8, 30), (20, 42), (40, 55), (90, 60), (200, 75), (230, 65)),
    "pressure": ((12.4, 0.6), (25, 0.7), (30, 0.8), (40, 0.9), (100, 1.1), (150, 1), (200, 0.9),
                 (230, 0.9)),
    "discharge": ((100, 0), (102, 4000), (130, 0), (132, 4000), (150, 0), (152, 4000), (170, 0),
                  (172, 4000), (190, 0), (192, 4000), (210, 0), (212, 4000), (230, 0)),
    "Fw": ((50, 0), (75, 500), (150, 100), (160, 0), (170, 400), (200, 150), (230, 250)),
    "Fpaa": ((5, 5), (40, 0), (200, 10), (230, 4)),
}

#: physical bounds of each manipulated input (aeration > 0: the power correlation divides by it)
BOUNDS: dict[str, tuple[float, float]] = {
    "Fs": (0.0, 1000.0), "Foil": (0.0, 200.0), "Fg": (1.0, 200.0), "pressure": (0.0, 5.0),
    "discharge": (0.0, 10000.0), "Fw": (0.0, 2000.0), "Fpaa": (0.0, 150.0),
}

_EPS_H = 1e-6


class RecipeError(ValueError):
    """A recipe that cannot be used; the message names the problem."""


@dataclass(frozen=True)
class Recipe:
    """Set-point tables for the seven manipulated inputs; missing channels take the default."""

    profiles: Mapping[str, tuple[tuple[float, float], ...]] = field(default_factory=lambda: dict(DEFAULT_PROFILES))

    def __post_init__(self) -> None:
        merged = dict(DEFAULT_PROFILES)
        for name, table in self.profiles.items():
            if name not in MANIPULATED:
                raise RecipeError(f"unknown recipe channel {name!r} (expected one of {', '.join(MANIPULATED)})")
            merged[name] = _check_table(name, table)
        object.__setattr__(self, "profiles", merged)

    @classmethod
    def from_json(cls, text: str, source: str = "recipe") -> Recipe:
        """Parse a PenSimPy-shaped JSON recipe: {"Fs": [{"time": 3, "value": 8}, ...], ...}."""
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RecipeError(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(raw, dict):
            raise RecipeError(f"{source}: expected a JSON object mapping channels to set-point lists")
        profiles = {}
        for name, items in raw.items():
            if not isinstance(items, list) or not items:
                raise RecipeError(f"{source}: channel {name!r} must be a non-empty list of set-points")
            table = []
            for item in items:
                if not isinstance(item, dict) or set(item) != {"time", "value"}:
                    raise RecipeError(f"{source}: channel {name!r}: each set-point must be "
                                      '{"time": <h>, "value": <number>}')
                t, v = item["time"], item["value"]
                if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (t, v)):
                    raise RecipeError(f"{source}: channel {name!r}: time and value must be numbers")
                table.append((float(t), float(v)))
            profiles[name] = tuple(table)
        try:
            return cls(profiles)
        except RecipeError as exc:
            raise RecipeError(f"{source}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> Recipe:
        """Read a JSON recipe file."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise RecipeError(f"{path}: cannot read recipe ({exc.strerror})") from None
        except UnicodeDecodeError:
            raise RecipeError(f"{path}: not a JSON recipe (not UTF-8 text)") from None
        return cls.from_json(text, str(path))

    def to_json(self) -> str:
        """The recipe as PenSimPy-shaped JSON."""
        return json.dumps({k: [{"time": t, "value": v} for t, v in tab] for k, tab in self.profiles.items()})

    def value_at(self, name: str, t: float) -> float:
        """Value of channel `name` that applies at time t (h)."""
        for t_sp, v in self.profiles[name]:
            if t <= t_sp + _EPS_H:
                return v
        return self.profiles[name][-1][1]

    def table(self, dt_h: float, n_steps: int) -> np.ndarray:
        """(n_steps, 7) inputs held over each control step k = 1..n_steps ending at k*dt_h."""
        t_end = np.arange(1, n_steps + 1) * dt_h
        out = np.empty((n_steps, len(MANIPULATED)))
        for j, name in enumerate(MANIPULATED):
            times = np.array([t for t, _ in self.profiles[name]])
            values = np.array([v for _, v in self.profiles[name]])
            idx = np.searchsorted(times + _EPS_H, t_end, side="left")
            out[:, j] = values[np.minimum(idx, len(values) - 1)]
        return out


def _check_table(name: str, table) -> tuple[tuple[float, float], ...]:
    rows = tuple((float(t), float(v)) for t, v in table)
    if not rows:
        raise RecipeError(f"channel {name!r} has no set-points")
    lo, hi = BOUNDS[name]
    prev = -math.inf
    for t, v in rows:
        if not (math.isfinite(t) and math.isfinite(v)):
            raise RecipeError(f"channel {name!r}: set-point ({t}, {v}) is not finite")
        if t < 0:
            raise RecipeError(f"channel {name!r}: negative time {t}")
        if t <= prev:
            raise RecipeError(f"channel {name!r}: set-point times must increase ({t} after {prev})")
        if not lo <= v <= hi:
            raise RecipeError(f"channel {name!r}: value {v} outside [{lo}, {hi}]")
        prev = t
    return rows
