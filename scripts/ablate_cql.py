"""Which of our CQL's settings hold it back? An ablation toward d3rlpy's, on development seeds.

results/peers-v1 found d3rlpy's CQL climbing from -57 to +182 kg over the
recipe between 5,000 and 15,000 gradient steps where ours fell from -9.5 to
-83 kg, and listed where the two differ. This script trains our ``cql``
(offline, the dataset alone, one seed) once per variant, each variant the
baseline with one or more of those settings moved to d3rlpy's, snapshots the
actor every ``--every`` updates and runs it on the development seeds
(default 201-210) beside the recipe on the same seeds. The held-out seeds
101-120 are refused here: a variant chosen on them would be tuned on them.

Writes ``results/cql-ablation-v1``: ``results.json``, ``README.md`` (written
here), ``curves.png``. Each variant's run is cached under ``--work`` by a
hash of its config, so an interrupted ablation continues where it stopped;
a run other code trained (``policies.train.code_fingerprint``) is trained
again unless ``--keep-stale``.
``--backend ray`` runs the variants in parallel (one CPU each).

    python scripts/ablate_cql.py [--variants base,gamma,alpha,...] [--updates 15000] [--every 2500]
                                 [--dev-seeds 201-210] [--dataset pensim/indpensim-excite-env] [--root DIR]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from pendata.cli import UsageError, parse_seeds
from pendata.parallel import BACKENDS, BackendError, check_backend, run_jobs, set_threads
from pendata.store import StoreError, atomic_folder, atomic_path, resolve
from policies.cql import D3RLPY, CQLConfig
from policies.metrics import paired_interval as paired
from policies.td3 import TD3Config
from policies.train import AgentConfig, code_fingerprint, train_agent

REPO = Path(__file__).resolve().parent.parent
HELD_OUT = set(range(101, 121))

#: COMBO's variants: sac-fixed-drop-clipped's CQL with the default dataset's own world model, read through the
#: world model's view from the UKF's estimates (a fourth entry: the run's own fields)
#: d3rlpy's CQL at a fixed alpha on the data without its clipped transitions (sac-fixed-drop-clipped's)
_FIXED = {**D3RLPY[1], "target_gap": 0.0, "drop_clipped": True}
_COMBO = {**_FIXED, "model": "fno-pensim-v1"}
_LONG = {"rollout_length": 50, "rollout_starts": 100}
_ESTIMATED = {"obs": "estimated"}
#: each variant: (what it moves toward d3rlpy's CQLConfig defaults, TD3Config changes, CQLConfig changes).
#: d3rlpy's conservative_weight 5 is on raw rewards; ours act on rewards x 0.1 (TD3's reward scale). Scaling
#: the weight alone (alpha 0.5) leaves the logsumexp's temperature at 1 on Q values ten times smaller:
#: "scale" moves both, which is d3rlpy's critic objective exactly
VARIANTS = {
    "base": ("cql-pensim-v1's settings", {}, {}),
    "gamma": ("gamma 0.99 (ours 0.995)", {"gamma": 0.99}, {}),
    "alpha": ("alpha 0.5 (ours 1.0), the temperature left at 1", {}, {"alpha": 0.5}),
    "lr-actor": ("actor learning rate 1e-4 (ours 3e-4)", {"lr_actor": 1e-4}, {}),
    "full-penalty": ("the penalty on the whole mini-batch (ours: 64 of its 256 states)", {}, {"penalty_batch": 0}),
    "all": ("gamma, alpha and actor learning rate together", {"gamma": 0.99, "lr_actor": 1e-4}, {"alpha": 0.5}),
    # the logsumexp is not scale-free: on Q values ten times smaller (our reward scale) the same temperature
    # makes it a softer maximum. With Q = Q_raw / 10, temperature 0.1 gives 0.1 * lse(Q_raw - log mu) - Q_raw / 10,
    # d3rlpy's penalty / 10, and alpha 0.5 then weighs it against the TD error (/ 100) as d3rlpy's 5 does
    "scale": ("d3rlpy's penalty exactly at our reward scale: alpha 0.5 at temperature 0.1 (ours 1.0 at 1.0)", {},
              {"alpha": 0.5, "temperature": 0.1}),
    "scale-all": ("the scaled penalty with gamma 0.99 and actor lr 1e-4", {"gamma": 0.99, "lr_actor": 1e-4},
                  {"alpha": 0.5, "temperature": 0.1}),
    # CQL as its paper built it and d3rlpy runs it is SAC-based: the one structural difference left after
    # "scale-all". "gaussian" swaps in SAC's actor alone (d3rlpy updates it, and the targets, every critic
    # step); "sac" is d3rlpy's CQLConfig whole (policies.cql.D3RLPY, whose comment converts it to our units)
    "gaussian": ("SAC's tanh-Gaussian actor and entropy temperature, updated every step, on the scaled penalty",
                 {"policy_delay": 1}, {"actor": "gaussian", "alpha": 0.5, "temperature": 0.1}),
    "sac": ("d3rlpy's CQL: the Gaussian actor, gamma 0.99, actor lr 1e-4, the scaled penalty under CQL-Lagrange",
            *D3RLPY),
    "sac-drop-clipped": ("d3rlpy's CQL on the dataset without its clipped transitions (logged inputs beyond the "
                         "env's +-10 %)", D3RLPY[0], {**D3RLPY[1], "drop_clipped": True}),
    # under CQL-Lagrange the penalty sits below d3rlpy's threshold on this data and alpha decays (0.5 to 0.12
    # over 15,000 updates on the default dataset): the same at a fixed weight, d3rlpy's 0.5 and four times it
    "sac-fixed-drop-clipped": ("sac-drop-clipped at a fixed alpha 0.5 (no CQL-Lagrange)", D3RLPY[0],
                               _FIXED),
    "sac-fixed2-drop-clipped": ("sac-drop-clipped at a fixed alpha 2.0 (no CQL-Lagrange)", D3RLPY[0],
                                {**_FIXED, "alpha": 2.0}),
    # COMBO (policies.combo): the same CQL with a world model trained on the same dataset; its actor reads the
    # model's view of the state, on the plant from the UKF's estimates (the hybrid agent's observation)
    "combo": ("sac-fixed-drop-clipped with COMBO: 5-step rollouts of fno-pensim-v1 (trained on the default "
              "dataset) as half of each mini-batch, the penalty's logsumexp at the mixed batch's states; obs "
              "estimated", D3RLPY[0], _COMBO, _ESTIMATED),
    "combo-alpha2": ("combo at four times the penalty's weight (alpha 2.0, sac-fixed2-drop-clipped's)", D3RLPY[0],
                     {**_COMBO, "alpha": 2.0}, _ESTIMATED),
    # combo's policy moved Fg down and pressure up, which its own world model rated -243 kg over the batch
    # (results/combo-promise-v1): the critic, not the model, misled; 5 steps are an hour of a 230-h batch, so
    # the critics saw the model's answer only through their own bootstrapped values. 50 steps (10 h) each,
    # from a tenth as many starts (the same transitions per round)
    "combo-long": ("combo with 50-step rollouts from 100 starts a round (10 h each, the same transitions)",
                   D3RLPY[0], {**_COMBO, **_LONG}, _ESTIMATED),
    "combo-long-alpha2": ("combo-long at alpha 2.0", D3RLPY[0], {**_COMBO, **_LONG, "alpha": 2.0}, _ESTIMATED),
    # the default dataset cannot tell the sign of any input's credit (results/data-response-v1), and the
    # actors above spend their freedom on the inputs whose effect is smallest (Fg, pressure; combo-promise-v1):
    # the same CQL free to move the sugar feed alone, the input with the largest effect late in the batch, and
    # with the oil feed beside it (the second largest), the other inputs at the recipe
    "sac-fixed-fs": ("sac-fixed-drop-clipped moving the sugar feed Fs alone (the other inputs at the recipe)",
                     D3RLPY[0], _FIXED, {"moves": "Fs"}),
    "sac-fixed-fs-foil": ("sac-fixed-drop-clipped moving the sugar and oil feeds Fs and Foil alone", D3RLPY[0],
                          _FIXED, {"moves": "Fs,Foil"}),
    # both stayed at the recipe (mean |Fs| below 0.05 in every phase): the penalty holds the actor on the
    # data's mode, the recipe's 0 (70 % of the transitions); a fifth and a twenty-fifth of its weight
    "sac-fixed-fs-alpha0.1": ("sac-fixed-fs at alpha 0.1", D3RLPY[0],
                              {**_FIXED, "alpha": 0.1}, {"moves": "Fs"}),
    "sac-fixed-fs-alpha0.02": ("sac-fixed-fs at alpha 0.02", D3RLPY[0],
                               {**_FIXED, "alpha": 0.02},
                               {"moves": "Fs"}),
    # at either weight the actor stayed at the recipe too: at gamma 0.99 the critics look 20 h ahead, where a
    # sugar-feed move has gained little yet (the plant's gain from Fs comes late, results/data-response-v1);
    # the comparison's gamma (0.995, 40 h) and 0.999 (about the batch)
    "sac-fixed-fs-gamma0.995": ("sac-fixed-fs-alpha0.1 at gamma 0.995", {**D3RLPY[0], "gamma": 0.995},
                                {**_FIXED, "alpha": 0.1},
                                {"moves": "Fs"}),
    "sac-fixed-fs-gamma0.999": ("sac-fixed-fs-alpha0.1 at gamma 0.999", {**D3RLPY[0], "gamma": 0.999},
                                {**_FIXED, "alpha": 0.1},
                                {"moves": "Fs"}),
}
#: the full-batch penalty costs 3.4x an update (249 against 73 ms on one thread, measured): 62 CPU-min at
#: 15,000 updates; the 64-state subsample is an unbiased estimate of the same mean, so it runs on request
DEFAULT_VARIANTS = ("base", "gamma", "alpha", "lr-actor", "all", "scale", "scale-all")


def log(s: str) -> None:
    print(s, file=sys.stderr, flush=True)


def variant_config(base: AgentConfig, name: str) -> AgentConfig:
    _, td3, cql, *run = VARIANTS[name]          # a fourth entry changes the run's own fields (obs, moves)
    return replace(base, td3=replace(base.td3, **td3), cql=replace(base.cql, **cql), **(run[0] if run else {}))


def _key(cfg: AgentConfig, every: int, seeds: list[int]) -> str:
    d = asdict(cfg)
    if not cfg.moves:                      # a field added later: cached runs keep their keys
        del d["moves"]
    blob = json.dumps({"cfg": d, "every": every, "seeds": seeds}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def run_folder(work: Path, name: str, cfg: AgentConfig, every: int, seeds: list[int]) -> Path:
    """Where one variant's policy is trained (its curve is cached beside it, the same name + .json)."""
    return work / f"{name}-{_key(cfg, every, seeds)}"


