"""pendata: the IndPenSim penicillin plant, batched, and versioned datasets of it."""
from .sim import Engine, Recipe, Settings, SimResult, simulate

__version__ = "0.1.0"
__all__ = ["Engine", "Recipe", "Settings", "SimResult", "simulate", "__version__"]
