"""The method's comparison: TD3, CQL, CQL -> TD3, the hybrid world-model TD3 (FNO, MLP) and its ablations.

Every method trains under several seeds with the same online plant budget
(``--online-batches`` plant batches, ``--envs`` stepped together per episode,
on the same fresh training seeds from 1,000,000 up), then its final policy is
evaluated by one protocol (``policies.evaluate.run_policy``) on the held-out
seeds (default 101-120; never tuned on). Reference rows on the same seeds:
the recipe, a fixed +10 % sugar feed, the perfect-model MPC and the MPC over
the FNO. Writes ``results/agents-v3/``: ``results.json``, ``README.md`` (the
tables, written here), ``learning_curves.png``.

Per method: the learning curve (the yield of every online plant batch, mean
and std over training seeds, against the recipe's and the perfect-model
MPC's yields on the same training seeds); the first online batch's gain over
the recipe and the lowest of the first five (the dip); the plant batches until
an episode's mean gain reaches the recipe's and the MPC's; the cumulative
regret against the perfect-model MPC over the budget; the final policy's
yield, final P, X/P tracking metrics and constraint and viscosity counts on
the held-out seeds; wall time and gradient updates. Paired differences of
the final policies' yields, hybrid-fno against every other method, by
held-out seed, with 95 % t-intervals.

Each (method, seed) run is cached under ``--work`` by a hash of its config,
so an interrupted comparison continues where it stopped and a rerun with the
same settings trains nothing. A run records the code that trained it
(``policies.train.code_fingerprint``); one cached under other code is trained
again (RL training follows every bit of it), unless ``--keep-stale``: then the
README names the runs other code trained. ``--backend ray [--address ...]`` runs the
independent runs (and the reference rows) as Ray tasks, cql-td3 after the
cql runs it starts from; results are those of the local run. ``--reuse
RESULTS_JSON`` takes the methods an earlier comparison already ran with the
same config (dataset roots aside), training seeds, held-out seeds and
reference rows from its results.json instead of training them again
(results/agents-v2 and -v3 took cql and cql-td3 from results/agents-cql-v1 so); the
targeted hybrids are always run.

A ``--methods`` entry ``METHOD:field=value[:field=value]`` is a hybrid's
variant with those numeric ``HybridConfig`` fields changed (e.g.
``hybrid-fno:penalty=0.25``), a row of its own, paired against hybrid-fno.
``--dev-seeds 201-220`` also evaluates every final policy on development
seeds, apart from the held-out ones: the README's development table is where
a setting is chosen (it names the best of hybrid-fno and the methods that
differ from it only in hybrid settings), the held-out table where it is
reported (results/hybrid-penalty-dev-v1 chose the MOPO coefficient so).

The defaults are results/agents-v3's settings: 10 plant batches, 2 per
episode; the hybrids over the zoo's ``fno-pensim-v6`` and ``mlp-pensim-v4``
(H = 5, 32 start points, 16 warm-up batches, MOPO penalty 0.25, the one the
development seeds chose in results/hybrid-penalty-dev-v1; results/agents-v2
ran 1.0); cql and cql-td3 d3rlpy's CQL
(``--cql-settings d3rlpy``) for 15,000 updates on
``pensim/indpensim-excite-env``, the env plant's dataset the world models were
trained on (``pendata generate --batches 1000 --strategy mix-excite --plant env
--seed 5 --name indpensim-excite-env --out DATASETS`` builds it, as
``scripts/build_zoo.py`` does).

    python scripts/agents.py [--methods td3,cql,...] [--seeds 0,1,2] [--method-seeds hybrid-mlp=0] [--online-batches 10]
                             [--envs 2] [--eval-seeds 101-120] [--dev-seeds 201-220] [--penalty P] [--cut C]
                             [--root DATASETS] [--work agents-work] [--reuse RESULTS_JSON] [--out results/agents-v3]
"""
from __future__ import annotations

import argparse
import glob
import hashlib
import json
import re
import shutil
import sys
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np
import torch

from operators.mechanistic import EQUATIONS
from operators.surrogate import PAA_FEED_VERSION
from pendata.cli import UsageError, parse_seeds
from pendata.parallel import BACKENDS, BackendError, check_backend, run_jobs, set_threads
from pendata.schema import batch_steps
from pendata.store import atomic_folder, atomic_path
from policies.checkpoint import has_state
from policies.cql import D3RLPY, CQLConfig
from policies.hybrid import HybridConfig
from policies.metrics import paired_interval
from policies.td3 import TD3Config
from policies.train import TRAIN_SEED0, AgentConfig, code_fingerprint, resume_folder, train_agent

REPO = Path(__file__).resolve().parent.parent
STEPS_PER_BATCH = batch_steps(0.2)
#: gamma for a 1150-step batch: TD-MPC2's heuristic clip((T/5 - 1)/(T/5), 0.95, 0.995) gives 0.995, an
#: effective horizon of ~200 steps (40 h): 0.99 sees ~20 h of a 230-h batch, where the feed's effect on the
#: penicillin builds up over tens of hours; every method gets the same
GAMMA = 0.995
#: the offline methods' settings (TD3Config and CQLConfig overrides): ours, or d3rlpy's CQL
CQL_SETTINGS = {"ours": ({}, {}), "d3rlpy": D3RLPY}


def method_configs(online_batches: int, envs: int, updates_per_step: float, eval_seeds: tuple[int, ...],
                   world_fno: str, world_mlp: str, dataset: str, root: str | None,
                   cql_fields: dict | None = None, hybrid_fields: dict | None = None,
                   cql_settings: str = "ours", world_lstm: str = "lstm-pensim-v3",
                   world_combo: str = "fno-pensim-v1") -> dict[str, AgentConfig]:
    """Every method's training config (seed 0); a run's seed replaces it. ``cql_fields`` and
    ``hybrid_fields`` override CQLConfig's and HybridConfig's defaults (None values ignored);
    ``cql_settings="d3rlpy"`` gives cql and cql-td3 d3rlpy's CQL (``policies.cql.D3RLPY``: SAC's actor and
    d3rlpy's defaults in our units) in place of ours (TD3's actor, the comparison's gamma)."""
    steps = online_batches * STEPS_PER_BATCH
    td3 = TD3Config(gamma=GAMMA)
    common = dict(steps=steps, envs=envs, updates_per_step=updates_per_step, eval_seeds=eval_seeds, td3=td3)
    if cql_settings not in CQL_SETTINGS:
        raise ValueError(f"cql settings must be one of {', '.join(CQL_SETTINGS)} (got {cql_settings!r})")
    cql_td3, cql_own = CQL_SETTINGS[cql_settings]
    cql = CQLConfig(dataset=dataset, root=root, **{**cql_own, **{k: v for k, v in (cql_fields or {}).items()
                                                                  if v is not None}})
    offline = {**common, "td3": replace(td3, **cql_td3)}
    hyb = HybridConfig(model=world_fno, root=root,
                       **{k: v for k, v in (hybrid_fields or {}).items() if v is not None})
    return {
        # TD3 as its authors run it: the first episode acts at random
        "td3": AgentConfig(algo="td3", obs="online", start_steps=envs * STEPS_PER_BATCH, **common),
        "cql": AgentConfig(algo="cql", obs="online", cql=cql, **offline),
        # COMBO (policies.combo): the same CQL with short rollouts of a world model trained on the same dataset;
        # its actor reads the model's view, on the plant from the UKF's estimates (the hybrids' observation)
        "combo": AgentConfig(algo="cql", obs="estimated", cql=replace(cql, model=world_combo), **offline),
        "cql-td3": AgentConfig(algo="cql-td3", obs="online", start_steps=0, cql=cql, **offline),
        "hybrid-fno": AgentConfig(algo="hybrid", obs="estimated", start_steps=0, hybrid=hyb, **common),
        "hybrid-mlp": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                  hybrid=replace(hyb, model=world_mlp), **common),
        # the third family: the stateful LSTM ensemble, its memory carried along every imagined rollout
        "hybrid-lstm": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                   hybrid=replace(hyb, model=world_lstm), **common),
        "hybrid-fno-no-warmup": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                            hybrid=replace(hyb, warmup_batches=0), **common),
        "hybrid-fno-no-penalty": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                             hybrid=replace(hyb, penalty=0.0, cut=0.0), **common),
        # the hybrid through IndPenSim's own equations from the UKF's estimate (operators.mechanistic): the
        # method with a world model whose response and gradient are right; no warm-up, as hybrid-fno-no-warmup
        "hybrid-equations": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                        hybrid=replace(hyb, model=EQUATIONS, warmup_batches=0, refit_every=0),
                                        **common),
        # the same with as many warm-up batches as hybrid-fno, the equations' mean plant
        # (policies.hybrid._equations_warmup)
        "hybrid-equations-warmup": AgentConfig(algo="hybrid", obs="estimated", start_steps=0,
                                               hybrid=replace(hyb, model=EQUATIONS, refit_every=0), **common),
    }

