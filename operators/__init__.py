"""World models (operators): FNO, MLP and LSTM over (state, action) histories."""
from .base import ACTIONS, STATES, History, ModelConfig, ModelError, WorldModel, load
from .zoo import load_pretrained

__all__ = ["ACTIONS", "STATES", "History", "ModelConfig", "ModelError", "WorldModel", "load", "load_pretrained"]
