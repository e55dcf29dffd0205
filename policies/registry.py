"""Agents by name: the ``algo`` of a policy's config picks the class that trains and loads it.

Like ``operators.registry.FAMILIES`` for world models. Each entry names the
algorithm's own config dataclass (a field of ``policies.train.AgentConfig``,
whose fields with help text become ``policies train ALGO`` flags), how to
build the learner, and how to load a trained checkpoint as a policy.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from .cql import CQL, CQLConfig
from .hybrid import HybridConfig, HybridTD3
from .networks import action_mask, actor_policy
from .td3 import TD3, TD3Config


@dataclass(frozen=True)
class AgentSpec:
    """One algorithm: its name, a line for ``--help``, its config, its learner and its policy loader."""

    name: str
    summary: str
    config: type
    config_field: str
    make: Callable       # (n_obs, n_act, AgentConfig, seed) -> learner with update(), actor, modules()
    policy: Callable     # (PolicyConfig, weights per module, folder) -> a frozen policy
    #: the algorithm's own defaults of shared run settings (``policies train ALGO`` shows them)
    defaults: dict = field(default_factory=dict)


def _td3(n_obs: int, n_act: int, cfg, seed: int) -> TD3:
    return TD3(n_obs, n_act, cfg.td3, seed=seed, mask=action_mask(cfg.moves))


def _cql(n_obs: int, n_act: int, cfg, seed: int) -> CQL:
    return CQL(n_obs, n_act, cfg.td3, cfg.cql, seed=seed, mask=action_mask(cfg.moves))


def _hybrid(n_obs: int, n_act: int, cfg, seed: int) -> HybridTD3:
    return HybridTD3(n_obs, n_act, cfg.td3, cfg.hybrid, seed=seed, mask=action_mask(cfg.moves))


AGENTS: dict[str, AgentSpec] = {
    "td3": AgentSpec("td3", "TD3 on the plant (twin critics, delayed actor, target smoothing)", TD3Config, "td3",
                     _td3, actor_policy),
    "cql": AgentSpec("cql", "CQL on a dataset alone (TD3's twin critics with the conservative penalty; no plant "
                     "batch)", CQLConfig, "cql", _cql, actor_policy),
    "cql-td3": AgentSpec("cql-td3", "CQL on a dataset, then TD3 fine-tuning on the plant with the offline "
                         "transitions kept in the buffer", CQLConfig, "cql", _cql, actor_policy,
                         defaults={"start_steps": 0}),
    "hybrid": AgentSpec("hybrid", "the hybrid world-model TD3: lam * L_TD3 + (1 - lam) * L_WM through a frozen "
                        "world model, warmed up in it, then on the plant", HybridConfig, "hybrid", _hybrid,
                        actor_policy, defaults={"obs": "estimated", "start_steps": 0}),
}


def agent_spec(algo: str) -> AgentSpec:
    """The registered algorithm ``algo``; ValueError naming the choices otherwise."""
    if algo not in AGENTS:
        raise ValueError(f"unknown algorithm {algo!r} (choose {', '.join(AGENTS)})")
    return AGENTS[algo]
