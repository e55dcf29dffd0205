"""A peer run: d3rlpy's CQL on the same transitions as ours, both evaluated by our protocol on the same seeds.

d3rlpy (https://github.com/takuseno/d3rlpy) is the reference implementation
offline-RL users reach for. This script reads a pendata dataset through
``pendata.transitions`` (the env's observation layout and deviation actions,
the same call our CQL's offline stage makes), trains d3rlpy's ``CQL`` with
its documented defaults (``CQLConfig()``: conservative weight 5, 10 sampled
actions, gamma 0.99, batch 256, two critics, a tanh-squashed Gaussian actor)
plus a standardising observation scaler (our observations are raw plant
units, up to 1e5 for V and Wt, and d3rlpy's default is no scaling), snapshots
it after each budget in ``--steps`` gradient steps, and evaluates every
snapshot, our published ``cql-pensim-v1`` and the recipe by
``policies.evaluate.run_policy`` on the held-out seeds (101-120; never tuned
on). Writes ``results/peers-v1/``: ``results.json`` and ``README.md`` (the
table, paired differences by seed with 95 % t-intervals, wall times, gradient
steps and the versions that resolved together), all written here.

d3rlpy 2.8.1 (the newest) pins gymnasium==1.0.0, which lacks the
``gymnasium.vector.AutoresetMode`` our vector env needs (1.1 on): the two do
not resolve together. d3rlpy's offline CQL does not touch gymnasium's vector
API, so it is installed without its pins, beside the toolkit in its own venv:

    python -m venv --system-site-packages peers && peers/bin/pip install -e ".[peers]"
    peers/bin/pip install --no-deps d3rlpy==2.8.1
    peers/bin/python scripts/peer_d3rlpy.py [--dataset pensim/indpensim-excite-env] [--root DIR]
                                            [--steps 5000,50000] [--eval-seeds 101-120] [--out results/peers-v1]
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


class D3rlpyPolicy:
    """A trained d3rlpy algorithm as one of our policies (deterministic actions, the online observations)."""

    obs = "online"
    model_steps = 0

    def __init__(self, algo, name: str):
        self.algo, self.name = algo, name

    def reset(self, env) -> None:
        pass

    def act(self, obs: np.ndarray, env) -> np.ndarray:
        return np.clip(self.algo.predict(np.asarray(obs, dtype=np.float32)), -1.0, 1.0)


def mdp_dataset(tr):
    """The transitions as a d3rlpy MDPDataset: one episode per batch, the batch's end a terminal (the env
    terminates there; nothing follows it), so no transition needs an observation the arrays lack."""
    import d3rlpy

    terminals = tr.terminations.astype(np.float32)
    timeouts = tr.truncations.astype(np.float32)
    return d3rlpy.dataset.MDPDataset(observations=tr.observations, actions=tr.actions, rewards=tr.rewards,
                                     terminals=terminals, timeouts=timeouts,
                                     action_space=d3rlpy.constants.ActionSpace.CONTINUOUS)


def evaluation(policy, seeds: list[int]) -> dict:
    from policies.evaluate import run_policy

    t0 = time.perf_counter()
    ev = run_policy(policy, seeds, obs="online")
    ev.pop("traces", None)
    return {"yield_kg": [b["yield_kg"] for b in ev["per_batch"]], "summary": ev["summary"],
            "eval_seconds": time.perf_counter() - t0}


def paired(a, b) -> dict:
    from policies.metrics import paired_interval

    m, lo, hi = paired_interval(a, b)
    d = np.asarray(a) - np.asarray(b)
    return {"mean": m, "ci95": [lo, hi], "wins": int(np.sum(d > 0)), "n": int(d.size)}


def versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("d3rlpy", "torch", "gymnasium", "numpy", "pendata"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def write_readme(path: Path, res: dict) -> None:
    rows, rec = res["rows"], res["rows"]["recipe"]["yield_kg"]
    L = ["# Peer run: d3rlpy's CQL beside ours (written by `scripts/peer_d3rlpy.py`)", "",
         f"Both trained offline on `{res['dataset']['id']}` (fingerprint `{res['dataset']['fingerprint']}`), split "
         f"`{res['dataset']['split']}`: {res['transitions']:,} transitions in {res['episodes']} batches through "
         "`pendata.transitions` (the env's online observations, deviation actions in [-1, 1], rewards kg per step); "
         f"evaluated by `policies.evaluate.run_policy` on held-out seeds {res['eval_seeds'][0]}-{res['eval_seeds'][-1]} "
         f"({len(res['eval_seeds'])} batches, never tuned on).", "",
         "| policy | gradient steps | train wall (s) | yield (kg) | vs recipe (kg) | 95 % CI | wins |",
         "|---|---:|---:|---:|---:|---|---:|"]
    for name, r in rows.items():
        y = np.asarray(r["yield_kg"])
        p = paired(y, rec) if name != "recipe" else None
        L.append(f"| {name} | {r.get('steps', 0):,} | {r.get('train_seconds', 0.0):,.0f} | {y.mean():.1f} ± {y.std(ddof=1):.1f} | "
                 + (f"{p['mean']:+.1f} | [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}] | {p['wins']}/{p['n']} |" if p
                    else "0.0 | | |"))
    L += ["", "Paired by seed, d3rlpy minus ours (mean kg, 95 % t-interval, seeds where d3rlpy is better):", "",
          "| d3rlpy | " + " | ".join(res["versus_ours"][next(iter(res["versus_ours"]))]) + " |",
          "|---|" + "---|" * len(res["versus_ours"][next(iter(res["versus_ours"]))])]
    for name, per in res["versus_ours"].items():
        L.append(f"| {name} | " + " | ".join(f"{p['mean']:+.1f} [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}], "
                                            f"{p['wins']}/{p['n']}" for p in per.values()) + " |")
    L += ["", "## Verdict", ""]
    for name, per in res["versus_ours"].items():
        steps = rows[name]["steps"]
        for o, p in per.items():
            if rows[o]["steps"] != steps:
                continue
            lo, hi = p["ci95"]
            word = ("d3rlpy's is better" if lo > 0 else "ours is better" if hi < 0 else "the two are not told apart")
            L.append(f"- At {steps:,} gradient steps each, {word}: d3rlpy minus ours {p['mean']:+.1f} kg "
                     f"[{lo:+.1f}, {hi:+.1f}].")
    by_steps = sorted((r["steps"], n) for n, r in rows.items() if n.startswith("ours"))
    if len(by_steps) > 1:
        first, last = (rows[n] for _, n in (by_steps[0], by_steps[-1]))
        L.append(f"- Ours from {by_steps[0][0]:,} to {by_steps[-1][0]:,} updates: "
                 f"{np.mean(first['yield_kg']):.1f} -> {np.mean(last['yield_kg']):.1f} kg; d3rlpy's over its budgets: "
                 + " -> ".join(f"{np.mean(r['yield_kg']):.1f}" for n, r in rows.items() if n.startswith("d3rlpy"))
                 + " kg.")
    L += ["- Where the two differ (what could explain a gap; not isolated by this run): d3rlpy's CQL is SAC-based "
          "(a stochastic tanh-Gaussian actor with a learned entropy temperature, the penalty's logsumexp over "
          "uniform and policy actions with importance weights) where ours is TD3's deterministic actor with the "
          "penalty on its twin critics; its conservative weight is on raw rewards (ours: alpha 1 at reward scale "
          "0.1, i.e. 10 on raw rewards, twice as conservative); gamma 0.99 against 0.995; actor learning rate 1e-4 "
          "against 3e-4; the penalty on the whole mini-batch against 64 of its states."]
    L += ["", "## Setup", "",
          f"- d3rlpy: `CQLConfig()` defaults ({', '.join(f'{k} {v}' for k, v in res['d3rlpy_config'].items())}) plus "
          "`StandardObservationScaler` fitted on the dataset; seed " f"{res['seed']}; device CPU, "
          f"{res['threads']} torch thread(s)" + (f"; its rows are the earlier run's of this exact config, read back "
                                                 f"from `results.json` ({res['d3rlpy_reused']})" if res.get("d3rlpy_reused")
                                                 else "") + "."]
    for name, o in res["ours"].items():
        L.append(f"- {name}: {o['updates']:,} updates, trained in {o['train_seconds']:,.0f} s on "
                 f"`{o['dataset']}`: CQL(H) on TD3's twin critics, alpha {o['alpha']}, {o['samples']} sampled "
                 f"actions (penalty on {o['penalty_batch']} states per mini-batch), gamma {o['gamma']}, reward scale "
                 f"{o['reward_scale']}, batch {o['batch_size']}; evaluated here by the same call as d3rlpy's.")
    L += ["- versions that resolved together: " + ", ".join(f"{k} {v}" for k, v in res["versions"].items()) + ".",
          "", f"Command: `{res['command']}`.", ""]
    L += res["notes"]
    path.write_text("\n".join(L) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="pensim/indpensim-excite-env",
                    help="the offline data (default: the one cql-pensim-v1 was trained on)")
    ap.add_argument("--root", help="dataset root (default $PENDATA_HOME, else ./datasets)")
    ap.add_argument("--split", default="train", help="the split both train on")
    ap.add_argument("--steps", default="5000,50000",
                    help="d3rlpy's gradient-step budgets, ascending: a snapshot is evaluated after each")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--eval-seeds", default="101-120")
    ap.add_argument("--ours", default="cql-pensim-v1",
                    help="our CQL policies, comma-separated (zoo names or run folders)")
    ap.add_argument("--out", default=str(REPO / "results" / "peers-v1"))
    args = ap.parse_args()
    try:
        budgets = [int(s) for s in args.steps.split(",")]
        if budgets != sorted(set(budgets)) or budgets[0] < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--steps must be ascending positive integers (got {args.steps!r})")
    try:
        import d3rlpy
    except ImportError:
        ap.error("d3rlpy is not installed: pip install -e '.[peers]' && pip install --no-deps d3rlpy==2.8.1 "
                 "(in its own venv, see this script's help)")
    import torch

    from pendata.cli import UsageError, parse_seeds
    from pendata.store import atomic_folder
    from pendata.transitions import TransitionsError, transitions
    from policies import load_pretrained
    from policies.baselines import RecipePolicy

    try:
        eval_seeds = parse_seeds(args.eval_seeds)
    except UsageError as exc:
        ap.error(f"--eval-seeds: {exc}")
    torch.set_num_threads(args.threads)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    try:
        tr = transitions(args.dataset, split=args.split, obs="online", root=args.root)
        ours = {name: load_pretrained(name) for name in args.ours.split(",")}
    except (TransitionsError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    log(tr.summary())

    cfg = d3rlpy.algos.CQLConfig(observation_scaler=d3rlpy.preprocessing.StandardObservationScaler())
    fields = ("conservative_weight", "n_action_samples", "gamma", "batch_size", "n_critics", "actor_learning_rate",
              "critic_learning_rate", "tau")
    # d3rlpy's rows are a function of this key: a rerun with the same one reads them back instead of training
    key = {"dataset": tr.source.get("fingerprint"), "split": args.split, "steps": budgets, "seed": args.seed,
           "threads": args.threads, "eval_seeds": eval_seeds, "d3rlpy": versions()["d3rlpy"],
           "config": {k: getattr(cfg, k) for k in fields}}
    previous = Path(args.out) / "results.json"
    old = json.loads(previous.read_text()) if previous.is_file() else {}
    rows = {"recipe": evaluation(RecipePolicy(), eval_seeds)}
    labels = {}
    for name, pol in ours.items():
        rec = pol.config.training            # its training config and record, as its checkpoint keeps them
        labels[name] = f"ours: {name}" if "/" not in name else f"ours: {rec['record']['updates']:,} updates"
        rows[labels[name]] = {**evaluation(pol, eval_seeds), "steps": rec["record"]["updates"],
                              "train_seconds": rec["record"]["train_seconds"]}
    reused = None
    if old.get("d3rlpy_key") == key:
        reused = old.get("d3rlpy_reused") or old.get("command")
        rows.update({n: r for n, r in old["rows"].items() if n.startswith("d3rlpy")})
        log(f"d3rlpy rows read back from {previous} (the same config)")
    else:
        d3rlpy.seed(args.seed)
        dataset = mdp_dataset(tr)
        algo = cfg.create(device="cpu:0")
        done, spent = 0, 0.0
        for n in budgets:
            t0 = time.perf_counter()
            algo.fit(dataset, n_steps=n - done, n_steps_per_epoch=n - done, show_progress=False,
                     save_interval=10 ** 9, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
            spent += time.perf_counter() - t0
            done = n
            name = f"d3rlpy CQL, {n:,} steps"
            rows[name] = {**evaluation(D3rlpyPolicy(algo, name), eval_seeds), "steps": n, "train_seconds": spent}
            log(f"{name}: {np.mean(rows[name]['yield_kg']):.1f} kg after {spent:.0f} s of training")

    def ours_setup(pol) -> dict:
        rec = pol.config.training
        return {"updates": rec["record"]["updates"], "train_seconds": rec["record"]["train_seconds"],
                "dataset": rec["record"]["offline_dataset"]["id"], "alpha": rec["cql"]["alpha"],
                "samples": rec["cql"]["samples"], "penalty_batch": rec["cql"]["penalty_batch"],
                "gamma": rec["td3"]["gamma"], "reward_scale": rec["td3"]["reward_scale"],
                "batch_size": rec["td3"]["batch_size"]}

    res = {"dataset": tr.source, "transitions": len(tr), "episodes": len(tr.episode_ids), "eval_seeds": eval_seeds,
           "seed": args.seed, "threads": args.threads, "rows": rows, "d3rlpy_key": key, "d3rlpy_reused": reused,
           "versus_ours": {n: {labels[o]: paired(r["yield_kg"], rows[labels[o]]["yield_kg"]) for o in ours}
                           for n, r in rows.items() if n.startswith("d3rlpy")},
           "d3rlpy_config": key["config"], "ours": {labels[o]: ours_setup(p) for o, p in ours.items()},
           "versions": versions(), "command": "python scripts/peer_d3rlpy.py " + " ".join(sys.argv[1:]),
           "notes": ["d3rlpy went in with `pip install --no-deps d3rlpy==2.8.1` beside the `peers` extra: its "
                     "gymnasium==1.0.0 pin and our gymnasium>=1.1 do not resolve together (see the script's help).",
                     "Each budget's row is one d3rlpy run continued (`fit` again on the same algorithm), evaluated "
                     "after that many gradient steps; the wall time is training only, cumulative.",
                     "Train wall times are as each run recorded them on 2 CPU cores; a run that shared the machine "
                     "with another job reads longer than it would alone."]}
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(res, indent=1) + "\n")
        write_readme(tmp / "README.md", res)
    print((Path(args.out) / "README.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
