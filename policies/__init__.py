"""Control policies for the IndPenSim plant: baselines (recipe, MPCs), agents (TD3, CQL, CQL -> TD3, the hybrid
world-model TD3), one evaluation protocol.

``policies.load_pretrained(name)`` loads a published policy from the zoo (or a
checkpoint folder); ``policies.registry.AGENTS`` lists the algorithms
``policies train`` knows.
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["load_pretrained"]


def load_pretrained(name_or_path: str | Path):
    """A frozen policy from the zoo (e.g. ``td3-pensim-v1``) or a checkpoint folder; PolicyError otherwise."""
    from operators.zoo import POLICY, resolve

    from .networks import PolicyError, load_policy

    return load_policy(resolve(name_or_path, POLICY, PolicyError))
