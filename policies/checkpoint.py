"""Training state on disk without pickle: tensors in safetensors, everything else in JSON.

A training checkpoint holds what the next update depends on (networks,
targets, optimiser moments, random generators, the replay buffer, counters),
so a resumed run continues bit for bit like an uninterrupted one.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

STATE_JSON, STATE_TENSORS = "state.json", "state.safetensors"


def optimizer_state(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimiser's state as tensors (``prefix.<param>.<name>``) and JSON (its groups and scalars)."""
    sd = opt.state_dict()
    tensors, state = {}, {}
    for pid, st in sd["state"].items():
        entry = {}
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{prefix}.{pid}.{k}"] = v.detach().clone().contiguous()
                entry[k] = None
            else:
                entry[k] = v
        state[str(pid)] = entry
    return tensors, {"param_groups": sd["param_groups"], "state": state}


def load_optimizer_state(opt: torch.optim.Optimizer, prefix: str, tensors: dict[str, torch.Tensor],
                         meta: dict) -> None:
    """Restore what ``optimizer_state`` wrote."""
    state = {int(pid): {k: tensors[f"{prefix}.{pid}.{k}"] if v is None else v for k, v in entry.items()}
             for pid, entry in meta["state"].items()}
    groups = [{k: tuple(v) if k == "betas" else v for k, v in g.items()} for g in meta["param_groups"]]
    opt.load_state_dict({"state": state, "param_groups": groups})


def module_tensors(prefix: str, module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().clone().contiguous() for k, v in module.state_dict().items()}


def load_module(module: torch.nn.Module, prefix: str, tensors: dict[str, torch.Tensor]) -> None:
    n = len(prefix) + 1
    module.load_state_dict({k[n:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}, strict=True)


def rng_state(rng: np.random.Generator) -> dict:
    """A numpy Generator's state, JSON-serialisable (its integers are exact in JSON)."""
    return rng.bit_generator.state


def set_rng_state(rng: np.random.Generator, state: dict) -> None:
    rng.bit_generator.state = state


def write_state(folder: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """state.safetensors and state.json into an (already atomic) folder."""
    from safetensors.torch import save_file

    save_file(tensors, str(folder / STATE_TENSORS))
    (folder / STATE_JSON).write_text(json.dumps(meta) + "\n")


def has_state(folder: Path) -> bool:
    return (folder / STATE_JSON).is_file() and (folder / STATE_TENSORS).is_file()


def read_state(folder: Path, error: type[Exception]) -> tuple[dict[str, torch.Tensor], dict]:
    """The tensors and JSON of a training checkpoint; ``error`` with one line when unreadable."""
    from safetensors.torch import load_file

    if not has_state(folder):
        raise error(f"{folder}: no training state to resume ({STATE_JSON}, {STATE_TENSORS})")
    try:
        meta = json.loads((folder / STATE_JSON).read_text())
        tensors = load_file(str(folder / STATE_TENSORS))
    except Exception as exc:       # safetensors' own error type is not a ValueError
        raise error(f"{folder}: the training state is unreadable ({' '.join(str(exc).split())})") from None
    if not isinstance(meta, dict):
        raise error(f"{folder}/{STATE_JSON}: not a training state")
    return tensors, meta
