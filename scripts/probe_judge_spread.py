"""Can a judge's disagreement work as a MOPO penalty? The one-step spread of two families along one rollout.

``HybridConfig.judges`` lets a world model of another family rate the hybrid's snapshots by its own
full rollouts. The other way to use it would be inside every imagined step: its members' one-step
predictions, from the own model's imagined history, joining the own members' spread that the MOPO
penalty subtracts. This probe measures what that penalty could see. On logged windows of the own
model's training data (the 8-h windows the warm-up and the selection start from), under the recipe and
under constant actions (the corner an actor found in results/agents-warmup-v1, aeration down alone),
it rolls the own model to the batch's end and, at every step, steps the judge's members from the same
history. It prints, per action, the own model's imagined gain over the recipe, the judge's own
full-rollout gain, and the summed per-step std of the yield over the own members and over the union
(kg, coefficient 1; the hybrid's penalty is 0.25 times it).

    python scripts/probe_judge_spread.py --model fno-pensim-v8 --judge mlp-pensim-v5 --root DATASETS
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

ACTIONS = {                       # deviations in [-1, 1] of Fs, Foil, Fg, pressure, discharge, Fw
    "recipe": [0, 0, 0, 0, 0, 0],
    "corner (Fs+ Foil+ Fg- p- dis+ Fw-)": [1, 1, -1, -1, 1, -1],
    "Fg -10 %": [0, 0, -1, 0, 0, 0],
    "Fg +10 %": [0, 0, 1, 0, 0, 0],
}


def rollout(imag, judge, hist, k0: int, a: np.ndarray) -> dict:
    """The own model's mean rollout under constant actions ``a``; per step the own members' and the union's
    std of the step's yield (kg), the judge stepping from the same history. Sums per window."""
    from operators.base import History
    from operators.surrogate import step_yield_kg

    v = imag.view
    B = hist.states.shape[0]
    states, acts, t = hist.states.clone(), hist.actions.clone(), hist.t.clone()
    loop = imag.loop(hist)
    dt = torch.full((B,), imag.dt_h)
    act = torch.as_tensor(np.tile(np.asarray(a, np.float32), (B, 1)))
    out = {k: np.zeros(B) for k in ("yield", "own_std", "union_std")}
    with torch.no_grad():
        mem, jmem = imag.model.start(hist).memory, judge.start(hist).memory
        s, tk = states[:, -1], t[:, -1]
        for k in range(k0, imag.T):
            u = imag.inputs(torch.full((B,), k), act, loop, s, tk)
            um = u[:, v.model_inputs]
            acts = torch.cat([acts[:, :-1], um[:, None]], dim=1)
            h = History(states, acts, t)
            m, mem = imag.model.member_advance(h, dt, mem)
            mj, jmem = judge.member_advance(h, dt, jmem)
            both = torch.cat([m, mj])
            r = step_yield_kg(s[:, v.iv], s[:, v.ip], both[..., v.iv], both[..., v.ip], um[:, v.idis], imag.dt_h)
            nxt = m.mean(0)
            k_own = m.shape[0]
            out["yield"] += r[:k_own].mean(0).numpy()
            out["own_std"] += r[:k_own].std(0, unbiased=False).numpy()
            out["union_std"] += r.std(0, unbiased=False).numpy()
            tk = tk + imag.dt_h
            states = torch.cat([states[:, 1:], nxt[:, None]], dim=1)
            acts = torch.cat([acts[:, 1:], um[:, None]], dim=1)
            t = torch.cat([t[:, 1:], tk[:, None]], dim=1)
            s = nxt
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fno-pensim-v8")
    ap.add_argument("--judge", default="mlp-pensim-v5")
    ap.add_argument("--windows", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0, help="draws the windows")
    ap.add_argument("--root", help="dataset root (default $PENDATA_HOME, else ./datasets)")
    args = ap.parse_args(argv)
    from operators import load_pretrained
    from operators.base import ModelError
    from pendata.env import PenSimVectorEnv
    from policies.hybrid import Imagination, ModelView, imagined_yield, warmup_windows
    from policies.networks import PolicyError

    torch.set_num_threads(1)
    try:
        model, judge = load_pretrained(args.model), load_pretrained(args.judge)
    except ModelError as exc:
        ap.error(str(exc))
    if (list(model.config.states), list(model.config.actions), model.config.history_hours) != (
            list(judge.config.states), list(judge.config.actions), judge.config.history_hours):
        ap.error(f"{args.judge} does not read {args.model}'s history (states, inputs and window must be the same)")
    env = PenSimVectorEnv(1)
    imag = Imagination(model, ModelView(model), env.recipe, env.dt_h, 1.0, 1.0, 1, 1)
    jimag = Imagination(judge, ModelView(judge), env.recipe, env.dt_h, 1.0, 1.0, 1, 1)
    try:
        hist, k0, source = warmup_windows(model, args.windows, imag.n_hist, np.random.default_rng(args.seed),
                                          args.root)
    except PolicyError as exc:
        ap.error(str(exc))
    print(f"{args.windows} windows of {source.get('id')} (the first {k0 * env.dt_h:g} h), {args.model} rolled to "
          f"the end, {args.judge} stepped from its history; kg per batch, mean over the windows")
    print(f"{'action':<36} {'own gain':>9} {'judge gain':>10} {'own std sum':>12} {'union std sum':>14} "
          f"{'0.25 x union, vs recipe':>24}")
    base = None
    for name, a in ACTIONS.items():
        r = rollout(imag, judge, hist, k0, np.asarray(a, np.float32))
        jy = imagined_yield(jimag, hist, k0, lambda z, k, a=a: np.tile(np.asarray(a, np.float32),
                                                                       (z.shape[0], 1)), 0.0)
        if base is None:
            base = (r, jy)
        gain, jgain = (r["yield"] - base[0]["yield"]).mean(), (jy - base[1]).mean()
        extra = 0.25 * (r["union_std"] - base[0]["union_std"]).mean()
        print(f"{name:<36} {gain:>+9.1f} {jgain:>+10.1f} {r['own_std'].mean():>12.1f} {r['union_std'].mean():>14.1f} "
              f"{extra:>+24.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