def variant_job(name: str, cfg: AgentConfig, every: int, seeds: list[int], work: Path,
                keep_stale: bool = False) -> dict:
    """Train one variant, its actor run on ``seeds`` after every ``every`` updates; cached under ``work`` (trained
    again where other code trained the cached one, unless ``keep_stale``)."""
    from policies.evaluate import run_policy

    folder = run_folder(work, name, cfg, every, seeds)
    cache = folder.with_name(folder.name + ".json")
    if cache.is_file():
        out = json.loads(cache.read_text())
        if keep_stale or out.get("code") == code_fingerprint():
            return out
        log(f"[{name}] cached under code {out.get('code', 'unrecorded')}, today's is {code_fingerprint()}: "
            "training it again")
        shutil.rmtree(folder, ignore_errors=True)
    set_threads(cfg.threads)
    curve: list[dict] = []

    def snapshot(updates: int, policy) -> None:
        if updates % every == 0 or updates == cfg.cql.updates:
            ev = run_policy(policy, seeds, obs=cfg.obs)
            y = [b["yield_kg"] for b in ev["per_batch"]]
            curve.append({"updates": updates, "yield_kg": y})
            log(f"[{name}] {updates:,} updates: mean yield {np.mean(y):.1f} kg on seeds {seeds[0]}-{seeds[-1]}")

    t0 = time.perf_counter()
    _, record = train_agent(replace(cfg, eval_seeds=tuple(seeds)), folder, log=lambda s: log(f"[{name}] {s}"), on_offline_update=snapshot)
    out = {"name": name, "curve": curve, "seconds": time.perf_counter() - t0,
           "offline_seconds": record["offline_seconds"], "config": asdict(cfg),
           "code": record["code"]}
    with atomic_path(cache) as tmp:
        tmp.write_text(json.dumps(out))
    return out


