"""Agents by name: the ``algo`` of a policy's config picks the class that trains and loads it.

Like ``operators.registry.FAMILIES`` for world models. Each entry names the
algorithm's own config dataclass (a field of ``policies.train.AgentConfig``,
whose fields with help text become ``policies train ALGO`` flags), how to
build the learner, and how to load a trained checkpoint as a policy.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from .networks import actor_policy
from .td3 import TD3, TD3Config


@dataclass(frozen=True)
class AgentSpec:
    """One algorithm: its name, a line for ``--help``, its config, its learner and its policy loader."""

    name: str
    summary: str
    config: type
    config_field: str
    make: Callable       # (n_obs, n_act, algorithm config, seed) -> learner with update(), actor, modules()
    policy: Callable     # (PolicyConfig, weights per module, folder) -> a frozen policy


AGENTS: dict[str, AgentSpec] = {
    "td3": AgentSpec("td3", "TD3 on the plant (twin critics, delayed actor, target smoothing)", TD3Config, "td3",
                     lambda n_obs, n_act, cfg, seed: TD3(n_obs, n_act, cfg, seed=seed), actor_policy),
}


def agent_spec(algo: str) -> AgentSpec:
    """The registered algorithm ``algo``; ValueError naming the choices otherwise."""
    if algo not in AGENTS:
        raise ValueError(f"unknown algorithm {algo!r} (choose {', '.join(AGENTS)})")
    return AGENTS[algo]