#: the comparisons of the hybrid through the equations (minuend, subtrahend): the warm-up's effect with a
#: right world model, the method against TD3, and the world model's effect at equal settings
EQUATION_PAIRS = (("hybrid-equations-warmup", "hybrid-equations"), ("hybrid-equations", "td3"),
                  ("hybrid-equations-warmup", "td3"), ("hybrid-equations", "hybrid-fno-no-warmup"),
                  ("hybrid-equations-warmup", "hybrid-fno"))
#: the hybrids whose targets (issue 16's acceptance, set for hybrid-fno) the README checks: every world model's
TARGETED = ("hybrid-fno", "hybrid-mlp", "hybrid-lstm", "hybrid-equations", "hybrid-equations-warmup")


def _key(cfg: AgentConfig) -> str:
    d = asdict(cfg)
    if not cfg.moves:                                              # a field added later: cached runs keep their keys
        del d["moves"]
    if cfg.hybrid is not None and cfg.hybrid.lam_online is None:   # a field added later: cached runs keep their keys
        del d["hybrid"]["lam_online"]
    if cfg.hybrid is not None and not cfg.hybrid.judges:           # so too
        del d["hybrid"]["judges"]
    if cfg.hybrid is not None and cfg.hybrid.model != EQUATIONS:   # how imagination feeds a world model is code
        d["imagination"] = PAA_FEED_VERSION
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


def run_folder(work: Path, method: str, cfg: AgentConfig) -> Path:
    """Where one (method, seed) run is cached: named by its method, seed and config hash."""
    return work / f"{re.sub(r'[^A-Za-z0-9_.+-]', '_', method)}-s{cfg.seed}-{_key(cfg)}"


def _beside(folder: Path, what: str) -> Path:
    """A file cached next to a run's folder (``<folder>.<what>.json``; a variant's name may hold dots)."""
    return folder.parent / f"{folder.name}.{what}.json"


def _tag(obj) -> str:
    """A short hash of a JSON-able value (seed lists), naming a cached file."""
    return hashlib.sha256(json.dumps(obj).encode()).hexdigest()[:12]


def _numbers(name: str, items: list[str], kind: type, prefix: str = "") -> dict:
    """``FIELD=NUMBER`` items as changes to the numeric fields of the config dataclass ``kind``."""
    types = {f.name: (f.type if isinstance(f.type, str) else f.type.__name__).removesuffix(" | None")
             for f in fields(kind)}
    changes = {}
    for item in items:
        key, eq, value = item.removeprefix(prefix).partition("=")
        if not eq or key not in types or types[key] not in ("int", "float"):
            raise ValueError(f"{name}: {item!r} is not {prefix}FIELD=NUMBER for a numeric {kind.__name__} field "
                             f"({', '.join(k for k, t in types.items() if t in ('int', 'float'))})")
        try:
            changes[key] = int(value) if types[key] == "int" else float(value)
        except ValueError:
            raise ValueError(f"{name}: {key} takes {'an integer' if types[key] == 'int' else 'a number'} "
                             f"(got {value!r})") from None
    return changes


def variant(configs: dict[str, AgentConfig], name: str) -> AgentConfig:
    """The config a ``--methods`` entry names: a method, or a variant ``METHOD:field=value[:...]`` with those
    numeric fields of its own settings changed: HybridConfig's for a hybrid (e.g. ``hybrid-fno:penalty=0.25``),
    CQLConfig's for cql, cql-td3 and combo (e.g. ``combo:alpha=2.0``); any method's TD3Config fields as
    ``td3.FIELD`` (``cql:td3.gamma=0.999``) and the inputs it moves (``cql:moves=Fs+Foil``, AgentConfig's
    ``moves``); ValueError for what it cannot be."""
    base, *sets = name.split(":")
    if base not in configs:
        raise ValueError(f"unknown {base} (choose {', '.join(configs)})")
    cfg = configs[base]
    run = {}
    moves = [item[6:] for item in sets if item.startswith("moves=")]
    if len(moves) > 1 or moves == [""]:
        raise ValueError(f"{name}: moves= names the inputs moved once, e.g. moves=Fs+Foil")
    if moves:
        run["moves"] = moves[0].replace("+", ",")       # "," separates --methods' entries, "+" the inputs
    td3 = _numbers(name, [item for item in sets if item.startswith("td3.")], TD3Config, "td3.")
    if td3:
        run["td3"] = replace(cfg.td3, **td3)
    sets = [item for item in sets if not item.startswith(("moves=", "td3."))]
    if not sets:
        return replace(cfg, **run) if run else cfg
    section, kind = ("hybrid", HybridConfig) if cfg.hybrid is not None else ("cql", CQLConfig)
    if getattr(cfg, section) is None:
        raise ValueError(f"{name}: only a hybrid's or a CQL method's settings can be varied")
    return replace(cfg, **{section: replace(getattr(cfg, section), **_numbers(name, sets, kind))}, **run)


def _json_cached(path: Path, compute):
    """The JSON at ``path``, else ``compute()`` written there atomically."""
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(value))
    return value


def run(method: str, cfg: AgentConfig, work: Path, log, keep_stale: bool = False) -> dict:
    """Train one (method, seed) run, or read it back from the cache; its record. A cached run that today's code
    did not train (its record's ``code`` is not ``code_fingerprint()``, or it has none) is trained again, and what
    was cached beside it dropped, unless ``keep_stale``: then it is read back as it is (the README names it)."""
    folder = run_folder(work, method, cfg)
    if (folder / "config.json").is_file():
        rec = json.loads((folder / "config.json").read_text())["training"]["record"]
        if keep_stale or rec.get("code") == code_fingerprint():
            return rec
        log(f"[{method} s{cfg.seed}] cached under code {rec.get('code', 'unrecorded')}, today's is "
            f"{code_fingerprint()}: training it again")
        for f in folder.parent.glob(f"{glob.escape(folder.name)}.*.json"):
            f.unlink()
        shutil.rmtree(resume_folder(folder), ignore_errors=True)
    shutil.rmtree(folder, ignore_errors=True)
    # an interrupted td3 / cql / cql-td3 run continues from its last finished episode, bit for bit as if never
    # stopped; a hybrid's, which does not resume mid-run, starts again
    resume = cfg.algo != "hybrid" and has_state(resume_folder(folder))
    if not resume:
        shutil.rmtree(resume_folder(folder), ignore_errors=True)
    t0 = time.perf_counter()
    _, record = train_agent(cfg, folder, log=lambda s: log(f"[{method} s{cfg.seed}] {s}"), resume=resume)
    log(f"[{method} s{cfg.seed}] done in {time.perf_counter() - t0:.0f} s")
    return record


def log(s: str) -> None:
    """Progress on stderr (a Ray task's reaches the driver's)."""
    print(s, file=sys.stderr, flush=True)


def job(kind: str, *args):
    """``references_job(*args)`` or ``method_job(*args)``: what ``run_jobs`` runs, locally or as a Ray task."""
    return references_job(*args) if kind == "references" else method_job(*args)


def method_job(name: str, cfg: AgentConfig, work: Path, eval_seeds: list[int], dev_seeds: list[int] = (),
               keep_stale: bool = False) -> dict:
    """One (method, seed) run end to end, each step cached under ``work``: trained, evaluated on
    ``eval_seeds`` (and on the development seeds ``dev_seeds``, if any) and, for a hybrid, what its world model
    promises; its record with ``eval`` (``dev``, ``imagined``) and the seconds this call took. A job of
    ``pendata.parallel.run_jobs``: local or a Ray task."""
    from operators import load_pretrained as load_world_model
    from policies import load_pretrained
    from policies.evaluate import run_policy, saved_evaluation
    from policies.hybrid import imagined_gain

    set_threads(1)            # evaluation as the driver runs it (training sets cfg.threads)
    t0 = time.perf_counter()
    rec = run(name, cfg, work, log, keep_stale)
    folder = run_folder(work, name, cfg)

    def evaluate(seeds):
        ev = saved_evaluation(folder, seeds, cfg.obs)       # training evaluated it on the same seeds
        if ev is None:
            ev = run_policy(load_pretrained(folder), seeds, obs=cfg.obs)
            ev.pop("traces")
        return ev

    ev = _json_cached(_beside(folder, "eval"), lambda: evaluate(eval_seeds))
    if dev_seeds:
        rec = {**rec, "dev": _json_cached(_beside(folder, f"dev-{_tag(list(dev_seeds))}"), lambda: evaluate(dev_seeds))}
    if cfg.algo == "hybrid" and cfg.hybrid.model != EQUATIONS:   # what its world model believes it gains
        rec = {**rec, "imagined": _json_cached(
            _beside(folder, "imagined"),
            lambda: imagined_gain(load_pretrained(folder), load_world_model(cfg.hybrid.model), eval_seeds))}
    return {**rec, "eval": ev, "job_seconds": time.perf_counter() - t0}