def recipe_job(seeds: list[int]) -> list[float]:
    from policies.evaluate import recipe_run

    return [b["yield_kg"] for b in recipe_run(seeds)["per_batch"]]


def readme(res: dict, command: str) -> str:
    rec = res["recipe_kg"]
    seeds = res["dev_seeds"]
    budgets = [p["updates"] for p in res["variants"][0]["curve"]]
    lines = ["# CQL ablation toward d3rlpy's settings (written by `scripts/ablate_cql.py`)", "",
             f"Our `cql` trained offline on `{res['dataset']['id']}` (fingerprint `{res['dataset']['fingerprint']}`,"
             f" split train, {res['dataset']['transitions']:,} transitions), training seed 0, once per variant; each "
             f"variant's actor run every {res['every']:,} updates on the development seeds {seeds[0]}-{seeds[-1]} "
             f"({len(seeds)} batches; the held-out seeds 101-120 are not used). Recipe on the same seeds: "
             f"{np.mean(rec):.1f} kg. Cells: mean yield minus the recipe's (kg), paired by seed.", "",
             "| variant | what moves | " + " | ".join(f"{b:,}" for b in budgets) + " | train wall (s) |",
             "|---|---|" + "---:|" * (len(budgets) + 1)]
    for v in res["variants"]:
        cells = [f"{np.mean(p['yield_kg']) - np.mean(rec):+.1f}" for p in v["curve"]]
        lines.append(f"| {v['name']} | {VARIANTS[v['name']][0]} | " + " | ".join(cells)
                     + f" | {v['offline_seconds']:,.0f} |")
    last = {v["name"]: v["curve"][-1]["yield_kg"] for v in res["variants"]}
    lines += ["", f"At {budgets[-1]:,} updates, paired by seed (mean kg, 95 % t-interval, seeds better; the median "
              "gain; the worst seed's gain and that seed's recipe yield):", "",
              "| variant | vs recipe | median | worst seed | vs base |", "|---|---|---:|---|---|"]
    for name, y in last.items():
        m, lo, hi = paired(y, rec)
        d = np.subtract(y, rec)
        w = int(np.argmin(d))
        cell = (f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}], {int(np.sum(d > 0))}/{len(y)} | {np.median(d):+.1f} | "
                f"{d[w]:+.1f} (seed {seeds[w]}, recipe {rec[w]:.0f} kg)")
        if name == "base" or "base" not in last:
            lines.append(f"| {name} | {cell} | |")
            continue
        m2, lo2, hi2 = paired(y, last["base"])
        lines.append(f"| {name} | {cell} | {m2:+.1f} [{lo2:+.1f}, {hi2:+.1f}], "
                     f"{int(np.sum(np.subtract(y, last['base']) > 0))}/{len(y)} |")
    drift = {v["name"]: np.mean(v["curve"][-1]["yield_kg"]) - max(np.mean(p["yield_kg"]) for p in v["curve"])
             for v in res["variants"]}
    gains = {k: paired(y, rec) for k, y in last.items()}
    best = max(gains, key=lambda k: gains[k][0])
    above = [k for k, g in gains.items() if g[1] > 0]
    worst = [seeds[int(np.argmin(np.subtract(y, rec)))] for y in last.values()]
    common = max(set(worst), key=worst.count)
    rank = 1 + int(np.sum(np.asarray(rec) > rec[seeds.index(common)]))
    lines += ["", "## Reading", "",
              f"- Highest mean at {budgets[-1]:,} updates: {best} ({gains[best][0]:+.1f} kg vs the recipe). "
              f"Variants whose 95 % interval lies above the recipe: {', '.join(above) or 'none'}.",
              f"- The worst seed is seed {common} for {worst.count(common)} of {len(worst)} variants; its recipe "
              f"yield ({rec[seeds.index(common)]:.0f} kg) ranks {rank} of {len(seeds)}. Where mean and median part, a few "
              "large losses set the mean."]
    lines += ["", "Fall from each variant's best snapshot to its last (kg): "
              + ", ".join(f"{k} {d:+.1f}" for k, d in drift.items()) + ".", "",
              "## Setup", "",
              f"- Baseline: {res['base_summary']}.",
              f"- Train wall: the offline stage with its snapshot runs, as each run recorded it when it trained "
              f"({res['threads']} torch thread(s) per run on this machine's {res['cpus']} CPUs, sharing them with "
              f"whatever else ran; a run read back from `--work` keeps its own figure; this invocation's backend: "
              f"{res['backend']}).",
              "", f"Command: `{command}`.", "", "![curves](curves.png)", ""]
    return "\n".join(lines)


