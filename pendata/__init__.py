"""pendata: the IndPenSim penicillin plant, batched, and versioned datasets of it."""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"
__all__ = ["Engine", "Recipe", "Settings", "SimResult", "arrays", "load", "simulate", "transitions", "__version__"]

_LAZY = {"Engine": "pendata.sim", "Recipe": "pendata.sim", "Settings": "pendata.sim",
         "SimResult": "pendata.sim", "simulate": "pendata.sim", "load": "pendata.loader",
         "arrays": "pendata.loader", "transitions": "pendata.transitions"}


def __getattr__(name: str) -> Any:
    # imported on first use, so that `pendata --help` does not pay for numba
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pendata' has no attribute {name!r}")
