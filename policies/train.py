"""Train an agent on the plant (pendata's vector environment) and write its checkpoint folder.

Episodes are whole batches, ``envs`` of them stepped together, each episode
on fresh batch seeds (from 1,000,000 up: disjoint from the default dataset's
seeds 1-100 and the evaluation seeds). The first ``start_steps`` transitions
use uniform random deviations; then the actor acts with Gaussian exploration
noise. The observation normaliser is fixed before learning, from recipe
batches. After training the agent is evaluated against the recipe on
held-out seeds by the evaluation protocol, and the card records it.

Resuming: the checkpoint folder keeps the training state (networks, targets,
optimisers, generators, replay buffer, the current episode's actions) beside
the policy, and an interrupted run leaves the state of its last finished
episode in ``.<out>.resume/``; ``resume=True`` continues either to a new step
budget exactly as one uninterrupted run would have (the plant is replayed to
the current step from the episode's seeds and actions: it is deterministic).
"""
from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from pendata import store
from pendata.card import to_yaml
from pendata.env import ENV_ACTIONS, OBS_SETS, PenSimVectorEnv
from pendata.parallel import set_threads

from .buffer import ReplayBuffer
from .checkpoint import has_state, read_state, rng_state, set_rng_state, write_state
from .cql import CQLConfig
from .evaluate import write_evaluation
from .hybrid import HybridConfig
from .networks import (
    ActorPolicy,
    PolicyConfig,
    PolicyError,
    action_mask,
    explore,
    normaliser,
    random_actions,
    save_policy,
)
from .registry import AGENTS, agent_spec
from .td3 import TD3Config

TRAIN_SEED0 = 1_000_000
#: batches stepped together at most (each is a plant in memory, and its share of the replay traffic)
MAX_ENVS = 1024
#: config fields a resumed run may change: the step budget and the seeds the card reports
RESUMABLE = ("steps", "eval_seeds", "threads")
#: the packages whose source a training run's result depends on (the simulator, the world models, the agents)
CODE_PACKAGES = ("pendata", "operators", "policies")


def code_fingerprint() -> str:
    """A short hash of the Python source of ``CODE_PACKAGES`` (``pendata.store.source_fingerprint``): the code a
    training run ran, recorded as its record's ``code``. Any edit changes it, comments included; a run whose
    fingerprint differs from today's may not be what today's code would train (RL training follows every bit)."""
    return store.source_fingerprint(*CODE_PACKAGES)


