"""Benchmark the world models: training time of the default FNO and rollout throughput.

Trains the default FNO (``operators train fno`` defaults) on the default
100-batch dataset and reports the wall time against the 10-minute target,
then measures, for each model (the freshly trained FNO and the zoo's), the
batch-steps per second of one-step prediction at batch 1 and 1024 and of a
batched open-loop rollout at batch 1024, next to our compiled simulator
measured in the same process and PenSimPy's 421 batch-steps/s; and the
zoo's FNO reading its window with the other extension (``pad=even`` for the
zero-padded default), for the cost of the mirrored window; and the first FNO
above rolled out through its autograd code path (gradients on, none needed),
the baseline of the buffer-reusing path it takes without autograd. Before
training, a stride-2 training minibatch's windows with the coarse actions
kept (``Trajectories.coarse_actions``) against computed at every call. The
LSTM (the first one named) carrying its memory through a rollout
(``stateful=1``, ``operators.lstm``) beside read window by window: one
training minibatch's rollout with its backward pass, and its throughput.

Ensembles (``--ensembles``, the zoo's v2 ones where published): the rollout
of all K members evaluated together (stacked weights) against the same
members rolled out one after another in the same process (the baseline),
at batch 1024 and 256; the rollout's floating-point rate against a large matrix
product's on the same machine (the ceiling of a network of matrix products);
and the cost of the gradient a hybrid agent takes:
an H = 10 rollout at batch 256 with the gradient of the predicted yield
with respect to the actions, against the same rollout without autograd.

    python scripts/bench_operators.py [--skip-train] [--models fno-pensim-v1,mlp-pensim-v1,lstm-pensim-v1]
                                      [--ensembles fno-pensim-v2,mlp-pensim-v2] [--threads 2]
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from operators import History, load_pretrained
from operators.evaluate import PENSIMPY_STEPS_PER_S, simulator_steps_per_s, throughput
from operators.train import TrainConfig, train
from pendata.generate import GenerateConfig, generate

#: the table's row of the first FNO's autograd code path
AUTOGRAD = "the first fno, autograd code path (rollout baseline)"


def _rollout_inputs(model, batch: int, steps: int):
    """A seeded history window, the training mean actions and intervals for a ``steps``-step rollout."""
    n = model.config.n_history
    g = torch.Generator().manual_seed(0)
    h = History(torch.randn(batch, n, model.n_states, generator=g).abs() * model.state_std + model.state_mean,
                torch.zeros(batch, n, len(model.config.actions)) + model.action_mean,
                torch.arange(n, dtype=torch.float32).repeat(batch, 1) * model.config.train_dt_h)
    fut = torch.zeros(batch, steps, len(model.config.actions)) + model.action_mean
    return h, fut, torch.full((batch, steps), model.config.train_dt_h)


def rollout_steps_per_s(model, batch: int = 1024, steps: int = 50, repeats: int = 3, grad: bool = False) -> float:
    """Batch-steps per second of model.rollout (window shifting included) at this batch size, median of repeats.

    ``grad=True`` runs the rollout with autograd on but nothing requiring a
    gradient: the FNO's autograd code path, the baseline of its in-place one.
    """
    h, fut, dts = _rollout_inputs(model, batch, steps)
    with torch.set_grad_enabled(grad):
        model.rollout(h, fut[:, :2], dts[:, :2])
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.rollout(h, fut, dts)
            rates.append(batch * steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def _inputs(model, batch: int, steps: int):
    n = model.config.n_history
    g = torch.Generator().manual_seed(0)
    h = History(torch.randn(batch, n, model.n_states, generator=g).abs() * model.state_std + model.state_mean,
                torch.zeros(batch, n, len(model.config.actions)) + model.action_mean,
                torch.arange(n, dtype=torch.float32).repeat(batch, 1) * model.config.train_dt_h + 60.0)
    fut = torch.zeros(batch, steps, len(model.config.actions)) + model.action_mean
    return h, fut, torch.full((batch, steps), model.config.train_dt_h)


def _median_rate(fn, work: int, repeats: int = 3) -> float:
    fn()
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        rates.append(work / (time.perf_counter() - t0))
    return statistics.median(rates)


def matmul_gflops(n: int = 2048, repeats: int = 3) -> float:
    """This machine's fp32 matrix-product rate (GFLOP/s) on a large square product: the ceiling of a
    network made of matrix products."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return _median_rate(lambda: a @ b, 2 * n ** 3, repeats) / 1e9


