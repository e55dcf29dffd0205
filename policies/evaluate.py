"""One protocol for every policy: the same held-out seeds, the same environment, the same metrics."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from pendata.env import PenSimVectorEnv
from pendata.sim.engine import RECORD

from .metrics import DEFAULT_TARGETS, batch_metrics, summarize

_TRACE = ("t_h", "X", "P", "S", "V", "Fs", "viscosity", "yield_kg")


def run_policy(policy, seeds: list[int], obs: str = "online", targets: dict | None = None) -> dict:
    """Run a policy on every seed (as one vector environment); metrics per batch and summarised."""
    env = PenSimVectorEnv(len(seeds), obs=obs)
    o, _ = env.reset(seed=list(seeds))
    policy.reset(env)
    rows = [env.rows]
    t0 = time.perf_counter()
    done = np.zeros(len(seeds), dtype=bool)
    while not done.all():
        o, _, term, _, info = env.step(policy.act(o, env))
        rows.append(env.rows)
        done |= term
    seconds = time.perf_counter() - t0
    rec = np.stack(rows, axis=1)                             # (B, steps + 1, RECORD)
    t_h = np.arange(rec.shape[1]) * env.dt_h
    per_batch, traces = [], []
    for i, s in enumerate(seeds):
        cols = {c: rec[i, :, RECORD.index(c)] for c in _TRACE if c != "t_h"}
        cols["t_h"] = t_h
        m = batch_metrics(cols, targets or DEFAULT_TARGETS, int(info["constraint_violations"][i]))
        m["seed"] = int(s)
        per_batch.append(m)
        traces.append(cols)
    summary = summarize([{k: v for k, v in m.items() if k != "seed"} for m in per_batch])
    return {"policy": policy.name, "seeds": [int(s) for s in seeds], "obs": obs, "per_batch": per_batch,
            "summary": summary, "seconds_per_batch": seconds / len(seeds),
            "model_steps_per_batch": policy.model_steps / len(seeds), "traces": traces}


def recipe_run(seeds: list[int]) -> dict:
    """``run_policy`` of the recipe on ``seeds``. The recipe reads no observation, so its batches are the same on
    every observation set: it runs on the online set, which needs no estimator (the estimated set's UKF is most
    of an evaluation's time)."""
    from .baselines import RecipePolicy

    return run_policy(RecipePolicy(), seeds, obs="online")


def versus(result: dict, base: dict) -> dict:
    """A policy's yield against a reference run on the same seeds: mean and std of the paired gain (kg), wins."""
    if result["seeds"] != base["seeds"]:
        raise ValueError("the two runs are on different seeds")
    d = np.array([a["yield_kg"] - b["yield_kg"] for a, b in zip(result["per_batch"], base["per_batch"])])
    ref = base["summary"]["yield_kg"]["mean"]
    return {"gain_kg": float(d.mean()), "gain_std_kg": float(d.std(ddof=1)) if d.size > 1 else 0.0,
            "gain_pct": float(d.mean() / ref * 100), "wins": int((d > 0).sum()), "n": int(d.size)}


def table(results: list[dict]) -> str:
    """A markdown table of mean +- std per policy."""
    keys = ["yield_kg", "final_P_g_L"] + [k for k in results[0]["summary"] if k.split("_")[0] in ("X", "P")
                                         and k not in ("final_P_g_L",)] + ["constraint_violations"]
    head = "| policy | " + " | ".join(keys) + " | s/batch |"
    lines = [head, "|---|" + "---:|" * (len(keys) + 1)]
    for r in results:
        s = r["summary"]
        cells = [f"{s[k]['mean']:.4g} +- {s[k]['std']:.3g}" for k in keys]
        lines.append(f"| {r['policy']} | " + " | ".join(cells) + f" | {r['seconds_per_batch']:.2f} |")
    return "\n".join(lines)


def figure(path, results: list[dict]) -> None:
    """Trajectories of each policy against the recipe's, seed by seed (first four seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pendata.store import atomic_path

    chans = [("P", "P [g/L]"), ("X", "X [g/L]"), ("Fs", "Fs [L/h]"), ("V", "V [L]")]
    n = min(4, len(results[0]["seeds"]))
    names = [r["policy"] for r in results]
    # one policy run on two observation sets (the MPC over a model, oracle and estimated) is two lines
    labels = [f"{r['policy']} ({r['obs']})" if names.count(r["policy"]) > 1 else r["policy"] for r in results]
    fig, axes = plt.subplots(len(chans), n, figsize=(3.6 * n, 8), squeeze=False, constrained_layout=True)
    for j in range(n):
        for r, name in zip(results, labels):
            tr = r["traces"][j]
            for i, (c, label) in enumerate(chans):
                axes[i, j].plot(tr["t_h"][1:], tr[c][1:], lw=1, label=name)
                axes[i, j].set_ylabel(label, fontsize=8)
        axes[0, j].set_title(f"seed {results[0]['seeds'][j]}", fontsize=9)
        axes[-1, j].set_xlabel("t [h]", fontsize=8)
    axes[0, 0].legend(fontsize=7)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


#: the file in a trained policy's folder that holds its final evaluation (``run_policy``'s record without the
#: traces), written by training so that a comparison on the same seeds need not run it again
EVALUATION = "evaluation.json"


def write_evaluation(folder: str | Path, ev: dict) -> None:
    """``run_policy``'s record ``ev`` without its traces into ``folder`` (being written)."""
    (Path(folder) / EVALUATION).write_text(json.dumps({k: v for k, v in ev.items() if k != "traces"}, indent=1))


def saved_evaluation(folder: str | Path, seeds, obs: str) -> dict | None:
    """The evaluation training wrote into a policy folder if it is of ``seeds`` under ``obs``; else None
    (none written, unreadable, or of other seeds)."""
    try:
        ev = json.loads((Path(folder) / EVALUATION).read_text())
    except (OSError, ValueError):
        return None
    ok = isinstance(ev, dict) and ev.get("seeds") == [int(s) for s in seeds] and ev.get("obs") == obs
    return ev if ok else None