def cross_ratings(plan: list[tuple[str, AgentConfig]], done: list[dict], work: Path, eval_seeds: list[int],
                  log=print) -> dict:
    """How each world model of the comparison's hybrids rates each hybrid's final policy: its imagined gain over
    the recipe on the held-out seeds (``policies.hybrid.imagined_gain``, as each run's own ``imagined``), per
    (method, training seed); ``{"models": [...], "methods": {method: {model: [gain per seed]}}}``. Cached beside
    each run. A model that ranks policies as the plant does can steer an agent toward the better one; one that
    does not cannot, whatever the optimiser."""
    from operators import load_pretrained as load_world_model
    from policies import load_pretrained
    from policies.hybrid import imagined_gain

    hybrids = [(n, c, r) for (n, c), r in zip(plan, done) if c.algo == "hybrid" and c.hybrid.model != EQUATIONS]
    models = list(dict.fromkeys(c.hybrid.model for _, c, _ in hybrids))
    out: dict = {"models": models, "methods": {}}
    if len(models) < 2:
        return out
    set_threads(1)
    loaded = {}
    for name, cfg, rec in hybrids:
        folder = run_folder(work, name, cfg)
        row = out["methods"].setdefault(name, {m: [] for m in models})
        for m in models:
            if m == cfg.hybrid.model:
                row[m].append(rec["imagined"]["gain_kg"])
                continue
            if m not in loaded:
                loaded[m] = load_world_model(m)
            path = _beside(folder, f"rated-{_tag([m, list(eval_seeds)])}")
            try:
                row[m].append(_json_cached(path, lambda f=folder, w=loaded[m]: imagined_gain(
                    load_pretrained(f), w, eval_seeds))["gain_kg"])
            except ValueError:              # the model does not predict a channel the policy reads
                row[m].append(float("nan"))
        log(f"[{name} s{cfg.seed}] rated by " + ", ".join(f"{m} {row[m][-1]:+.0f} kg" for m in models))
    return out


def concordance(pred, true) -> float:
    """The fraction of pairs of policies a model orders as the plant does (ties in either count half)."""
    pred, true = np.asarray(pred, float), np.asarray(true, float)
    i, j = np.triu_indices(len(pred), 1)
    agree = np.sign(pred[i] - pred[j]) * np.sign(true[i] - true[j])
    return float(np.mean(np.where(agree == 0, 0.5, agree > 0))) if len(i) else float("nan")


def references_job(path: Path, eval_seeds: list[int], train_seeds: list[int], dev_seeds: list[int] = ()) -> dict:
    """The reference rows (cached at ``path``; the recipe on the development seeds ``dev_seeds``, if any, beside
    it) and the seconds this call took; a job like method_job."""
    from policies.evaluate import recipe_run

    set_threads(1)
    t0 = time.perf_counter()
    refs = _json_cached(path, lambda: references(eval_seeds, train_seeds, log))
    if dev_seeds:
        def recipe():
            r = recipe_run(dev_seeds)
            return {"seeds": list(dev_seeds), "yield_kg": [b["yield_kg"] for b in r["per_batch"]]}

        refs = {**refs, "dev_recipe": _json_cached(path.parent / f"recipe-dev-{_tag(list(dev_seeds))}.json", recipe)}
    return {**refs, "job_seconds": time.perf_counter() - t0}


def references(eval_seeds: list[int], train_seeds: list[int], log) -> dict:
    """The reference rows on the held-out seeds, and the recipe's and the MPC's yields on the training seeds."""
    from operators import load_pretrained
    from policies.baselines import ConstantPolicy, LearnedMPCPolicy, MPCConfig, MPCPolicy, RecipePolicy
    from policies.evaluate import run_policy

    out = {}
    for name, pol, obs in (("recipe", RecipePolicy(), "online"), ("Fs+10%", ConstantPolicy({"Fs": 1.0}), "online"),
                           ("mpc", MPCPolicy(MPCConfig()), "oracle"),
                           ("mpc:fno-pensim-v1", LearnedMPCPolicy(load_pretrained("fno-pensim-v1"), MPCConfig(),
                                                                  name="mpc:fno-pensim-v1"), "estimated")):
        t0 = time.perf_counter()
        out[name] = run_policy(pol, eval_seeds, obs=obs)
        out[name].pop("traces")
        log(f"[reference] {name}: {out[name]['summary']['yield_kg']['mean']:.1f} kg ({time.perf_counter() - t0:.0f} s)")
    train = {}
    for name, pol in (("recipe", RecipePolicy()), ("mpc", MPCPolicy(MPCConfig()))):
        r = run_policy(pol, train_seeds, obs="oracle")
        train[name] = [b["yield_kg"] for b in r["per_batch"]]
    return {"eval": out, "train_seeds": train_seeds, "train": train}


def _t_interval(d: np.ndarray) -> tuple[float, float, float]:
    """The mean of differences ``d`` and its 95 % t-interval."""
    return paired_interval(d, np.zeros(len(d)))


def _paired(a: dict, b: dict) -> dict:
    """Method ``a`` minus ``b`` per held-out seed, each seed's yield averaged over the training seeds the two share
    (a seed effect is not a method effect: an ablation run under fewer seeds is paired on those), with a 95 %
    t-interval over the held-out seeds. Where a method's per-training-seed yields are not at hand (an analysis
    reused from an earlier comparison) and the seed sets differ, its own mean is paired and ``matched`` says so."""
    sa, sb = a.get("training_seeds"), b.get("training_seeds")
    common = sorted(set(sa) & set(sb)) if sa is not None and sb is not None else []

    def over_common(r: dict) -> np.ndarray:
        own = r.get("training_seeds")
        if common and sorted(own) != common and "final_yield_by_seed" in r:
            return np.array(r["final_yield_by_seed"])[[own.index(x) for x in common]].mean(0)
        return np.array(r["final_yield_per_seed"])

    matched = bool(common) and all(sorted(r["training_seeds"]) == common or "final_yield_by_seed" in r
                                   for r in (a, b))
    d = over_common(a) - over_common(b)
    m, lo, hi = _t_interval(d)
    # the same difference per shared training seed (its policies' mean over the held-out seeds): the interval above
    # is over held-out seeds with the training seeds fixed; these show how far the training seed moves it
    per_train = ([float(a["final_yield_kg"][sa.index(x)] - b["final_yield_kg"][sb.index(x)]) for x in common]
                 if common and "final_yield_kg" in a and "final_yield_kg" in b else [])
    return {"mean_kg": m, "lo_kg": lo, "hi_kg": hi, "wins": int((d > 0).sum()), "n": int(d.size),
            "training_seeds": common, "matched": matched, "per_training_seed_kg": per_train}


def _seeds_said(p: dict) -> str:
    """A paired row's training seeds: the shared ones, or that each method's own mean was paired."""
    if p.get("matched"):
        return ", ".join(str(x) for x in p["training_seeds"])
    return "each method's own (not matched)"


def _per_train_said(p: dict) -> str:
    return " / ".join(f"{x:+.1f}" for x in p.get("per_training_seed_kg", [])) or "–"


def _how(p: dict) -> str:
    """A paired difference's verdict: it counts where its interval over the held-out seeds excludes 0 and every
    shared training seed gives it the same sign (the interval holds the training seeds fixed)."""
    per = p.get("per_training_seed_kg", [])
    if p["lo_kg"] > 0 and all(x > 0 for x in per):
        return "beats"
    if p["hi_kg"] < 0 and all(x < 0 for x in per):
        return "loses to"
    return "is not told apart from"


def _said(p: dict) -> str:
    out = f"{p['mean_kg']:+.1f} kg, 95 % [{p['lo_kg']:+.1f}, {p['hi_kg']:+.1f}]"
    per = p.get("per_training_seed_kg", [])
    if per and (p["lo_kg"] > 0 or p["hi_kg"] < 0) and _how(p) == "is not told apart from":
        out += f"; the training seeds disagree: {_per_train_said(p)}"
    return out