def figure(path: Path, res: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = np.mean(res["recipe_kg"])
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for v in res["variants"]:
        ax.plot([p["updates"] for p in v["curve"]], [np.mean(p["yield_kg"]) - rec for p in v["curve"]],
                marker="o", label=v["name"])
    ax.axhline(0, color="k", lw=0.8, ls="--", label="recipe")
    ax.set_xlabel("offline gradient updates")
    ax.set_ylabel("mean yield - recipe [kg]")
    ax.legend(fontsize=8)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                     help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--updates", type=int, default=15_000, help="offline gradient updates per variant")
    ap.add_argument("--every", type=int, default=2_500, help="updates between evaluated snapshots")
    ap.add_argument("--dev-seeds", default="201-210", help="development seeds (not 101-120)")
    ap.add_argument("--dataset", default="pensim/indpensim-excite-env", help="offline dataset (cql-pensim-v1's)")
    ap.add_argument("--root", default=None, help="dataset root")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per run")
    ap.add_argument("--work", default="cql-ablation-work", help="cache of the runs")
    ap.add_argument("--keep-stale", action="store_true",
                    help="read back cached runs that other code trained instead of training them again")
    ap.add_argument("--out", default=str(REPO / "results" / "cql-ablation-v1"))
    ap.add_argument("--backend", default="local", choices=BACKENDS)
    ap.add_argument("--address", default=None, help="Ray cluster address (--backend ray)")
    args = ap.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    bad = [v for v in names if v not in VARIANTS]
    if bad or not names:
        ap.error(f"--variants: unknown {', '.join(bad) or '(none)'}; known: {', '.join(VARIANTS)}")
    if args.updates < 1 or args.every < 1:
        ap.error("--updates and --every must be positive")
    try:
        seeds = parse_seeds(args.dev_seeds)
        check_backend(args.backend, args.address)
    except (ValueError, UsageError, BackendError) as exc:
        ap.error(str(exc))
    if HELD_OUT & set(seeds):
        ap.error("--dev-seeds must not include the held-out seeds 101-120")
    try:                                   # a missing dataset is the user's to fix: one line, before any run
        resolve(args.dataset, args.root)
    except (StoreError, ValueError) as exc:
        ap.error(f"--dataset {args.dataset}: {' '.join(str(exc).split())}")
    sys.path.insert(0, str(REPO / "scripts"))
    from agents import GAMMA  # the comparison's gamma, which cql-pensim-v1 trained with

    base = AgentConfig(algo="cql", obs="online", threads=args.threads, td3=TD3Config(gamma=GAMMA),
                       cql=CQLConfig(dataset=args.dataset, root=args.root, updates=args.updates, penalty_batch=64))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    configs = {n: variant_config(base, n) for n in names}
    recipe, *runs = run_jobs(_job, [("recipe", seeds)] + [("variant", n, c, args.every, seeds, work, args.keep_stale)
                                                          for n, c in configs.items()],
                             args.backend, args.address, num_cpus=args.threads)
    log(f"all variants in {time.perf_counter() - t0:.0f} s")
    # the dataset as the training runs read it (every variant reads the same one): from a run's record
    first = run_folder(work, names[0], configs[names[0]], args.every, seeds)
    record = json.loads((first / "config.json").read_text())["training"]["record"]
    res = {"dev_seeds": seeds, "every": args.every, "recipe_kg": recipe, "variants": runs,
           "dataset": {**record["offline_dataset"], "transitions": record["offline_transitions"]}, "backend": args.backend,
           "threads": args.threads, "cpus": os.cpu_count(),
           "base_summary": (f"CQL(H) on TD3's twin critics, alpha {base.cql.alpha}, {base.cql.samples} sampled actions "
                            f"per proposal (penalty on {base.cql.penalty_batch} states per mini-batch), gamma "
                            f"{base.td3.gamma}, actor lr {base.td3.lr_actor}, critic lr {base.td3.lr_critic}, reward "
                            f"scale {base.td3.reward_scale}, batch {base.td3.batch_size}, target noise "
                            f"{base.cql.target_noise} offline")}
    command = "python scripts/ablate_cql.py " + " ".join(argv if argv is not None else sys.argv[1:])
    with atomic_folder(Path(args.out), replace=True) as tmp:
        (tmp / "results.json").write_text(json.dumps(res, indent=1))
        figure(tmp / "curves.png", res)
        (tmp / "README.md").write_text(readme(res, command.strip()))
    print(f"wrote {args.out}")
    return 0


def _job(kind: str, *args):
    return recipe_job(*args) if kind == "recipe" else variant_job(*args)


if __name__ == "__main__":
    sys.exit(main())
