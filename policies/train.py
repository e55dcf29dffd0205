"""Train an agent on the plant (pendata's vector environment) and write its checkpoint folder.

Episodes are whole batches, ``envs`` of them stepped together, each episode
on fresh batch seeds (from 1,000,000 up: disjoint from the default dataset's
seeds 1-100 and the evaluation seeds). The first ``start_steps`` transitions
use uniform random deviations; then the actor acts with Gaussian exploration
noise. The observation normaliser is fixed before learning, from recipe
batches. After training the agent is evaluated against the recipe on
held-out seeds by the evaluation protocol, and the card records it.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from pendata import store
from pendata.env import ACTIONS, PenSimVectorEnv

from .buffer import ReplayBuffer
from .networks import ActorPolicy, PolicyConfig, PolicyError, normaliser, save_policy
from .td3 import TD3, TD3Config

ALGOS = ("td3",)
TRAIN_SEED0 = 1_000_000
#: batches stepped together at most (each is a plant in memory, and its share of the replay traffic)
MAX_ENVS = 1024


@dataclass(frozen=True)
class AgentConfig:
    """An agent training run; CLI flags map onto these fields."""

    algo: str = "td3"
    obs: str = "online"
    steps: int = 46_000                 # plant batch-steps (transitions): 5 episodes of 8 batches
    envs: int = 8
    start_steps: int = 9_200            # the first episode acts at random
    updates_per_step: float = 1.0
    buffer: int = 200_000
    seed: int = 0
    eval_seeds: tuple[int, ...] = (101, 102, 103)
    threads: int = 1                    # small networks: a second thread costs more than it gives
    td3: TD3Config = field(default_factory=TD3Config)

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"unknown algorithm {self.algo!r} (choose {', '.join(ALGOS)})")
        for name in ("steps", "envs", "buffer", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1 (got {getattr(self, name)})")
        if self.start_steps < 0 or self.updates_per_step < 0:
            raise ValueError("start_steps and updates_per_step must not be negative")
        if self.envs > MAX_ENVS:
            raise ValueError(f"envs must be at most {MAX_ENVS} (got {self.envs})")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in 0 .. 2^32 - 1 (got {self.seed})")


def train_agent(cfg: AgentConfig, out: str | Path, log: Callable[[str], None] = print,
                progress: bool = False) -> tuple[Path, dict]:
    """Train, evaluate against the recipe on ``eval_seeds``, write the checkpoint; return (folder, record)."""
    from .baselines import RecipePolicy
    from .evaluate import run_policy, versus

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise PolicyError(f"--out {out}: exists and is not an empty folder")
    try:                                   # fail now, not after training, if the checkpoint cannot be written
        store.check_writable(out, folder=True)
    except store.StoreError as exc:
        raise PolicyError(f"--out {exc}") from None
    torch.set_num_threads(cfg.threads)
    rng = np.random.default_rng([cfg.seed, 7])
    env = PenSimVectorEnv(cfg.envs, obs=cfg.obs)
    n_act = len(ACTIONS)

    # the normaliser, fixed from one round of recipe batches
    o, _ = env.reset(seed=[TRAIN_SEED0 - 1 - i for i in range(cfg.envs)])
    seen = [o]
    while not env._b.done:
        o, *_ = env.step(np.zeros((cfg.envs, n_act), np.float32))
        seen.append(o)
    mean, std = normaliser(np.concatenate(seen))
    pcfg = PolicyConfig(algo=cfg.algo, obs=cfg.obs, obs_names=tuple(env._b.obs_names), n_act=n_act,
                        hidden=cfg.td3.hidden, obs_mean=mean, obs_std=std, training=asdict(cfg))
    agent = TD3(len(mean), n_act, cfg.td3, seed=cfg.seed)
    policy = ActorPolicy(pcfg, agent.actor)
    buf = ReplayBuffer(len(mean), n_act, cfg.buffer)

    t0, done_steps, episode, debt = time.perf_counter(), 0, 0, 0.0
    returns, losses = [], []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, unit="step", desc=cfg.algo)
    while done_steps < cfg.steps:
        seeds = [TRAIN_SEED0 + episode * cfg.envs + i for i in range(cfg.envs)]
        o, _ = env.reset(seed=seeds)
        ep_ret = np.zeros(cfg.envs)
        alive = np.ones(cfg.envs, dtype=bool)     # a failed batch ends early: no transitions after its end
        while not env._b.done and done_steps < cfg.steps:
            if done_steps < cfg.start_steps:
                a = rng.uniform(-1.0, 1.0, (cfg.envs, n_act)).astype(np.float32)
            else:
                with torch.no_grad():
                    a = agent.actor(policy.normalise(o)).numpy()
                a = np.clip(a + cfg.td3.exploration_noise * rng.standard_normal(a.shape), -1, 1).astype(np.float32)
            o2, r, term, _, _ = env.step(a)
            n_o, n_o2 = policy.normalise(o).numpy(), policy.normalise(o2).numpy()
            buf.add(n_o[alive], a[alive], r[alive], n_o2[alive], term[alive].astype(np.float32))
            ep_ret += r * alive
            alive &= ~term
            o = o2
            done_steps += cfg.envs
            if bar is not None:
                bar.update(cfg.envs)
            if done_steps >= cfg.start_steps and buf.size >= cfg.td3.batch_size:
                debt += cfg.envs * cfg.updates_per_step
                while debt >= 1.0:
                    info = agent.update(buf.sample(cfg.td3.batch_size, rng))
                    losses.append(info["critic_loss"])
                    debt -= 1.0
        returns.append(float(ep_ret.mean()))
        log(f"episode {episode}: mean batch yield {ep_ret.mean():.1f} kg over {cfg.envs} batches, "
            f"{done_steps:,} steps, {agent.updates:,} updates"
            + (f", critic loss {np.mean(losses[-200:]):.4g}" if losses else " (random actions, no update yet)"))
        episode += 1
    if bar is not None:
        bar.close()
    train_s = time.perf_counter() - t0
    seeds = list(cfg.eval_seeds)
    ev = run_policy(policy, seeds, obs=cfg.obs)
    rec = run_policy(RecipePolicy(), seeds, obs=cfg.obs)
    record = {"train_seconds": train_s, "plant_steps": done_steps, "episodes": episode, "updates": agent.updates,
              "episode_mean_yield_kg": returns, "eval_seeds": seeds,
              "eval_yield_kg": ev["summary"]["yield_kg"]["mean"],
              "recipe_yield_kg": rec["summary"]["yield_kg"]["mean"], "versus_recipe": versus(ev, rec),
              "eval_summary": ev["summary"], "constraint_violations": ev["summary"]["constraint_violations"]["mean"]}
    pcfg = PolicyConfig(**{**asdict(pcfg), "training": {**asdict(cfg), "record": record}})
    folder = save_policy(out, pcfg, agent.modules(), policy_card(out.name, pcfg, record))
    return folder, record


def policy_card(name: str, config: PolicyConfig, record: dict) -> str:
    """A policy's card: YAML front matter (model-index) and the figures of its training run, all from ``record``."""
    v = record["versus_recipe"]
    t = config.training
    yaml = "\n".join([
        "---", "library_name: pendata", "tags: [reinforcement-learning, process-control, indpensim, "
        f"{config.algo}]", "model-index:", f"- name: {name}", "  results:", "  - task: {type: batch-control, "
        "name: IndPenSim fed-batch penicillin yield}", "    dataset: {type: pendata/PenSim-v0, name: held-out seeds "
        + ",".join(map(str, record["eval_seeds"])) + "}", "    metrics:",
        f"    - {{type: yield_kg, value: {record['eval_yield_kg']:.2f}}}",
        f"    - {{type: gain_vs_recipe_kg, value: {v['gain_kg']:.2f}}}", "---", ""])
    lines = [f"# {name}", "",
             f"A {config.algo.upper()} agent for IndPenSim (`policies train {config.algo}`), observations "
             f"`{config.obs}` ({len(config.obs_names)} channels), actions: deviations in [-1, 1] of "
             + ", ".join(ACTIONS) + " (±10 % of the recipe).", "",
             "## Training", "",
             f"- {record['plant_steps']:,} plant batch-steps ({record['episodes']} episodes of {t['envs']} batches), "
             f"{record['updates']:,} gradient updates, {record['train_seconds']:.0f} s; seed {t['seed']}.",
             "- Mean batch yield per episode (kg): " + ", ".join(f"{x:.0f}" for x in record["episode_mean_yield_kg"])
             + ".", "",
             "## Evaluation (`policies evaluate` protocol)", "",
             f"Seeds {', '.join(map(str, record['eval_seeds']))}: mean yield {record['eval_yield_kg']:.1f} kg against "
             f"the recipe's {record['recipe_yield_kg']:.1f} kg, {v['gain_kg']:+.1f} ± {v['gain_std_kg']:.1f} kg "
             f"({v['gain_pct']:+.2f} %), better on {v['wins']}/{v['n']} seeds; "
             f"{record['constraint_violations']:.0f} constraint violations per batch.", "",
             "Every figure here is written by the training run.", ""]
    return yaml + "\n".join(lines)
