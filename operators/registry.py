"""World-model families by name, and every loadable model kind (the families and the ensemble)."""
from .fno import FNO
from .lstm import LSTM
from .mlp import MLP

#: the trainable families (``operators train FAMILY``)
FAMILIES = {"fno": FNO, "mlp": MLP, "lstm": LSTM}

from .ensemble import Ensemble  # noqa: E402  (it reads FAMILIES)

#: what ``operators.load`` builds from a config's ``family``: a family, or an ensemble of one
MODELS = {**FAMILIES, Ensemble.family: Ensemble}
