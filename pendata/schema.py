"""The channel table: every column a simulated or generated batch carries.

Single source of truth for names, units and kinds. Kinds:
- ``meta``: bookkeeping (batch id, time, flags, per-step yield);
- ``manipulated``: set by a recipe, an operator or an agent;
- ``loop``: set by the plant's own feedback loops (pH, temperature), logged online;
- ``measured``: measured online by the plant;
- ``state``: the simulator's internal state, not measured online;
- ``offline``: laboratory assays (NaN between assays).

Sign conventions: every flow is a positive rate in the direction its name says
(``discharge`` is a positive removal rate in L/h; IndPenSim logs it negative).
``O2`` in the off-gas is a mole fraction (about 0.2), ``CO2outgas`` a percentage.
"""
from __future__ import annotations

from dataclasses import dataclass

SCHEMA_VERSION = 1

# ------------------------------------------------------------------ time base
#: the length of an IndPenSim batch (h); one place for it
BATCH_HOURS = 230.0
BATCH_SECONDS = 828_000


def window_points(hours: float, dt_h: float) -> int:
    """Points of a history window spanning ``hours`` at the sampling interval ``dt_h`` (both ends included)."""
    return int(round(hours / dt_h)) + 1


def batch_steps(dt_h: float) -> int:
    """Steps of a whole batch at the sampling interval ``dt_h``."""
    return int(round(BATCH_HOURS / dt_h))


@dataclass(frozen=True)
class Channel:
    """One column: short name, long name, unit, kind."""

    name: str
    long_name: str
    unit: str
    kind: str


CHANNELS: tuple[Channel, ...] = (
    Channel("batch", "batch id (the simulator seed)", "-", "meta"),
    Channel("t_h", "time since inoculation", "h", "meta"),
    Channel("dt_h", "time since the previous row", "h", "meta"),
    # online measurements
    Channel("DO2", "dissolved oxygen concentration", "mg/L", "measured"),
    Channel("pH", "pH", "-", "measured"),
    Channel("T", "broth temperature", "K", "measured"),
    Channel("V", "broth volume", "L", "measured"),
    Channel("Wt", "vessel weight", "kg", "measured"),
    Channel("O2", "O2 in the off-gas (mole fraction)", "mol/mol", "measured"),
    Channel("CO2outgas", "CO2 in the off-gas", "%", "measured"),
    Channel("OUR", "oxygen uptake rate (from the off-gas)", "g/min", "measured"),
    Channel("CER", "carbon dioxide evolution rate (from the off-gas)", "g/h", "measured"),
    # manipulated inputs (held over the step that ends at the row's time)
    Channel("Fs", "sugar feed rate", "L/h", "manipulated"),
    Channel("Foil", "soybean oil feed rate", "L/h", "manipulated"),
    Channel("Fg", "aeration rate (IndPenSim's files label it L/h; the model uses m3/min)", "m3/min",
            "manipulated"),
    Channel("pressure", "vessel back pressure (gauge)", "bar", "manipulated"),
    Channel("discharge", "broth discharge (removal) rate", "L/h", "manipulated"),
    Channel("Fw", "water for injection / dilution", "L/h", "manipulated"),
    Channel("Fpaa", "phenylacetic acid (PAA) feed rate", "L/h", "manipulated"),
    # the plant's own loops
    Channel("Fa", "acid flow rate (pH loop)", "L/h", "loop"),
    Channel("Fb", "base flow rate (pH loop)", "L/h", "loop"),
    Channel("Fc", "cooling water flow rate (temperature loop)", "L/h", "loop"),
    Channel("Fh", "heating water flow rate (temperature loop)", "L/h", "loop"),
    # internal state
    Channel("S", "substrate (sugar) concentration", "g/L", "state"),
    Channel("X", "biomass concentration (a0 + a1 + a3 + a4)", "g/L", "state"),
    Channel("P", "penicillin concentration", "g/L", "state"),
    Channel("PAA", "phenylacetic acid concentration (IndPenSim labels g/L; its yields imply mg/L)", "mg/L",
            "state"),
    Channel("NH3", "ammonia (nitrogen) concentration (IndPenSim labels g/L; its yields imply mg/L)", "mg/L",
            "state"),
    Channel("viscosity", "broth viscosity", "cP", "state"),
    Channel("a0", "growing hyphal tips", "g/L", "state"),
    Channel("a1", "non-growing hyphae", "g/L", "state"),
    Channel("a3", "degenerated hyphae", "g/L", "state"),
    Channel("a4", "autolysed hyphae", "g/L", "state"),
    Channel("CO2_d", "dissolved CO2", "mg/L", "state"),
    Channel("culture_age", "culture age integral (of biomass)", "g h/L", "state"),
    Channel("mu_p", "specific production rate parameter, step mean", "1/h", "state"),
    Channel("mu_x", "specific biomass growth rate, step mean", "1/h", "state"),
    # offline assays
    Channel("X_offline", "biomass assay", "g/L", "offline"),
    Channel("P_offline", "penicillin assay", "g/L", "offline"),
    Channel("PAA_offline", "PAA assay", "mg/L", "offline"),
    Channel("NH3_offline", "ammonia assay", "mg/L", "offline"),
    Channel("viscosity_offline", "viscosity assay", "cP", "offline"),
    Channel("offline_t_h", "time the assay sample was taken", "h", "offline"),
    # bookkeeping
    Channel("yield_kg", "penicillin gained in the step (broth plus discharged)", "kg", "meta"),
    Channel("fault", "a fault is active in the step (0/1)", "-", "meta"),
    Channel("failed", "the batch's integration failed at or before this row (0/1)", "-", "meta"),
)

BY_NAME: dict[str, Channel] = {c.name: c for c in CHANNELS}
NAMES: tuple[str, ...] = tuple(c.name for c in CHANNELS)
#: the assayed channels, each recorded as <name>_offline
OFFLINE_OF = ("X", "P", "PAA", "NH3", "viscosity")


def of_kind(*kinds: str) -> tuple[str, ...]:
    """Names of the channels of the given kinds, in table order."""
    return tuple(c.name for c in CHANNELS if c.kind in kinds)


def unit(name: str) -> str:
    """Unit of a channel."""
    return BY_NAME[name].unit