def analyse(methods: dict[str, list[dict]], refs: dict, envs: int, reused: dict[str, dict] | None = None,
            seeds: dict[str, list[int]] | None = None) -> dict:
    """Per method: curves, dip, batches to the recipe and the MPC, regret, final metrics; paired differences.

    ``reused``: method -> its per-method analysis from an earlier comparison with the same configs, seeds and
    references (``reusable``), taken as it stands; ``methods`` may name it with no records (its place in the order).
    ``seeds``: method -> its training seeds, in the order of its records (then a paired difference between two
    methods is taken over the training seeds they share, see ``_paired``).
    """
    rec_train = np.array(refs["train"]["recipe"])
    mpc_train = np.array(refs["train"]["mpc"])
    reused = reused or {}
    bad = [n for n in reused if n in TARGETED]
    if bad:
        raise ValueError(f"{', '.join(bad)}: a targeted method's analysis is not reused (its targets need its runs)")
    out, gains = {}, {}
    for name, runs in methods.items():
        if name in reused:
            out[name] = reused[name]
            continue
        curves = [np.concatenate([np.asarray(ep) for ep in r.get("batch_yields_kg", [])]) if r.get("batch_yields_kg")
                  else np.zeros(0) for r in runs]
        n = min((c.size for c in curves), default=0)
        curves = np.array([c[:n] for c in curves]) if n else np.zeros((len(runs), 0))
        gain = curves - rec_train[:n][None]
        regret = (mpc_train[:n][None] - curves).sum(1) if n else np.full(len(runs), np.nan)   # no plant batch: none

        def reach(target, gain=gain):
            hits = []
            for g in gain:
                eps = [g[i:i + envs].mean() for i in range(0, g.size, envs)]
                j = next((i for i, e in enumerate(eps) if e >= target), None)
                hits.append(float((j + 1) * envs) if j is not None else float("nan"))
            return hits

        gains[name] = reach
        mpc_gain = float((mpc_train[:n] - rec_train[:n]).mean()) if n else float("nan")
        per_seed = np.array([[b["yield_kg"] for b in r["eval"]["per_batch"]] for r in runs])
        summ = {k: float(np.mean([r["eval"]["summary"][k]["mean"] for r in runs]))
                for k in runs[0]["eval"]["summary"]}
        out[name] = {
            "curve_mean": curves.mean(0).tolist() if n else [], "curve_std": curves.std(0).tolist() if n else [],
            "first_gain_kg": [float(g[0]) for g in gain] if n else [],
            "dip_kg": [float(g[:5].min()) for g in gain] if n else [],
            "batches_to_recipe": reach(0.0) if n else [], "batches_to_mpc": reach(mpc_gain) if n else [],
            # the mean gain of each run's last episode on the plant (its final online batches)
            "last_episode_gain_kg": [float(g[-envs:].mean()) for g in gain] if n else [],
            "regret_kg": regret.tolist(), "final_yield_per_seed": per_seed.mean(0).tolist(),
            "final_yield_kg": [float(y) for y in per_seed.mean(1)], "summary": summ,
            "train_seconds": [r["train_seconds"] for r in runs], "updates": [r["updates"] for r in runs],
            "plant_batches": n,
            # the held-out yields of each training seed's policy, in the order of ``training_seeds``
            "final_yield_by_seed": per_seed.tolist(),
        }
        if all("imagined" in r for r in runs):
            out[name]["imagined_gain_kg"] = [r["imagined"]["gain_kg"] for r in runs]
        if all("selection" in r for r in runs):
            out[name]["selection"] = [{k: r["selection"][k] for k in ("snapshots", "gain_kg", "chosen",
                                                                      "last_eval_yield_kg", "seconds", "judges",
                                                                      "score_kg", "own_choice", "own_eval_yield_kg")
                                                   if k in r["selection"]}
                                      for r in runs]
    for name in out:
        if seeds and name in seeds:
            out[name]["training_seeds"] = [int(x) for x in seeds[name]]
    base = "hybrid-fno"
    paired = {}
    if base in out:
        for name in out:
            if name != base:
                paired[name] = _paired(out[base], out[name])
    # the method with a right world model
    right = [{"a": a, "b": b, **_paired(out[a], out[b])} for a, b in EQUATION_PAIRS if a in out and b in out]
    # issue 16's targets: the first plant batch at least the recipe; the final policy at least the perfect-model
    # MPC's gain on the held-out seeds; TD3's final gain reached in at most half of TD3's plant batches
    targets = {}
    rec_eval = refs["eval"]["recipe"]["summary"]["yield_kg"]["mean"]
    mpc_eval = refs["eval"]["mpc"]["summary"]["yield_kg"]["mean"] - rec_eval
    td3 = out.get("td3")
    for name in TARGETED:
        if name not in out:
            continue
        r = out[name]
        t = {"first_gain_kg": float(np.mean(r["first_gain_kg"])) if r["first_gain_kg"] else float("nan"),
             "final_gain_kg": float(np.mean(r["final_yield_kg"])) - rec_eval, "mpc_gain_kg": mpc_eval,
             "plant_batches": r["plant_batches"]}
        if td3 is not None:
            t["td3_final_gain_kg"] = float(np.mean(td3["final_yield_kg"])) - rec_eval
            t["td3_plant_batches"] = td3["plant_batches"]
            t["batches_to_td3_final"] = gains[name](t["td3_final_gain_kg"])
            if td3.get("last_episode_gain_kg"):
                # like with like: TD3's last episode on the training seeds' plant batches, the seeds every
                # method's online batches run on (the held-out gain above sits on other seeds, without noise)
                t["td3_online_final_gain_kg"] = float(np.mean(td3["last_episode_gain_kg"]))
                t["batches_to_td3_online_final"] = gains[name](t["td3_online_final_gain_kg"])
        targets[name] = t
    # issue 16's offline target: cql from its dataset alone at least the recipe on the held-out seeds, paired by
    # seed (each seed's yield averaged over the training seeds)
    offline = {}
    for name in (n for n in out if n.split(":")[0] in ("cql", "combo")):   # CQL alone, with its data's model
        rec_seed = np.array([b["yield_kg"] for b in refs["eval"]["recipe"]["per_batch"]])
        d = np.array(out[name]["final_yield_per_seed"]) - rec_seed
        m, lo, hi = _t_interval(d)
        offline[name] = {"mean_kg": m, "lo_kg": lo, "hi_kg": hi, "wins": int((d > 0).sum()), "n": int(d.size),
                         "per_training_seed_kg": [float(y) - rec_eval for y in out[name]["final_yield_kg"]]}
        if name != "cql" and "cql" in out:          # against CQL alone, paired by held-out seed
            offline[name]["vs_cql"] = _paired(out[name], out["cql"])
    return {"methods": out, "paired_vs_hybrid_fno": paired, "paired_hybrid_equations": right, "targets": targets,
            "offline_target": offline, "mpc_gain_on_train_seeds_kg": float((mpc_train - rec_train).mean())}


def development(methods: dict[str, list[dict]], dev_recipe: dict, seeds: dict[str, list[int]],
                configs: dict[str, dict]) -> dict:
    """The final policies on the development seeds, where settings are chosen (never on the held-out seeds): per
    method with every run evaluated there, the gain over the recipe under each training seed; hybrid-fno minus
    each, paired as on the held-out seeds (``_paired``); and, of hybrid-fno and the methods whose config differs
    from its only in hybrid settings other than the world model (its ``:`` variants and ablations), the one with
    the highest mean gain."""
    rec = np.array(dev_recipe["yield_kg"], dtype=float)
    out = {}
    for name, runs in methods.items():
        if not runs or not all("dev" in r for r in runs):
            continue
        by_seed = np.array([[b["yield_kg"] for b in r["dev"]["per_batch"]] for r in runs])
        out[name] = {"gain_kg": (by_seed.mean(1) - rec.mean()).tolist(), "final_yield_kg": by_seed.mean(1).tolist(),
                     "final_yield_per_seed": by_seed.mean(0).tolist(), "final_yield_by_seed": by_seed.tolist(),
                     "training_seeds": [int(x) for x in seeds[name]]}
    base = "hybrid-fno"
    paired = {n: _paired(out[base], out[n]) for n in out if n != base} if base in out else {}

    def settings_only(name: str) -> bool:
        a, b = dict(configs[name]), dict(configs[base])
        ha, hb = a.pop("hybrid", None), b.pop("hybrid", None)
        return a == b and ha is not None and hb is not None and ha["model"] == hb["model"]

    choice = [n for n in out if settings_only(n)] if base in configs else []
    best = max(choice, key=lambda n: float(np.mean(out[n]["gain_kg"]))) if choice else None
    return {"seeds": list(dev_recipe["seeds"]), "recipe_kg": float(rec.mean()), "methods": out,
            "paired_vs_hybrid_fno": paired, "candidates": choice, "best": best}


def _rootless(cfg: dict) -> dict:
    """A recorded config as this code reads it (a field added since it was recorded at its default, which is
    the behaviour it was recorded with), without its dataset roots (where a machine kept the data, not what
    was trained)."""
    cfg = json.loads(json.dumps(asdict(AgentConfig.from_dict(cfg))))
    return {k: ({kk: vv for kk, vv in v.items() if kk != "root"} if isinstance(v, dict) else v) for k, v in cfg.items()}


def reusable(prev: dict, configs: dict[str, dict], seeds: dict[str, list[int]], eval_seeds: list[int],
             refs: dict) -> list[str]:
    """The methods of ``configs`` an earlier comparison's results (``prev``) holds as this one would make them:
    the same config (dataset roots aside), training seeds, held-out seeds and reference rows. Targeted methods
    are never reused (their targets need the runs' records)."""
    if prev.get("eval_seeds") != list(eval_seeds) or prev.get("references") != refs:
        return []
    return [n for n, c in configs.items() if n not in TARGETED and n in prev.get("configs", {})
            and _rootless(prev["configs"][n]) == _rootless(c) and prev.get("seeds", {}).get(n) == seeds.get(n)
            and n in prev.get("analysis", {}).get("methods", {}) and n in prev.get("runs", {})]