def roofline(ens, rate: float) -> None:
    """The ensemble's rollout against the machine's matrix-product ceiling: floating-point operations per
    batch-step (its matrix products, counted by torch's flop counter), the rate it reaches, and the rate
    the 100x PenSimPy target needs."""
    from torch.utils.flop_counter import FlopCounterMode

    if ens.member_family == "lstm":
        print("matrix products: not counted for LSTM members (torch's flop counter does not see the fused "
              "recurrence), no ceiling given")
        return
    h, fut, dts = _inputs(ens, 64, 1)
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        ens.member_rollouts(h, fut, dts)
    per_step = counter.get_total_flops() / 64
    peak = matmul_gflops()
    need = 100 * PENSIMPY_STEPS_PER_S * per_step / 1e9
    print(f"matrix products: {per_step / 1e6:.2f} MFLOP per ensemble batch-step; at batch 1024 it runs "
          f"{rate * per_step / 1e9:.1f} GFLOP/s, {rate * per_step / 1e9 / peak:.0%} of this machine's "
          f"{peak:.0f} GFLOP/s on a 2048^2 product; 100x PenSimPy ({100 * PENSIMPY_STEPS_PER_S:,.0f} "
          f"batch-steps/s) needs {need:.0f} GFLOP/s, {need / peak:.0%} of it")


def bench_ensemble(name: str, ens) -> None:
    """Members together against members one by one; the action-gradient pass against the plain rollout."""
    from pendata.env import deviation_inputs

    print(f"\n{name}: {ens.k} {ens.member_family} members, {ens.n_params():,} parameters")
    print("| batch | together: ensemble batch-steps/s | one member after another (baseline) | ratio | x PenSimPy |")
    print("|---:|---:|---:|---:|---:|")
    rate = 0.0
    for batch in (1024, 256):
        h, fut, dts = _inputs(ens, batch, 20)
        with torch.no_grad():
            together = _median_rate(lambda h=h, f=fut, d=dts: ens.member_rollouts(h, f, d), batch * 20)
            looped = _median_rate(lambda h=h, f=fut, d=dts: [m.rollout(h, f, d) for m in ens.members], batch * 20)
        print(f"| {batch} | {together:,.0f} | {looped:,.0f} | {together / looped:.2f} | "
              f"{together / PENSIMPY_STEPS_PER_S:,.0f} |")
        rate = together if batch == 1024 else rate
    roofline(ens, rate)
    batch, H = 256, 10
    h, fut, dts = _inputs(ens, batch, H)
    cfg = ens.config
    iv, ip = cfg.states.index("V"), cfg.states.index("P")

    def grad_pass():
        a = torch.zeros(batch, H, 6, requires_grad=True)
        u = deviation_inputs(fut, a)
        pred = ens.rollout(h, u, dts)
        r = pred[:, -1, iv] * pred[:, -1, ip] - h.states[:, -1, iv] * h.states[:, -1, ip]
        torch.autograd.grad(r.sum(), a)

    def plain():
        with torch.no_grad():
            ens.rollout(h, fut, dts)

    g, p = _median_rate(grad_pass, batch * H), _median_rate(plain, batch * H)
    print(f"gradient of imagined yield wrt the actions, H = {H}, batch {batch}: {g:,.0f} batch-steps/s with the "
          f"backward pass, {p:,.0f} without autograd: the gradient costs {p / g:.2f}x the rollout "
          f"({batch * H / g * 1e3:.0f} ms per actor update's world-model part)")


def bench_windows(ds, repeats: int = 20) -> None:
    """A stride-2 training minibatch's windows (256 windows, 32 steps): the coarse actions computed at every call
    (as before ``Trajectories.coarse_actions`` kept them) against kept."""
    from operators.data import all_starts, load_trajectories, windows

    tr = load_trajectories(ds, "train")
    b, k = all_starts(tr, 20, 32, 2)
    idx = np.random.default_rng(0).integers(0, b.size, 256)

    def rate(clear: bool) -> float:
        t0 = time.perf_counter()
        for _ in range(repeats):
            if clear:
                tr._coarse.clear()
            windows(tr, 20, k[idx], b[idx], 32, 2)
        return (time.perf_counter() - t0) / repeats

    windows(tr, 20, k[idx], b[idx], 32, 2)
    kept, each = rate(False), rate(True)
    print(f"stride-2 minibatch windows ({tr.n_batches} training batches): {each * 1e3:.1f} ms with the coarse "
          f"actions computed each call, {kept * 1e3:.2f} ms kept ({each / kept:.0f}x)")