@dataclass(frozen=True)
class AgentConfig:
    """An agent training run; the fields with help text are ``policies train ALGO`` flags."""

    algo: str = "td3"
    obs: str = field(default="online", metadata={"help": "observation set: online, estimated, oracle"})
    steps: int = field(default=46_000, metadata={"help": "plant batch-steps (transitions) to train on; 46,000 is "
                                                         "5 episodes of 8 batches"})
    envs: int = field(default=8, metadata={"help": "batches stepped together (one episode)"})
    start_steps: int = field(default=9_200, metadata={"help": "initial transitions with uniform random actions"})
    updates_per_step: float = field(default=1.0, metadata={"help": "gradient updates per transition"})
    buffer: int = field(default=200_000, metadata={"help": "replay buffer capacity (transitions)"})
    seed: int = field(default=0, metadata={"help": "seed of the networks, the exploration and the sampling"})
    eval_seeds: tuple[int, ...] = field(default=(101, 102, 103),
                                        metadata={"help": "held-out seeds the card reports", "seeds": True})
    #: an agent that may move some inputs only (e.g. the sugar feed alone, where the data or a model cannot
    #: tell what the others do); the rest stay at the recipe in acting, exploring, imagining and the penalty
    moves: str = field(default="", metadata={
        "help": "inputs the agent moves, comma-separated from " + ",".join(ENV_ACTIONS)
                + " (default: all six); the others stay at the recipe"})
    #: small networks: a second thread costs more than it gives
    threads: int = field(default=1, metadata={"help": "torch threads"})
    td3: TD3Config = field(default_factory=TD3Config)
    #: the algorithm's own settings (None where the algorithm has none)
    cql: CQLConfig | None = None
    hybrid: HybridConfig | None = None

    def __post_init__(self) -> None:
        if self.algo not in AGENTS:
            raise ValueError(f"unknown algorithm {self.algo!r} (choose {', '.join(AGENTS)})")
        spec = AGENTS[self.algo]
        if spec.config_field != "td3" and getattr(self, spec.config_field) is None:
            object.__setattr__(self, spec.config_field, spec.config())
        for name in ("steps", "envs", "buffer", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1 (got {getattr(self, name)})")
        if self.start_steps < 0 or self.updates_per_step < 0:
            raise ValueError("start_steps and updates_per_step must not be negative")
        if self.envs > MAX_ENVS:
            raise ValueError(f"envs must be at most {MAX_ENVS} (got {self.envs})")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in 0 .. 2^32 - 1 (got {self.seed})")
        if not isinstance(self.moves, str):
            raise ValueError(f"moves must be comma-separated input names (got {self.moves!r})")
        mask = action_mask(self.moves)          # ValueError naming the choices
        # one spelling per set of moves (the env's order; all six is the default's empty string)
        moved = [a for a, m in zip(ENV_ACTIONS, mask.tolist()) if m]
        object.__setattr__(self, "moves", "" if len(moved) == len(ENV_ACTIONS) else ",".join(moved))

    def moved(self) -> tuple[str, ...]:
        """The inputs the agent moves (empty: all of them)."""
        return tuple(self.moves.split(",")) if self.moves else ()

    @classmethod
    def from_dict(cls, d: dict) -> AgentConfig:
        """The config ``asdict`` wrote (a checkpoint's ``training``), nested configs rebuilt."""
        d = {k: v for k, v in d.items() if k in {f.name for f in fields(cls)}}
        d["eval_seeds"] = tuple(d.get("eval_seeds", ()))
        d["td3"] = TD3Config(**d.get("td3", {}))
        for name, kind in (("cql", CQLConfig), ("hybrid", HybridConfig)):
            d[name] = kind(**d[name]) if d.get(name) is not None else None
        return cls(**d)


def resume_folder(out: Path) -> Path:
    """Where an unfinished run keeps the state of its last finished episode."""
    return out.parent / f".{out.name}.resume"


@dataclass
class _Progress:
    """The training loop's own state (the learner's and the buffer's are theirs)."""

    done_steps: int = 0
    episode: int = 0                       # episodes started
    debt: float = 0.0                      # gradient updates owed
    returns: list = field(default_factory=list)      # mean batch yield of each finished episode
    losses: list = field(default_factory=list)       # the last critic losses (for the log)
    ep_actions: list = field(default_factory=list)   # the open episode's actions, to replay the plant
    seconds: float = 0.0
    offline_updates: int = 0               # updates of the offline stage done (cql, cql-td3)
    batch_yields: list = field(default_factory=list)  # every finished episode's batch yields (kg)


def _save_state(folder: Path, cfg: AgentConfig, pcfg: PolicyConfig, agent, buf: ReplayBuffer,
                rng: np.random.Generator, prog: _Progress) -> None:
    tensors, meta = agent.training_state()
    bt, bm = buf.state()
    tensors.update(bt)
    if prog.ep_actions:
        tensors["episode_actions"] = torch.from_numpy(np.stack(prog.ep_actions))
    meta = {"agent": meta, "buffer": bm, "rng": rng_state(rng), "config": asdict(cfg),
            "policy_config": pcfg.to_json(),
            "progress": {"done_steps": prog.done_steps, "episode": prog.episode, "debt": prog.debt,
                         "returns": prog.returns, "losses": prog.losses[-200:], "seconds": prog.seconds,
                         "episode_steps": len(prog.ep_actions), "offline_updates": prog.offline_updates,
                         "batch_yields": prog.batch_yields}}
    write_state(folder, tensors, meta)


def _check_resumable(saved: AgentConfig, cfg: AgentConfig, done_steps: int) -> None:
    a, b = asdict(saved), asdict(cfg)
    differ = [k for k in a if k not in RESUMABLE and a[k] != b[k]]
    if differ:
        raise PolicyError(f"--resume: the run was trained with other settings ({', '.join(differ)})")
    if cfg.steps <= done_steps:
        raise PolicyError(f"--resume: the run has already taken {done_steps:,} steps (asked for {cfg.steps:,}; "
                          "give a larger --steps)")


def resumed_config(out: str | Path) -> AgentConfig:
    """The training config of the run a ``resume`` would continue (PolicyError when there is none)."""
    _, meta = read_state(_resume_source(Path(out)), PolicyError)
    return AgentConfig.from_dict(meta["config"])


def _resume_source(out: Path) -> Path:
    partial = resume_folder(out)
    if has_state(partial):
        return partial                     # an interrupted run: newer than any finished folder
    if has_state(out):
        return out
    raise PolicyError(f"--resume: {out} holds no training state (nor {partial.name} beside it)")


def _prepare_out(out: Path, resume: bool, cfg: AgentConfig):
    """Check --out (and --resume's state) before any work; return the saved state or None."""
    partial = resume_folder(out)
    saved = None
    if resume:
        src = _resume_source(out)
        saved = read_state(src, PolicyError)
        _check_resumable(AgentConfig.from_dict(saved[1]["config"]), cfg, saved[1]["progress"]["done_steps"])
    else:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise PolicyError(f"--out {out}: exists and is not an empty folder")
        if partial.exists():
            raise PolicyError(f"--out {out}: an interrupted run left {partial}; continue it with --resume "
                              "or delete it")
    try:                                   # fail now, not after training, if the checkpoint cannot be written
        store.check_writable(out, folder=True)
    except store.StoreError as exc:
        raise PolicyError(f"--out {exc}") from None
    return saved


def offline_transitions(cfg: AgentConfig):
    """The dataset's transitions in the env's encoding for this run's observation set (CQL's data)."""
    import pendata

    obs = "oracle" if cfg.cql.model else cfg.obs          # COMBO reads the world model's states from the data's
    try:
        tr = pendata.transitions(cfg.cql.dataset, split="train", obs=obs,
                                 root=Path(cfg.cql.root) if cfg.cql.root else None)
    except (store.StoreError, ValueError, KeyError) as exc:
        raise PolicyError(f"--dataset {cfg.cql.dataset}: {' '.join(str(exc).split())}") from None
    if tuple(tr.obs_names) != tuple(OBS_SETS[obs]):
        raise PolicyError(f"--dataset {cfg.cql.dataset}: its observations are not the env's {obs!r} set")
    return tr.select(~tr.clipped_step) if cfg.cql.drop_clipped else tr


def _cql_init(cfg: AgentConfig):
    """The training state of the cql run ``cfg.cql.init`` names, checked to be this run's offline stage."""
    folder = Path(cfg.cql.init)
    tensors, meta = read_state(folder, PolicyError)
    other = AgentConfig.from_dict(meta["config"])
    same = ("obs", "seed", "buffer", "threads", "moves")
    mine, theirs = asdict(cfg), asdict(other)
    offline_keys = [k for k in asdict(cfg.cql) if k not in ("init", "online_alpha", "offline_ratio")]
    differ = [k for k in same if mine[k] != theirs[k]] + [k for k in ("td3",) if mine[k] != theirs[k]]
    differ += [f"cql.{k}" for k in offline_keys if other.cql is None or mine["cql"][k] != theirs["cql"][k]]
    if other.algo != "cql" or differ:
        raise PolicyError(f"--init {folder}: not the offline stage of this run ({other.algo}"
                          + (f"; differs in {', '.join(differ)}" if differ else "") + ")")
    return tensors, meta


def train_agent(cfg: AgentConfig, out: str | Path, log: Callable[[str], None] = print,
                progress: bool = False, resume: bool = False,
                on_offline_update: Callable[[int, ActorPolicy], None] | None = None) -> tuple[Path, dict]:
    """Train, evaluate against the recipe on ``eval_seeds``, write the checkpoint; return (folder, record).

    ``on_offline_update(updates_done, policy)``, if given, is called after each offline update with the
    live actor's policy (e.g. to evaluate snapshots, ``scripts/ablate_cql.py``); it must not train it.

    td3: online on the plant. cql: offline on a dataset only (no plant batch). cql-td3: the same
    offline stage, then online TD3 fine-tuning with the offline transitions kept in the buffer.
    hybrid: see ``policies.hybrid.train_hybrid``.
    """
    from .evaluate import recipe_run, run_policy, versus

    if cfg.algo == "hybrid":
        from .hybrid import train_hybrid

        return train_hybrid(cfg, out, log=log, progress=progress, resume=resume)
    out = Path(out)
    partial = resume_folder(out)
    saved = _prepare_out(out, resume, cfg)
    offline = cfg.algo in ("cql", "cql-td3")
    data = offline_transitions(cfg) if offline else None
    set_threads(cfg.threads)
    rng = np.random.default_rng([cfg.seed, 7])
    env = PenSimVectorEnv(cfg.envs, obs=cfg.obs)
    n_act = len(ENV_ACTIONS)
    spec = agent_spec(cfg.algo)

    combo = None
    if offline and cfg.cql.model:          # COMBO: the world model's view and its rollouts (policies.combo)
        from .combo import ModelRollouts

        combo = ModelRollouts(cfg.cql, cfg.obs, env.recipe, env.dt_h, cfg.td3.gamma, cfg.td3.reward_scale,
                              data.source)
    init = _cql_init(cfg) if saved is None and cfg.algo == "cql-td3" and cfg.cql.init else None
    if saved is not None:
        pcfg = replace(PolicyConfig.from_json(saved[1]["policy_config"]), training=asdict(cfg))
    elif init is not None:                 # the offline stage of a cql run: its normaliser and networks
        pcfg = replace(PolicyConfig.from_json(init[1]["policy_config"]), algo=cfg.algo, training=asdict(cfg))
    elif combo is not None:                # the world model's view: its channels and statistics
        v = combo.view
        pcfg = PolicyConfig(algo=cfg.algo, obs=cfg.obs, obs_names=tuple(env.obs_names), n_act=n_act,
                            hidden=cfg.td3.hidden, obs_mean=tuple(map(float, v.mean)),
                            obs_std=tuple(map(float, v.std)), training=asdict(cfg), inputs=v.names,
                            moves=cfg.moved())
    elif offline:                          # the normaliser, fixed from the data itself: no plant batch
        mean, std = normaliser(data.observations)
        pcfg = PolicyConfig(algo=cfg.algo, obs=cfg.obs, obs_names=tuple(env.obs_names), n_act=n_act,
                            hidden=cfg.td3.hidden, obs_mean=mean, obs_std=std, training=asdict(cfg),
                            moves=cfg.moved())
    else:                                  # the normaliser, fixed from one round of recipe batches
        o, _ = env.reset(seed=[TRAIN_SEED0 - 1 - i for i in range(cfg.envs)])
        seen = [o]
        while not env.done:
            o, *_ = env.step(np.zeros((cfg.envs, n_act), np.float32))
            seen.append(o)
        mean, std = normaliser(np.concatenate(seen))
        pcfg = PolicyConfig(algo=cfg.algo, obs=cfg.obs, obs_names=tuple(env.obs_names), n_act=n_act,
                            hidden=cfg.td3.hidden, obs_mean=mean, obs_std=std, training=asdict(cfg),
                            moves=cfg.moved())
    n_obs = len(pcfg.obs_mean)
    agent = spec.make(n_obs, n_act, cfg, cfg.seed)
    policy = ActorPolicy(pcfg, agent.actor)
    buf = ReplayBuffer(n_obs, n_act, cfg.buffer)
    off_buf = None
    if offline:
        off_buf = ReplayBuffer(n_obs, n_act, len(data.rewards))
        nrm = lambda x: policy.normalise(x).numpy()
        o, o2 = combo.real(data) if combo is not None else (nrm(data.observations), nrm(data.next_observations))
        off_buf.add_arrays(o, data.actions, data.rewards, o2, data.terminations.astype(np.float32))
    prog = _Progress()
    offline_record = {}
    if init is not None:                   # exactly where the cql run's offline stage ended
        agent.load_training_state(init[0], init[1]["agent"])
        set_rng_state(rng, init[1]["rng"])
        prog.offline_updates = cfg.cql.updates
        prog.seconds = init[1]["progress"]["seconds"]
        done = json.loads((Path(cfg.cql.init) / "config.json").read_text())["training"]["record"]
        offline_record = {k: v for k, v in done.items() if k.startswith("offline_") or k == "clipped_actions"}
        offline_record["offline_from"] = str(cfg.cql.init)
    if saved is not None:
        tensors, meta = saved
        agent.load_training_state(tensors, meta["agent"])
        buf.load_state(tensors, meta["buffer"])
        set_rng_state(rng, meta["rng"])
        p = meta["progress"]
        prog = _Progress(p["done_steps"], p["episode"], p["debt"], list(p["returns"]), list(p["losses"]),
                         list(tensors["episode_actions"].numpy()) if p["episode_steps"] else [], p["seconds"],
                         p.get("offline_updates", 0), [list(b) for b in p.get("batch_yields", [])])
        log(f"resuming at {prog.done_steps:,} steps ({len(prog.returns)} episodes done, "
            f"{agent.updates:,} updates)")

    t0 = time.perf_counter() - prog.seconds
    if offline and prog.offline_updates < cfg.cql.updates:      # the offline stage: the dataset alone
        n_model = int(round(cfg.cql.model_ratio * cfg.td3.batch_size)) if combo is not None else 0
        agent.split = cfg.td3.batch_size - n_model if n_model else 0      # the data's rows lead each mini-batch
        for i in range(prog.offline_updates, cfg.cql.updates):
            if n_model:
                if i % cfg.cql.rollout_every == 0:
                    r = combo.rollout(agent.actor, cfg.td3.exploration_noise, rng)
                    if i == 0 or (i // cfg.cql.rollout_every) % 5 == 0:
                        log(f"model rollouts, round {combo.rounds}: {r['transitions']:,} transitions, mean "
                            f"imagined reward {r['mean_reward_kg']:.3f} kg/step")
                parts = (off_buf.sample(agent.split, rng), combo.buffer.sample(n_model, rng))
                info = agent.update(tuple(torch.cat(x) for x in zip(*parts)))
            else:
                info = agent.update(off_buf.sample(cfg.td3.batch_size, rng))
            prog.losses.append(info["critic_loss"])
            if (i + 1) % max(1, cfg.cql.updates // 10) == 0:
                log(f"offline update {i + 1:,}/{cfg.cql.updates:,}: critic loss {np.mean(prog.losses[-200:]):.4g}, "
                    f"CQL penalty {agent.last_penalty:.4g}"
                    + (f", alpha {agent.last_alpha:.3g}" if getattr(agent, "lagrange", False) else "")
                    + (f", entropy temperature {agent.last_temp:.3g}" if getattr(agent, "soft", False) else ""))
            del prog.losses[:-200]
            if on_offline_update is not None:
                on_offline_update(i + 1, policy)
        prog.offline_updates = cfg.cql.updates
        offline_record = {"offline_updates": cfg.cql.updates, "offline_seconds": time.perf_counter() - t0,
                          "offline_transitions": int(len(data.rewards)), "offline_dataset": data.source,
                          "clipped_actions": data.clipped,
                          "offline_dropped_clipped": data.clipped_steps if cfg.cql.drop_clipped else 0}
        if combo is not None:
            offline_record["offline_model"] = {"name": cfg.cql.model, "family": combo.model.config.family,
                                               "dataset": dict(combo.model.config.dataset), "rounds": combo.rounds,
                                               "imagined_transitions": combo.steps,
                                               "model_steps": combo.imag.model_steps}
    if offline:                            # online fine-tuning is TD3's (unless asked otherwise)
        agent.split = 0
        agent.alpha, agent.target_noise, agent.soft = cfg.cql.online_alpha, cfg.td3.policy_noise, False
    online_steps = 0 if cfg.algo == "cql" else cfg.steps

    def sample():
        if off_buf is None:
            return buf.sample(cfg.td3.batch_size, rng)
        n_off = int(round(cfg.cql.offline_ratio * cfg.td3.batch_size)) if buf.size else cfg.td3.batch_size
        parts = [off_buf.sample(n_off, rng)] if n_off else []
        if n_off < cfg.td3.batch_size:
            parts.append(buf.sample(cfg.td3.batch_size - n_off, rng))
        return tuple(torch.cat(x) for x in zip(*parts))

    bar = None
    if progress and online_steps:
        from tqdm import tqdm

        bar = tqdm(total=online_steps, initial=prog.done_steps, unit="step", desc=cfg.algo)
    open_return = None
    while prog.done_steps < online_steps:
        seeds = [TRAIN_SEED0 + (prog.episode if not prog.ep_actions else prog.episode - 1) * cfg.envs + i
                 for i in range(cfg.envs)]
        o, _ = env.reset(seed=seeds)
        ep_ret = np.zeros(cfg.envs)
        alive = np.ones(cfg.envs, dtype=bool)     # a failed batch ends early: no transitions after its end
        if prog.ep_actions:                       # a resumed episode: replay the plant to where it stopped
            for a in prog.ep_actions:
                o, r, term, _, _ = env.step(a)
                ep_ret += r * alive
                alive &= ~term
        else:
            prog.episode += 1
        while not env.done and prog.done_steps < online_steps:
            if prog.done_steps < cfg.start_steps:
                a = random_actions(agent.actor, cfg.envs, rng)
            else:
                with torch.no_grad():
                    a = agent.actor(policy.normalise(o)).numpy()
                a = explore(agent.actor, a, cfg.td3.exploration_noise, rng)
            prog.ep_actions.append(a)
            o2, r, term, _, _ = env.step(a)
            n_o, n_o2 = policy.normalise(o).numpy(), policy.normalise(o2).numpy()
            buf.add(n_o[alive], a[alive], r[alive], n_o2[alive], term[alive].astype(np.float32))
            ep_ret += r * alive
            alive &= ~term
            o = o2
            prog.done_steps += cfg.envs
            if bar is not None:
                bar.update(cfg.envs)
            if prog.done_steps >= cfg.start_steps and (buf.size >= cfg.td3.batch_size or off_buf is not None):
                prog.debt += cfg.envs * cfg.updates_per_step
                while prog.debt >= 1.0:
                    info = agent.update(sample())
                    prog.losses.append(info["critic_loss"])
                    prog.debt -= 1.0
                del prog.losses[:-200]
        ended = env.done
        if ended:
            prog.returns.append(float(ep_ret.mean()))
            prog.batch_yields.append(ep_ret.tolist())
            prog.ep_actions = []
        else:
            open_return = float(ep_ret.mean())
        log(f"episode {prog.episode - 1}{'' if ended else ' (to the step budget)'}: mean batch yield "
            f"{ep_ret.mean():.1f} kg over {cfg.envs} batches, {prog.done_steps:,} steps, {agent.updates:,} updates"
            + (f", critic loss {np.mean(prog.losses):.4g}" if prog.losses else " (random actions, no update yet)"))
        if ended and prog.done_steps < online_steps:       # a resumable point: the state of a finished episode
            prog.seconds = time.perf_counter() - t0
            with store.atomic_folder(partial, replace=True) as tmp:
                _save_state(tmp, cfg, pcfg, agent, buf, rng, prog)
    if bar is not None:
        bar.close()
    prog.seconds = train_s = time.perf_counter() - t0
    seeds = list(cfg.eval_seeds)
    ev = run_policy(policy, seeds, obs=cfg.obs)
    rec = recipe_run(seeds)
    returns = prog.returns + ([open_return] if open_return is not None else [])
    record = {"train_seconds": train_s, "plant_steps": prog.done_steps, "episodes": prog.episode,
              "updates": agent.updates, "episode_mean_yield_kg": returns, "eval_seeds": seeds,
              "eval_yield_kg": ev["summary"]["yield_kg"]["mean"],
              "recipe_yield_kg": rec["summary"]["yield_kg"]["mean"], "versus_recipe": versus(ev, rec),
              "eval_summary": ev["summary"], "constraint_violations": ev["summary"]["constraint_violations"]["mean"],
              "batch_yields_kg": prog.batch_yields, **offline_record, "code": code_fingerprint()}
    pcfg = PolicyConfig(**{**asdict(pcfg), "training": {**asdict(cfg), "record": record}})
    def extra(tmp: Path) -> None:
        _save_state(tmp, cfg, pcfg, agent, buf, rng, prog)
        write_evaluation(tmp, ev)

    folder = save_policy(out, pcfg, agent.modules(), policy_card(out.name, pcfg, record), extra=extra,
                         replace=resume)
    shutil.rmtree(partial, ignore_errors=True)
    return folder, record


def policy_card(name: str, config: PolicyConfig, record: dict) -> str:
    """A policy's card: YAML front matter (model-index) and the figures of its training run, all from ``record``."""
    v = record["versus_recipe"]
    t = config.training
    lineage = {}
    if record.get("offline_dataset"):
        lineage["dataset"] = {k: record["offline_dataset"].get(k) for k in ("id", "fingerprint")}
    if record.get("world_model") or record.get("offline_model"):     # the hybrid's, or COMBO's
        wm = record.get("world_model") or record["offline_model"]
        lineage["world_model"] = {"name": wm["name"], "family": wm["family"], "dataset": wm["dataset"]}
    front = {
        "library_name": "pendata",
        "license": "mit",
        "tags": ["reinforcement-learning", "process-control", "indpensim", config.algo],
        "pendata": {"kind": "policy", "algo": config.algo, "obs": config.obs, **lineage},
        "model-index": [{"name": name, "results": [{
            "task": {"type": "batch-control", "name": "IndPenSim fed-batch penicillin yield"},
            "dataset": {"type": "pendata/PenSim-v0", "name": "held-out seeds " + ",".join(map(str, record["eval_seeds"]))},
            "metrics": [{"type": "yield_kg", "value": round(record["eval_yield_kg"], 2)},
                        {"type": "gain_vs_recipe_kg", "value": round(v["gain_kg"], 2)}]}]}],
    }
    lines = [f"# {name}", "",
             f"A {config.algo.upper()} agent for IndPenSim (`policies train {config.algo}`), observations "
             f"`{config.obs}` ({len(config.obs_names)} channels), actions: deviations in [-1, 1] of "
             + ", ".join(config.moves or ENV_ACTIONS) + " (±10 % of the recipe)"
             + (f"; {', '.join(held)} held at the recipe (`--moves`)"
                if (held := [a for a in ENV_ACTIONS if config.moves and a not in config.moves]) else "") + ".", "",
             *([f"Offline data: `{lineage['dataset']['id']}` (fingerprint `{lineage['dataset']['fingerprint']}`), "
                f"{record['offline_transitions']:,} transitions, {record['offline_updates']:,} offline updates; actions "
                "the encoding could not reproduce (clipped): "
                + (", ".join(f"{k} {v:,}" for k, v in record.get("clipped_actions", {}).items() if v) or "none")
                + (f"; the {record['offline_dropped_clipped']:,} transitions with one left out (`--drop-clipped`)"
                   if record.get("offline_dropped_clipped") else "")
                + ".", ""] if "dataset" in lineage else []),
             *([f"Actor: SAC's tanh-Gaussian (CQL as its paper and d3rlpy build it: entropy temperature learned, "
                f"the penalty's proposals its own samples), deployed by its mean; gamma {t['td3']['gamma']}, "
                f"alpha {t['cql']['alpha']}" + (f" under CQL-Lagrange to gap {t['cql']['target_gap']}"
                                                if t["cql"].get("target_gap") else "") + ".", ""]
               if (t.get("cql") or {}).get("actor") == "gaussian" else []),
             *([f"World model: `{lineage['world_model']['name']}` ({lineage['world_model']['family']}), trained on "
                f"`{lineage['world_model']['dataset'].get('id')}` (fingerprint "
                f"`{lineage['world_model']['dataset'].get('fingerprint')}`)"
                + (f"; COMBO (`--model`): {m['rounds']} rounds of {t['cql']['rollout_starts']:,} rollouts of "
                   f"{t['cql']['rollout_length']} steps from the data's states, {m['imagined_transitions']:,} "
                   f"imagined transitions, {t['cql']['model_ratio']:.0%} of each offline mini-batch; the actor reads "
                   "the time and the model's state channels (on the plant from this observation set)"
                   if (m := record.get("offline_model")) else "") + ".", ""] if "world_model" in lineage else []),
             "## Training", "",
             (f"- {record['plant_steps']:,} plant batch-steps ({record['episodes']} episodes of {t['envs']} batches), "
              if record["plant_steps"] else "- No plant batch: ")
             + f"{record['updates']:,} gradient updates, {record['train_seconds']:.0f} s; seed {t['seed']}"
             + (f"; code `{record['code']}` (`policies.train.code_fingerprint`)." if record.get("code") else "."),
             *(["- Mean batch yield per episode (kg): " + ", ".join(f"{x:.0f}" for x in record["episode_mean_yield_kg"])
                + "."] if record["episode_mean_yield_kg"] else []),
             *([f"- The deployed actor is the snapshot `{sel['chosen']}`, the one the world model rated best "
                f"(penalised imagined gain over the recipe on {sel['windows']['n']} logged windows of its training "
                "data, kg: " + ", ".join(f"{n} {g:+.0f}" for n, g in zip(sel["snapshots"], sel["gain_kg"]))
                + ")" + "".join(f"; the judge `{j}` (on its own training data's windows): "
                                + ", ".join(f"{g:+.0f}" for g in gains) for j, gains in sel.get("judges", {}).items())
                + (", the kept snapshot the one whose lowest rating is highest" if sel.get("judges") else "")
                + f"; the last actor gave {sel['last_eval_yield_kg']:.1f} kg on the evaluation seeds."]
               if (sel := record.get("selection")) else []), "",
             "## Evaluation (`policies evaluate` protocol)", "",
             f"Seeds {', '.join(map(str, record['eval_seeds']))}: mean yield {record['eval_yield_kg']:.1f} kg against "
             f"the recipe's {record['recipe_yield_kg']:.1f} kg, {v['gain_kg']:+.1f} ± {v['gain_std_kg']:.1f} kg "
             f"({v['gain_pct']:+.2f} %), better on {v['wins']}/{v['n']} seeds; "
             f"{record['constraint_violations']:.0f} constraint violations per batch.", "",
             "Every figure here is written by the training run.", ""]
    return "---\n" + to_yaml(front) + "\n---\n\n" + "\n".join(lines)
