"""The IndPenSim plant model, batched and compiled."""
from .engine import Engine, Settings, SimulationError
from .recipes import Recipe, RecipeError
from .simulate import SimResult, simulate

__all__ = ["Engine", "Recipe", "RecipeError", "Settings", "SimResult", "SimulationError", "simulate"]