def _minibatch_seconds(model, batch: int = 256, steps: int = 32, repeats: int = 3) -> float:
    """One training minibatch's rollout (``operators.train``: 32 steps at batch 256), forward and backward."""
    h, fut, dts = _rollout_inputs(model, batch, steps)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model.zero_grad()
        model.rollout(h, fut, dts).square().mean().backward()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def stateful_copy(lstm):
    """The LSTM with the same weights carrying its memory through a rollout (``operators.lstm``)."""
    twin = type(lstm)(dataclasses.replace(lstm.config, hyper={**lstm.config.hyper, "stateful": 1}))
    twin.load_state_dict(lstm.state_dict())
    return twin.eval()


def bench_lstm_minibatch(lstm) -> None:
    """A training minibatch of the LSTM read window by window (the baseline) against carrying its memory."""
    windowed = copy.deepcopy(lstm).requires_grad_(True)
    stateful = stateful_copy(lstm).requires_grad_(True)
    w, s = _minibatch_seconds(windowed), _minibatch_seconds(stateful)
    print(f"LSTM training minibatch (32-step rollout at batch 256, forward and backward): {w * 1e3:,.0f} ms "
          f"reading each window from its first point, {s * 1e3:,.0f} ms carrying the memory (stateful=1): "
          f"{w / s:.1f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-train", action="store_true", help="only the throughput part")
    ap.add_argument("--models", default="fno-pensim-v1,mlp-pensim-v1,lstm-pensim-v1")
    ap.add_argument("--ensembles", default="fno-pensim-v2,mlp-pensim-v2", help="ensembles (missing ones skipped)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    for name in [n for n in args.ensembles.split(",") if n]:
        try:
            ens = load_pretrained(name)
        except ValueError as exc:
            print(f"skipping {name}: {exc}")
            continue
        bench_ensemble(name, ens)
    if not args.models:
        return
    models = {}
    if not args.skip_train:
        root = Path(tempfile.mkdtemp(prefix="bench-operators-"))
        ds = generate(GenerateConfig(batches=100), root).path
        bench_windows(ds)
        t0 = time.perf_counter()
        model, record = train(ds, TrainConfig(family="fno"), log=lambda s: None)
        wall = time.perf_counter() - t0
        print(f"default FNO on 100 batches: {wall:.0f} s wall ({record['epochs_run']} epochs, "
              f"{record['train_seconds']:.0f} s in the loop); target 600 s: {wall / 600:.2f} of it")
        models["fno (just trained)"] = model
    for name in args.models.split(","):
        models[name] = load_pretrained(name)
    fno = next((m for m in models.values() if m.family == "fno"), None)
    if fno is not None:
        # the FNO's other window extension, for its cost (the same whatever the weights)
        other = "even" if fno.pad == "zero" else "zero"
        alt = type(fno)(dataclasses.replace(fno.config, hyper={**fno.config.hyper, "pad": other}))
        alt.load_state_dict(fno.state_dict())
        models[f"fno with pad={other} (cost only)"] = alt.eval()
        base = copy.deepcopy(fno).requires_grad_(False)
        base.autograd_path = True
        models[AUTOGRAD] = base
    lstm = next((m for m in models.values() if m.family == "lstm" and not m.stateful), None)
    if lstm is not None:
        bench_lstm_minibatch(lstm)
        models["lstm with stateful=1 (cost only)"] = stateful_copy(lstm)
    sim = simulator_steps_per_s()
    print(f"our simulator: {sim:,.0f} batch-steps/s (100 batches); PenSimPy: {PENSIMPY_STEPS_PER_S:,.0f}")
    print("| model | params | steps/s b=1 | batch-steps/s b=1024 | rollout b=1024 | x PenSimPy | x our simulator |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    rolls = {}
    for name, m in models.items():
        grad = getattr(m, "autograd_path", False)
        b1, b1024 = ("–", "–") if grad else (f"{throughput(m, 1):,.0f}", f"{throughput(m, 1024):,.0f}")
        rolls[name] = roll = rollout_steps_per_s(m, grad=grad)
        print(f"| {name} | {m.n_params():,} | {b1} | {b1024} | {roll:,.0f} | "
              f"{roll / PENSIMPY_STEPS_PER_S:,.0f} | {roll / sim:.2f} |")
    if fno is not None:
        first = next(k for k, m in models.items() if m is fno)
        print(f"{first}: rollout without autograd {rolls[first] / rolls[AUTOGRAD]:.2f}x its autograd code path")


if __name__ == "__main__":
    main()
