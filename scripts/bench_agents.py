"""The cost of the hybrid agent's actor update against TD3's, and where its time goes.

One TD3 actor update (the critic's value of the actor's action, backward, an
Adam step) against one hybrid actor update (the same plus L_WM: an H-step
imagined rollout of the world model from buffer windows, the critics' value
at its end, backward through all of it), at the same batch. The world
model's share: its H steps inside the rollout (start, then step, as any
family is stepped) and the backward pass through them, timed apart.
Medians of repeated runs in one process.

    python scripts/bench_agents.py [--model fno-pensim-v1] [--batch 256] [--horizon 10] [--repeat 5]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch


def _buffer(model, batches: int = 4):
    """An episode buffer holding a few simulated recipe batches, as the hybrid trainer fills it."""
    from operators.data import simulated_trajectories
    from pendata.env import INPUTS
    from pendata.sim import Engine, Recipe
    from policies.buffer import EpisodeBuffer
    from policies.hybrid import ModelView, plant_inputs

    eng = Engine()
    rows0 = eng.reset(list(range(201, 201 + batches)))
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    rec = eng.run(np.broadcast_to(tab, (batches,) + tab.shape))
    tr = simulated_trajectories(np.concatenate([rows0[:, None], rec], axis=1), eng.dt_h,
                                list(range(batches)), model.config.states, model.config.actions)
    view = ModelView(model)
    T = eng.n_steps
    buf = EpisodeBuffer(len(view.names), 6, len(view.states), len(INPUTS), T, capacity=batches)
    st, t = torch.from_numpy(tr.states), torch.from_numpy(tr.t.astype(np.float32))
    z = torch.stack([view.encode(st[:, i], t[:, i]) for i in range(T + 1)], 1).numpy()
    u = plant_inputs(tr.actions, model)
    slots = buf.begin(batches, {"z": z[:, :1], "states": tr.states[:, :1], "t": tr.t[:, :1], "inputs": u[:, :1]})
    for k in range(T):
        buf.write(slots, k, np.ones(batches, bool), z[:, k + 1], np.zeros((batches, 6), np.float32),
                  np.ones(batches, np.float32), np.zeros(batches, np.float32), tr.states[:, k + 1], u[:, k],
                  tr.t[:, k + 1])
    return buf, view, tab


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="fno-pensim-v1")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from operators import load_pretrained
    from policies.hybrid import HybridConfig, HybridTD3, Imagination
    from policies.td3 import TD3Config

    model = load_pretrained(args.model)
    buf, view, tab = _buffer(model)
    torch.set_num_threads(args.threads)     # the simulator's numba start can reset the OpenMP pool torch reads
    cfg = TD3Config(batch_size=args.batch)
    rng = np.random.default_rng(0)
    agent = HybridTD3(len(view.names), 6, cfg, HybridConfig(horizon=args.horizon, wm_batch=args.batch), seed=0)
    imag = Imagination(model, view, tab, 0.2, 0.995, cfg.reward_scale, args.horizon, args.batch)
    agent.attach(imag, buf, rng)
    obs = buf.sample(args.batch, rng)[0]

    def td3_step():
        loss = agent.actor_loss(obs)
        agent.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        agent.opt_actor.step()

    def hybrid_step():
        loss = agent.hybrid_actor_loss(obs)
        agent.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        agent.opt_actor.step()

    def timed(fn):
        fn()
        out = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
        return statistics.median(out)

    t_td3, t_hyb = timed(td3_step), timed(hybrid_step)
    # the rollout alone: forward through the world model, then the backward pass through it
    fwd, bwd = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        l_wm, _ = imag.loss(buf, rng, agent.actor, (agent.critic1, agent.critic2))
        t1 = time.perf_counter()
        l_wm.backward()
        t2 = time.perf_counter()
        fwd.append(t1 - t0)
        bwd.append(t2 - t1)
        agent.actor.zero_grad(set_to_none=True)
    f, b = statistics.median(fwd), statistics.median(bwd)
    # the world model's own forward passes at this batch (no actor, no critic), with autograd
    from operators.base import History

    e, k = buf.sample_steps(args.batch, rng, first=imag.n_hist - 1)
    rows = k[:, None] + np.arange(-imag.n_hist + 1, 1)[None]
    h = History(torch.from_numpy(buf.states[e[:, None], rows]),
                torch.from_numpy(buf.inputs[e[:, None], rows][..., view.model_inputs]),   # the model's inputs
                torch.from_numpy(buf.t[e[:, None], rows]))
    dt = torch.full((args.batch,), 0.2)
    a = h.actions[:, -1]

    def model_steps():
        """H steps through the stepping contract, as the imagined rollout takes them (a stateful model
        reads its window once, then carries its memory)."""
        roll = model.start(h)
        for _ in range(args.horizon):
            _, roll = model.step(roll, a, dt)
    t_model = timed(model_steps)
    print(f"model {args.model}, batch {args.batch}, H {args.horizon}, {torch.get_num_threads()} thread(s), "
          f"median of {args.repeat}")
    print(f"TD3 actor update:            {t_td3 * 1e3:9.1f} ms")
    print(f"hybrid actor update:         {t_hyb * 1e3:9.1f} ms  ({t_hyb / t_td3:.1f}x TD3's)")
    print(f"  L_WM forward (rollout):    {f * 1e3:9.1f} ms  ({f / t_hyb:.0%} of the update)")
    print(f"  L_WM backward:             {b * 1e3:9.1f} ms  ({b / t_hyb:.0%})")
    print(f"  world model steps alone:   {t_model * 1e3:9.1f} ms  ({t_model / t_hyb:.0%}; H steps at batch "
          f"{args.batch})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
