"""World models (operators): FNO, MLP and LSTM over (state, action) histories."""
from .base import MODEL_INPUTS, STATES, History, ModelConfig, ModelError, Rolling, WorldModel, load
from .zoo import load_pretrained

__all__ = ["MODEL_INPUTS", "STATES", "History", "ModelConfig", "ModelError", "Rolling", "WorldModel", "load",
           "load_pretrained"]
