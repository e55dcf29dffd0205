"""The policy contract: what ``policies.evaluate.run_policy`` and the comparisons drive.

A policy acts on a batch of plants through the environment's public view
(``pendata.env.PlantView``: observation names, the recipe, ``dt_h``, the
current rows, ``done``, ``clone_plant``); it never reads the environment's
private state. What it reports beside its actions:

- ``name``: how tables and figures label it;
- ``obs``: the observation set it reads (``None``: whatever the caller runs);
- ``model_steps``: model batch-steps spent since ``reset`` (planners, hybrid agents).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from pendata.env import PlantView


@runtime_checkable
class Policy(Protocol):
    """Anything with a name that resets on an environment and maps observations (batches x obs) to actions."""

    name: str

    def reset(self, env: PlantView) -> None:
        """Called once per batch, after ``env.reset``."""

    def act(self, obs: np.ndarray, env: PlantView) -> np.ndarray:
        """Actions (batches x 6), deviations in [-1, 1] of ``pendata.env.ENV_ACTIONS``."""


class BasePolicy:
    """Defaults for what a policy reports: any observation set, no model steps, nothing to reset."""

    name = "policy"
    obs: str | None = None
    model_steps = 0

    def reset(self, env: PlantView) -> None:
        self.model_steps = 0

    def act(self, obs: np.ndarray, env: PlantView) -> np.ndarray:  # pragma: no cover - the contract
        raise NotImplementedError
