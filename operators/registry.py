"""World-model families by name."""
from .fno import FNO
from .lstm import LSTM
from .mlp import MLP

FAMILIES = {"fno": FNO, "mlp": MLP, "lstm": LSTM}