def _ms(x, fmt=".1f") -> str:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)] if x.size else x
    if x.size == 0:
        return "–"
    return f"{x.mean():{fmt}} ± {x.std(ddof=1) if x.size > 1 else 0.0:{fmt}}"


def _gammas(configs: dict) -> str:
    """The discount the methods trained with, in words (one for all, or the comparison's and the others')."""
    other = {n: c["td3"]["gamma"] for n, c in configs.items() if c["td3"]["gamma"] != GAMMA}
    if not other:
        return f"gamma {GAMMA} for every agent"
    return f"gamma {GAMMA} for every agent but " + ", ".join(f"{n} ({g})" for n, g in other.items())


def stale_runs(runs: dict[str, list[dict]], seeds: dict[str, list[int]], code: str) -> dict[str, list[tuple[int, str]]]:
    """The runs of a comparison that other code trained: method -> [(training seed, its record's code
    fingerprint, or "unrecorded")], for every run whose ``code`` is not ``code``, the comparison's own."""
    out = {}
    for n, rs in runs.items():
        v = [(s, r.get("code", "unrecorded")) for s, r in zip(seeds[n], rs) if r.get("code") != code]
        if v:
            out[n] = v
    return out


def write_readme(path: Path, res: dict, args, seeds, eval_seeds, timings: dict) -> None:
    m, refs = res["analysis"]["methods"], res["references"]["eval"]
    rec = refs["recipe"]["summary"]["yield_kg"]["mean"]
    lines = ["# The method's comparison (written by `scripts/agents.py`)", "",
             "Training seeds per method: " + "; ".join(f"{n} {', '.join(map(str, seeds[n]))}" for n in m)
             + ". The same online budget of "
             f"{args.online_batches} plant batches ({args.envs} stepped together per episode, on the fresh seeds "
             f"{TRAIN_SEED0}..); final policies evaluated on the held-out seeds {eval_seeds[0]}–{eval_seeds[-1]} "
             f"({len(eval_seeds)} batches; never tuned on). {_gammas(res['configs'])}. Mean ± std over training "
             "seeds unless stated. Gains are against the recipe on the same seeds.", ""]
    for f in sorted(set(res.get("reused", {}).values())):
        which = [n for n, g in res["reused"].items() if g == f]
        lines += [f"{', '.join(which)}: taken from `{f}`, the same config (dataset roots aside), training seeds, "
                  "held-out seeds and reference rows; not trained again here.", ""]
    stale = stale_runs(res["runs"], seeds, res.get("code"))
    if stale:
        lines += [f"Trained by other code than this comparison's (`{res['code']}`, `policies.train.code_fingerprint`"
                  "), read back from the cache or an earlier comparison: "
                  + "; ".join(f"{n} seed {', '.join(f'{s} ({c})' for s, c in v)}" for n, v in stale.items())
                  + ". Today's code may train them otherwise.", ""]
    lines += ["## Final policies on the held-out seeds", "",
              "| method | plant batches | yield kg | gain vs recipe kg | final P g/L | X MAE | P MAE | P ITAE | "
              "violations/batch | viscosity max cP | updates | train s |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in refs.items():
        s = r["summary"]
        lines.append(f"| {name} (reference) | – | {s['yield_kg']['mean']:.1f} | {s['yield_kg']['mean'] - rec:+.1f} | "
                     f"{s['final_P_g_L']['mean']:.2f} | {s['X_MAE']['mean']:.2f} | {s['P_MAE']['mean']:.2f} | "
                     f"{s['P_ITAE']['mean']:.0f} | {s['constraint_violations']['mean']:.0f} | "
                     f"{s.get('viscosity_max', {}).get('mean', float('nan')):.1f} | – | – |")
    for name, r in m.items():
        s = r["summary"]
        lines.append(f"| {name} | {r['plant_batches']} | {_ms(r['final_yield_kg'])} | "
                     f"{_ms(np.array(r['final_yield_kg']) - rec, '+.1f')} | {s['final_P_g_L']:.2f} | "
                     f"{s['X_MAE']:.2f} | {s['P_MAE']:.2f} | {s['P_ITAE']:.0f} | {s['constraint_violations']:.0f} | "
                     f"{s.get('viscosity_max', float('nan')):.1f} | {_ms(r['updates'], ',.0f')} | "
                     f"{_ms(r['train_seconds'], '.0f')} |")
    lines += ["", "## Learning on the plant", "",
              f"Against the recipe on the same training seeds; the perfect-model MPC gains "
              f"{res['analysis']['mpc_gain_on_train_seeds_kg']:+.1f} kg on them. Batches to reach a target: the "
              "first episode whose mean gain reaches it (– : not within the budget). Regret: the sum over the "
              "online batches of the perfect-model MPC's yield minus the batch's.", "",
              "| method | first batch gain kg | lowest of first 5 kg | batches to recipe | batches to MPC | "
              "regret kg |", "|---|---:|---:|---:|---:|---:|"]
    for name, r in m.items():
        lines.append(f"| {name} | {_ms(r['first_gain_kg'], '+.1f')} | {_ms(r['dip_kg'], '+.1f')} | "
                     f"{_ms(r['batches_to_recipe'], '.0f')} | {_ms(r['batches_to_mpc'], '.0f')} | "
                     f"{_ms(r['regret_kg'], ',.0f')} |")
    lines += ["", "![learning curves](learning_curves.png)"]
    paired = res["analysis"]["paired_vs_hybrid_fno"]
    if paired:
        lines += ["", "## hybrid-fno against each method", "",
                  "Paired by held-out seed (each method's yield averaged over the training seeds the two share), "
                  "mean difference with a 95 % t-interval over the seeds:", "",
                  "| hybrid-fno minus | kg | 95 % interval | hybrid better on | training seeds | per training seed kg |",
                  "|---|---:|---|---:|---|---|"]
    for name, p in paired.items():
        lines.append(f"| {name} | {p['mean_kg']:+.1f} | [{p['lo_kg']:+.1f}, {p['hi_kg']:+.1f}] | {p['wins']}/{p['n']} | "
                     f"{_seeds_said(p)} | {_per_train_said(p)} |")
    if paired:
        lines += ["", "The interval is over the held-out seeds with the training seeds fixed; the last column, the "
                  "difference under each shared training seed (its policies' mean over the held-out seeds), shows "
                  "how far the training seed alone moves it."]

    def verdict(name: str) -> str:
        p = paired[name]
        return f"hybrid-fno {_how(p)} {name} ({_said(p)})"

    said = [verdict(n) for n in ("td3", "cql-td3", "hybrid-mlp", "hybrid-lstm") if n in paired]
    if said:
        lines += ["", "Verdict (a difference counts where its interval over the held-out seeds excludes 0 and every "
                  "shared training seed gives it the same sign): " + "; ".join(said) + "."]
        against = [(n, fam) for n, fam in (("hybrid-mlp", "MLP"), ("hybrid-lstm", "LSTM")) if n in paired]
        if against:
            lines.append("Does the FNO matter? " + "; ".join(
                f"against the {fam} world model: " + {"beats": "yes, for the better",
                                                      "loses to": f"yes, for the worse (the {fam} does better)"}.get(
                    _how(paired[n]), "not resolved at these seeds") for n, fam in against) + ".")
    eq = res["analysis"].get("paired_hybrid_equations", [])
    if eq:
        lines += ["", "## The hybrid through IndPenSim's own equations", "",
                  "`hybrid-equations`: the world model is IndPenSim's equations (`operators.mechanistic.TorchPlant`) "
                  "from the UKF's estimate of each plant state, without warm-up; `hybrid-equations-warmup` adds as many "
                  "warm-up batches as hybrid-fno's, the equations' own: the population's mean plant stepped from "
                  "t = 0 (`policies.hybrid._equations_warmup`). Paired by held-out seed (each method's yield averaged "
                  "over the training seeds the two share), mean difference with a 95 % t-interval over the seeds:", "",
                  "| difference | kg | 95 % interval | first better on | training seeds | per training seed kg |",
                  "|---|---:|---|---:|---|---|"]
        for p in eq:
            lines.append(f"| {p['a']} minus {p['b']} | {p['mean_kg']:+.1f} | [{p['lo_kg']:+.1f}, {p['hi_kg']:+.1f}] "
                         f"| {p['wins']}/{p['n']} | {_seeds_said(p)} | {_per_train_said(p)} |")
        for p in eq:
            lines.append(f"{p['a']} {_how(p)} {p['b']} ({_said(p)}).")
    offs = res["analysis"].get("offline_target", {})
    if offs:
        lines += ["", "## CQL from its dataset alone", ""]
    for name, off in offs.items():
        met = "**met**" if off["mean_kg"] >= 0 else "not met"
        what = ("no plant batch" if name.split(":")[0] == "cql" else
                "COMBO: the same CQL with rollouts of a world model trained on the same dataset; no plant batch")
        lines += [f"`{name}` ({what}) against the recipe on the held-out seeds, paired by seed (each seed's "
                  f"yield averaged over the training seeds): {off['mean_kg']:+.1f} kg, 95 % [{off['lo_kg']:+.1f}, "
                  f"{off['hi_kg']:+.1f}], better on {off['wins']}/{off['n']} seeds; per training seed "
                  + ", ".join(f"{g:+.1f}" for g in off["per_training_seed_kg"])
                  + f" kg. At least the recipe: {met}."
                  + (f" Against `cql`, paired the same way: {v['mean_kg']:+.1f} kg, 95 % [{v['lo_kg']:+.1f}, "
                     f"{v['hi_kg']:+.1f}], better on {v['wins']}/{v['n']} seeds." if (v := off.get("vs_cql")) else ""),
                  ""]
    if offs:
        lines.pop()
    tg = res["analysis"].get("targets", {})
    if tg:
        lines += ["", "## The hybrid's targets", "",
                  "Mean over training seeds. First batch: the first online plant batch against the recipe on the same "
                  "seed (the warm-up should remove the dip). Final: the final policy's gain on the held-out seeds "
                  "against the perfect-model MPC's there. TD3's final gain in half its batches: the first episode "
                  "whose mean gain on the training seeds reaches TD3's final held-out gain, at most half of TD3's "
                  "plant batches. The same on the plant's training seeds: the target is TD3's own last episode there "
                  "(the mean over its training seeds), the seeds and the exploration every method's online batches "
                  "share, where the perfect-model MPC gains less than on the held-out seeds.", "",
                  "| method | first batch >= recipe | final >= perfect-model MPC | TD3's final gain within half "
                  "TD3's batches | TD3's last online episode within half TD3's batches |", "|---|---|---|---|---|"]

        def ok(flag: bool) -> str:
            return "**met**" if flag else "not met"

        for name, t in tg.items():
            cells = [f"{ok(t['first_gain_kg'] >= 0)} ({t['first_gain_kg']:+.1f} kg)",
                     f"{ok(t['final_gain_kg'] >= t['mpc_gain_kg'])} ({t['final_gain_kg']:+.1f} against "
                     f"{t['mpc_gain_kg']:+.1f} kg, {t['plant_batches']} batches)"]
            for key, gain in (("batches_to_td3_final", "td3_final_gain_kg"),
                              ("batches_to_td3_online_final", "td3_online_final_gain_kg")):
                if key not in t:
                    cells.append("–")
                    continue
                b = np.asarray(t[key], dtype=float)
                half = t["td3_plant_batches"] / 2
                hit = np.isfinite(b).all() and float(b.mean()) <= half
                where = (f"{b.mean():.0f} batches" if np.isfinite(b).all() else
                         f"{int(np.isfinite(b).sum())}/{b.size} seeds within the budget")
                cells.append(f"{ok(hit)} ({where}; TD3 {t[gain]:+.1f} kg in {t['td3_plant_batches']}, half {half:g})")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    hyb = {n: r for n, r in m.items() if r.get("imagined_gain_kg")}
    if hyb:
        lines += ["", "## What the world model promised", "",
                  "Each hybrid's final policy against the recipe on the held-out seeds, as its frozen world model "
                  "predicts it (open-loop rollouts from the simulator's first 8 h under the recipe, "
                  "`policies.hybrid.imagined_gain`) and as the plant gives it (the table above). A predicted gain "
                  "the plant does not give is the model's error the agent learned to exploit.", "",
                  "| method | world model | predicted gain kg | plant gain kg |", "|---|---|---:|---:|"]
        for name, r in hyb.items():
            lines.append(f"| {name} | `{res['configs'][name]['hybrid']['model']}` | "
                         f"{_ms(r['imagined_gain_kg'], '+.1f')} | {_ms(np.array(r['final_yield_kg']) - rec, '+.1f')} |")
    rated = {n: r for n, r in res.get("ratings", {}).get("methods", {}).items() if n in m}
    if rated:
        models = res["ratings"]["models"]
        lines += ["", "## How each world model rates each hybrid's policy", "",
                  "Every hybrid's final policy (each training seed's) as each of the comparison's world models "
                  "predicts its gain over the recipe on the held-out seeds (the same measure as above; the own "
                  "model's column is the table above's), beside the plant's. An agent can only be steered toward a "
                  "better policy by a model that rates it higher.", "",
                  "| method | plant gain kg | " + " | ".join(f"`{x}` kg" for x in models) + " |",
                  "|---|---:|" + "---:|" * len(models)]
        pol, plant = [], []
        for name, r in rated.items():
            g = np.array(m[name]["final_yield_kg"]) - rec
            lines.append(f"| {name} | {_ms(g, '+.1f')} | "
                         + " | ".join(_ms(r[x], "+.1f") if np.isfinite(r[x]).all() else "–" for x in models) + " |")
            pol += [(name, s_) for s_ in seeds[name]]
            plant += list(g)
        lines += ["", f"Over the {len(pol)} policies (method x training seed), the pairs each model orders as the "
                  "plant does, and the policy it rates best:", ""]
        for x in models:
            pred = np.array([v for r in rated.values() for v in r[x]])
            ok = np.flatnonzero(np.isfinite(pred))
            b = int(ok[np.argmax(pred[ok])])
            which = "" if ok.size == len(pred) else f" (the {ok.size} whose channels it predicts)"
            lines.append(f"- `{x}`{which}: {100 * concordance(pred[ok], np.array(plant)[ok]):.0f} % of pairs; "
                         f"best-rated {pol[b][0]} seed {pol[b][1]} ({pred[b]:+.0f} kg predicted, {plant[b]:+.0f} "
                         f"kg on the plant; the plant's best {max(plant[i] for i in ok):+.0f} kg)")
        lines += ["", "A model that does not predict a channel a policy reads cannot rate it (–)."]
    picked = {n: r for n, r in m.items() if r.get("selection")}
    if picked:
        lines += ["", "## The snapshot each hybrid kept", "",
                  "Each hybrid rates its actor's snapshots (the start, which is the recipe; after the warm-up; after "
                  "each plant episode) by its world model's MOPO-penalised imagined gain over the recipe on logged "
                  "windows of the model's training data (`HybridConfig.select`; no held-out seed is used), and "
                  "deploys the best-rated one (with judges, `HybridConfig.judges`: world models that rate the same "
                  "snapshots on their own training data's windows, the one whose lowest rating is highest; their "
                  "ratings in the rows below the run's). The held-out gains of the kept and of the last actor:", "",
                  "| method | seed | ratings kg (start, warm-up, episodes ...) | kept | kept's gain kg | "
                  "last actor's gain kg |", "|---|---:|---|---|---:|---:|"]
        for name, r in picked.items():
            for seed, sel, y in zip(seeds[name], r["selection"], r["final_yield_kg"]):
                lines.append(f"| {name} | {seed} | {' / '.join(f'{g:+.0f}' for g in sel['gain_kg'])} | "
                             f"{sel['chosen']} | {y - rec:+.1f} | {sel['last_eval_yield_kg'] - rec:+.1f} |")
                for judge, gains in sel.get("judges", {}).items():
                    own = sel.get("own_choice") or sel["snapshots"][int(np.argmax(sel["gain_kg"]))]
                    mine = ("the same" if own == sel["chosen"] else f"{own} without judges"
                            + (f": {sel['own_eval_yield_kg'] - rec:+.1f}" if "own_eval_yield_kg" in sel else ""))
                    lines.append(f"| {name} | {seed}, judge `{judge}` | "
                                 f"{' / '.join(f'{g:+.0f}' for g in gains)} | {mine} | | |")
            last = np.array([sel["last_eval_yield_kg"] for sel in r["selection"]]) - rec
            lines.append(f"| {name} | mean | | | {_ms(np.array(r['final_yield_kg']) - rec, '+.1f')} | "
                         f"{_ms(last, '+.1f')} |")
    dev = res.get("development")
    if dev and dev["methods"]:
        ds = dev["seeds"]
        lines += ["", f"## Development seeds {ds[0]}–{ds[-1]} (where settings are chosen)", "",
                  f"The final policies also on the development seeds ({len(ds)} batches, not held-out; the "
                  f"recipe gives {dev['recipe_kg']:.1f} kg there): gain against the recipe, mean ± std over "
                  "training seeds and under each; hybrid-fno minus each, paired as above.", "",
                  "| method | gain vs recipe kg | per training seed kg | hybrid-fno minus kg | 95 % interval | "
                  "per training seed kg |", "|---|---:|---|---:|---|---|"]
        for name, r in dev["methods"].items():
            p = dev["paired_vs_hybrid_fno"].get(name)
            cells = (f"{p['mean_kg']:+.1f} | [{p['lo_kg']:+.1f}, {p['hi_kg']:+.1f}] | {_per_train_said(p)}"
                     if p else "– | – | –")
            lines.append(f"| {name} | {_ms(r['gain_kg'], '+.1f')} | {' / '.join(f'{g:+.1f}' for g in r['gain_kg'])}"
                         f" | {cells} |")
        if dev["best"]:
            lines += ["", f"Of {', '.join(dev['candidates'])} (hybrid-fno and the methods that differ from it only "
                      f"in hybrid settings other than the world model), the highest mean gain on the development "
                      f"seeds: **{dev['best']}** ({np.mean(dev['methods'][dev['best']]['gain_kg']):+.1f} kg)."]
    runs = res["runs"]
    lines += ["", "## Stage timings", "",
              "Training wall time of each method's runs as each run recorded it (summed over its seeds; runs "
              "read back from the cache cost nothing in this invocation, whose own time is beside it), the "
              "evaluations on the held-out seeds not included:", ""]
    lines += [f"- {n}: {sum(r['train_seconds'] for r in rs):,.0f} s over {len(rs)} run(s); this invocation "
              f"{timings.get(n, 0.0):,.0f} s" for n, rs in runs.items()]
    total = sum(r["train_seconds"] for rs in runs.values() for r in rs)
    lines += [f"- references (recipe, Fs+10 %, both MPCs on the held-out and training seeds): this invocation "
              f"{timings.get('references', 0.0):,.0f} s", f"- all training: {total / 3600:.2f} h"]
    cfgs = res["configs"]
    lines += ["", "## Settings", ""]
    for name, c in cfgs.items():
        extra = ""
        if c["algo"] in ("cql", "cql-td3"):
            q = c["cql"]
            lagrange = f" (CQL-Lagrange to gap {q['target_gap']})" if q.get("target_gap") else " (fixed)"
            dropped = " without its clipped transitions (--drop-clipped)" if q.get("drop_clipped") else ""
            extra = (f"; offline data `{q['dataset']}`{dropped}, {q.get('actor', 'deterministic')} actor, gamma "
                     f"{c['td3']['gamma']}, alpha {q['alpha']}{lagrange}, {q['samples']} samples, "
                     f"{q['updates']:,} offline updates, penalty batch {q['penalty_batch'] or 'all'}, "
                     f"offline ratio {q['offline_ratio']}"
                     + (f"; COMBO with world model `{q['model']}`: {q['rollout_starts']:,} rollouts of "
                        f"{q['rollout_length']} steps every {q['rollout_every']:,} updates, the last "
                        f"{q['rollout_retain']} rounds kept, {q['model_ratio']:.0%} of each mini-batch"
                        if q.get("model") else ""))
        elif c["algo"] == "hybrid":
            h = c["hybrid"]
            online = f" ({h['lam_online']} from the first plant batch)" if h.get("lam_online") is not None else ""
            extra = (f"; world model `{h['model']}`, lambda {h['lam']}{online}, H {h['horizon']}, {h['wm_batch']} start "
                     f"points, {h['warmup_batches']} warm-up batches, penalty {h['penalty']}, cut {h['cut']}, "
                     + (f"refit every {h['refit_every']} plant batches, {h['refit_epochs']} epoch(s) each, "
                        if h["refit_every"] else "refit every never, ")
                     + (f"the best of its snapshots on {h['select']} windows" if h.get("select") else "the last actor")
                     + (" by the lowest rating of its own model and the judges "
                        + ", ".join(f"`{j}`" for j in h["judges"].split(",")) if h.get("judges") else ""))
        lines.append(f"- {name}: obs `{c['obs']}`, {c['updates_per_step']} updates per transition, "
                     f"{c['start_steps']:,} random-action steps" + extra)
    lines += ["", f"Command: `python scripts/agents.py {' '.join(args.argv)}`; torch {torch.__version__}.", ""]
    path.write_text("\n".join(lines))


def figure(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, refs = res["analysis"]["methods"], res["references"]
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for name, r in a.items():
        if not r["curve_mean"]:
            continue
        m, s = np.array(r["curve_mean"]), np.array(r["curve_std"])
        x = np.arange(1, m.size + 1)
        ax.plot(x, m, lw=1.2, label=name)
        ax.fill_between(x, m - s, m + s, alpha=0.15)
    n = max((len(r["curve_mean"]) for r in a.values()), default=0)
    if n:
        ax.plot(np.arange(1, n + 1), refs["train"]["recipe"][:n], "k--", lw=1, label="recipe (same seeds)")
        ax.plot(np.arange(1, n + 1), refs["train"]["mpc"][:n], "k:", lw=1, label="perfect-model MPC (same seeds)")
    ax.set_xlabel("online plant batch")
    ax.set_ylabel("batch yield [kg]")
    ax.legend(fontsize=7, ncol=2)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


#: the published policies: the seed-0 run of these methods, as zoo cards
PUBLISHED = {"td3": "td3-pensim-v1", "cql": "cql-pensim-v1", "hybrid-fno": "hybrid-fno-pensim-v1",
             "hybrid-mlp": "hybrid-mlp-pensim-v1"}


def publish(configs: dict[str, AgentConfig], work: Path, cards: Path, log,
            names: dict[str, str] | None = None) -> list[dict]:
    """The seed-0 run of each published method (trained here unless cached) as a zoo card folder.

    ``names``: method -> card name (default ``PUBLISHED``). The folder holds the policy's config,
    weights and card (its figures written by the training run, on the held-out seeds of its config)
    and any refit world models; not the training state.
    """
    rows = []
    for method, name in (PUBLISHED if names is None else names).items():
        cfg = replace(configs[method], seed=0)
        rec = run(method, cfg, work, log)
        src = run_folder(work, method, cfg)
        with atomic_folder(cards / name, replace=True) as tmp:
            for f in ("config.json", "model.safetensors"):
                shutil.copy2(src / f, tmp / f)
            if (src / "world-models").is_dir():
                shutil.copytree(src / "world-models", tmp / "world-models")
            card = (src / "README.md").read_text().replace(f"# {src.name}", f"# {name}", 1)
            card = card.replace(f"- name: {json.dumps(src.name)}", f"- name: {json.dumps(name)}", 1)
            (tmp / "README.md").write_text(card + f"\nPublished by `python scripts/build_zoo.py --policies` "
                                                 f"(the seed-0 run of `{method}` in `scripts/agents.py`).\n")
        v = rec["versus_recipe"]
        rows.append({"model": name, "method": method, "algo": cfg.algo, "eval_seeds": rec["eval_seeds"],
                     "yield_kg": rec["eval_yield_kg"], "gain_kg": v["gain_kg"], "gain_pct": v["gain_pct"],
                     "wins": v["wins"], "n": v["n"], "plant_batches": rec["plant_steps"] // STEPS_PER_BATCH,
                     "lineage": {k: rec.get(k) for k in ("offline_dataset", "world_model") if rec.get(k)},
                     "code": rec.get("code")})
        log(f"[publish] {name}: {rec['eval_yield_kg']:.1f} kg ({v['gain_kg']:+.1f} vs recipe)")
    return rows


def parser() -> argparse.ArgumentParser:
    """The command line; its defaults are the current comparison's settings (results/agents-v3)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="td3,cql,cql-td3,hybrid-fno,hybrid-mlp,hybrid-fno-no-warmup,"
                                         "hybrid-fno-no-penalty",
                    help="comma-separated; also hybrid-equations, hybrid-equations-warmup (the hybrid through "
                         "IndPenSim's own equations)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--method-seeds", action="append", default=[], metavar="METHOD=SEEDS",
                    help="one method's training seeds instead of --seeds, e.g. hybrid-fno-no-warmup=0 (repeatable)")
    ap.add_argument("--online-batches", type=int, default=10)
    ap.add_argument("--envs", type=int, default=2)
    ap.add_argument("--updates-per-step", type=float, default=0.25)
    ap.add_argument("--eval-seeds", default="101-120")
    ap.add_argument("--dev-seeds", default="", help="development seeds the final policies are also evaluated on, "
                    "where settings are chosen (e.g. 201-220; default none)")
    ap.add_argument("--world-fno", default="fno-pensim-v6", help="the hybrid's FNO world model (zoo name or folder)")
    ap.add_argument("--world-mlp", default="mlp-pensim-v4", help="the MLP ablation's world model")
    ap.add_argument("--world-lstm", default="lstm-pensim-v3", help="the LSTM ablation's world model (hybrid-lstm)")
    ap.add_argument("--world-combo", default="fno-pensim-v1",
                    help="combo's world model: one trained on --dataset (fno-pensim-v1: on pensim/indpensim)")
    ap.add_argument("--dataset", default="pensim/indpensim-excite-env",
                    help="CQL's offline data (the world models name their own)")
    ap.add_argument("--root", help="dataset root (default $PENDATA_HOME, else ./datasets)")
    ap.add_argument("--cql-updates", type=int, default=15000, help="CQL's offline updates")
    ap.add_argument("--penalty-batch", type=int, default=64, help="CQL's penalty mini-batch (0: all)")
    ap.add_argument("--target-gap", type=float,
                    help="cql and cql-td3: CQL-Lagrange's gap (0: a fixed alpha; default the --cql-settings')")
    ap.add_argument("--drop-clipped", action=argparse.BooleanOptionalAction, default=False,
                    help="cql and cql-td3: leave out the dataset's transitions whose logged inputs the env's actions "
                         "cannot make (beyond +-10 %%)")
    ap.add_argument("--cql-settings", default="d3rlpy", choices=tuple(CQL_SETTINGS),
                    help="cql and cql-td3: ours (TD3's actor, the comparison's gamma) or d3rlpy's CQL (SAC's "
                         "actor, gamma 0.99, CQL-Lagrange: policies.cql.D3RLPY)")
    ap.add_argument("--horizon", type=int, default=5, help="the hybrid's imagined horizon H")
    ap.add_argument("--penalty", type=float, help="the hybrids' MOPO coefficient (default HybridConfig's)")
    ap.add_argument("--cut", type=float, help="the hybrids' MOReL threshold (default HybridConfig's)")
    ap.add_argument("--wm-batch", type=int, default=32,
                    help="the hybrid's start points per actor update")
    ap.add_argument("--warmup-batches", type=int, default=16,
                    help="the hybrid's imagined warm-up batches")
    ap.add_argument("--select", type=int, help="logged windows that rate the hybrid's snapshots (0: keep the last "
                                               "actor; default HybridConfig's)")
    ap.add_argument("--judges", help="world models that also rate the hybrids' snapshots, the kept one the best by "
                                     "its lowest rating (HybridConfig.judges; default none)")
    ap.add_argument("--work", default="agents-work", help="cache of the trained runs")
    ap.add_argument("--keep-stale", action="store_true",
                    help="read back cached runs that other code trained (their record's code fingerprint is not "
                         "today's) instead of training them again; the README names them")
    ap.add_argument("--reuse", action="append", default=[], metavar="RESULTS_JSON",
                    help="an earlier comparison's results.json: its methods whose configs, training seeds, held-out "
                         "seeds and reference rows are this one's are taken from it, not trained again (repeatable)")
    ap.add_argument("--out", default=str(REPO / "results" / "agents-v3"))
    ap.add_argument("--backend", default="local", choices=BACKENDS,
                    help="run the independent (method, seed) runs one after another here, or as Ray tasks")
    ap.add_argument("--address", help="a running Ray cluster's address (with --backend ray; --work must be on a "
                                      "filesystem every node sees)")
    return ap


def configs_from_args(args: argparse.Namespace, eval_seeds: list[int]) -> dict[str, AgentConfig]:
    """Every method's config (seed 0) from the parsed command line; ValueError from a config's own check."""
    return method_configs(args.online_batches, args.envs, args.updates_per_step, tuple(eval_seeds),
                          args.world_fno, args.world_mlp, args.dataset,
                          str(Path(args.root).resolve()) if args.root else None,
                          {"updates": args.cql_updates, "penalty_batch": args.penalty_batch,
                           "drop_clipped": args.drop_clipped, "target_gap": args.target_gap},
                          {"horizon": args.horizon, "wm_batch": args.wm_batch, "penalty": args.penalty,
                           "cut": args.cut,
                           "warmup_batches": args.warmup_batches, "select": args.select,
                           "judges": args.judges},
                          cql_settings=args.cql_settings, world_lstm=args.world_lstm,
                          world_combo=args.world_combo)


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)     # the command the README records
    try:
        check_backend(args.backend, args.address)
    except BackendError as exc:
        ap.error(str(exc))
    set_threads(1)
    try:
        main_seeds = [int(s) for s in args.seeds.split(",")]
        own = {}
        for item in args.method_seeds:
            method, _, lst = item.partition("=")
            own[method] = [int(s) for s in lst.split(",")]
    except ValueError:
        ap.error("--seeds takes comma-separated integers, --method-seeds METHOD=comma-separated integers")
    try:
        eval_seeds = parse_seeds(args.eval_seeds)
    except UsageError as exc:
        ap.error(f"--eval-seeds: {exc}")
    try:
        dev_seeds = parse_seeds(args.dev_seeds) if args.dev_seeds else []
    except UsageError as exc:
        ap.error(f"--dev-seeds: {exc}")
    if set(dev_seeds) & set(eval_seeds):
        ap.error("--dev-seeds: the development seeds must not be held-out seeds")
    try:
        configs = configs_from_args(args, eval_seeds)
    except ValueError as exc:                   # a config's own check (e.g. --horizon 0)
        ap.error(str(exc))
    names = args.methods.split(",")
    try:
        configs = {**configs, **{n: variant(configs, n) for n in names}}
    except ValueError as exc:
        ap.error(f"--methods: {exc}")
    if set(own) - set(names):
        ap.error(f"--method-seeds: {', '.join(sorted(set(own) - set(names)))} not among --methods")
    seeds = {n: own.get(n, main_seeds) for n in names}
    prevs = []
    for f in args.reuse:
        try:
            prevs.append((f, json.loads(Path(f).read_text())))
        except (OSError, ValueError) as exc:
            ap.error(f"--reuse {f}: not a readable results.json ({exc.__class__.__name__})")
    work = Path(args.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    train_seeds = [TRAIN_SEED0 + i for i in range(args.online_batches)]
    refs_file = work / f"references-{_tag([eval_seeds, train_seeds])}.json"
    t0 = time.perf_counter()
    timings, taken = {}, {}          # taken: method -> (path, results) of the earlier comparison it comes from
    if prevs:                       # the reference rows first: a method is reused only on the same rows
        (refs,) = run_jobs(job, [("references", refs_file, eval_seeds, train_seeds, dev_seeds)], args.backend, args.address)
        timings["references"] = refs.pop("job_seconds", 0.0)
        dev_recipe = refs.pop("dev_recipe", None)
        recorded = json.loads(json.dumps({n: asdict(configs[n]) for n in names}))      # as results.json holds them
        for f, prev in prevs:
            for n in reusable(prev, recorded, seeds, eval_seeds, refs):
                if n not in taken:
                    taken[n] = (f, prev)
                    log(f"[{n}] taken from {f}: the same config, seeds and references")
    reused = {n: prev["analysis"]["methods"][n] for n, (_, prev) in taken.items()}
    plan = []                      # (method, cfg), in the order of --methods and its seeds
    for name in (n for n in names if n not in reused):
        for s in seeds[name]:
            cfg = replace(configs[name], seed=s)
            cql_run = run_folder(work, "cql", replace(configs["cql"], seed=s))
            if name == "cql-td3" and ((cql_run / "state.json").is_file()
                                      or (s in seeds.get("cql", ()) and "cql" not in reused)):
                # the same seed's cql run is this one's offline stage (bit-identical to training it again)
                cfg = replace(cfg, cql=replace(cfg.cql, init=str(cql_run.resolve())))
            plan.append((name, cfg))
    # two waves: a cql-td3 run starts from its cql run, which the first wave trains
    waves = [[p for p in plan if p[1].cql is None or not p[1].cql.init],
             [p for p in plan if p[1].cql is not None and p[1].cql.init]]
    first = [] if prevs else [("references", refs_file, eval_seeds, train_seeds, dev_seeds)]
    done = run_jobs(job, first + [("method", n, c, work, eval_seeds, dev_seeds, args.keep_stale) for n, c in waves[0]], args.backend, args.address)
    if not prevs:
        refs, *done = done
        timings["references"] = refs.pop("job_seconds", 0.0)
        dev_recipe = refs.pop("dev_recipe", None)
    done += run_jobs(job, [("method", n, c, work, eval_seeds, dev_seeds, args.keep_stale) for n, c in waves[1]], args.backend, args.address)
    log(f"all runs in {time.perf_counter() - t0:.0f} s ({args.backend})")
    methods = {name: [] for name in names}
    for (name, _), rec in sorted(zip(waves[0] + waves[1], done), key=lambda x: plan.index(x[0])):
        timings[name] = timings.get(name, 0.0) + rec.pop("job_seconds")
        methods[name].append(rec)
    runs = {n: taken[n][1]["runs"][n] if n in taken else [{k: v for k, v in r.items() if k not in ("eval", "dev")} for r in rs]
            for n, rs in methods.items()}
    ratings = cross_ratings(waves[0] + waves[1], done, work, eval_seeds, log)
    res = {"references": refs, "analysis": analyse(methods, refs, args.envs, reused, seeds),
           "configs": {n: asdict(configs[n]) for n in names}, "seeds": seeds, "eval_seeds": eval_seeds,
           "runs": runs, "reused": {n: f for n, (f, _) in taken.items()}, "code": code_fingerprint()}
    if ratings["methods"]:
        res["ratings"] = ratings
    if dev_recipe is not None:
        res["development"] = development(methods, dev_recipe, seeds, res["configs"])
    out = Path(args.out)
    with atomic_folder(out, replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(res, indent=1))
        figure(tmp / "learning_curves.png", res)
        write_readme(tmp / "README.md", res, args, seeds, eval_seeds, timings)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
