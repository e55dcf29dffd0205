"""Training a world model on a dataset's train split, early-stopped on its validation batches.

The loss is the mean squared error of normalised states over a short open-loop
rollout (``rollout_steps`` predictions under the logged actions; 1 gives the
one-step loss). Everything random comes from the seed: the initial weights
(torch generator), the sample order (numpy generator).
"""
from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from pendata.parallel import set_threads
from pendata.schema import window_points
from pendata.store import source_fingerprint

from .base import (
    BATCH_HOURS,
    COMMON,
    MODEL_INPUTS,
    STATES,
    History,
    ModelConfig,
    ModelError,
    WorldModel,
    compute_stats,
    warp_array,
    warp_index,
)
from .data import PARAMETERS, all_starts, load_for_model, load_trajectories, windows
from .registry import FAMILIES

#: the packages whose source a trained model depends on (its record's ``code``: ``pendata.store.source_fingerprint``)
CODE_PACKAGES = ("pendata", "operators")

#: the stream tag of a member's bootstrap resample
_STREAM_BOOTSTRAP = 0x424F4F54  # "BOOT"


@dataclass(frozen=True)
class TrainConfig:
    """How a world model is trained (the CLI flags map onto these fields)."""

    family: str = "fno"
    history_hours: float = 8.0
    epochs: int = 10
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-5
    rollout_steps: int = 32
    samples_per_epoch: int = 8192
    val_samples: int = 4096
    patience: int = 3
    #: noise added to the history states in training (in units of each channel's std):
    #: the model learns to pull its own rollout errors back instead of compounding them
    input_noise: float = 0.0
    #: sampling strides trained on, mini-batch by mini-batch: the data at its own interval
    #: and at every second point (24 min for 12-min data), so the interval inputs are
    #: learned rather than constant and a model meets other sampling rates prepared
    strides: tuple = (1, 2)
    #: privileged information, for diagnosis only: the batch's true seeded parameters
    #: (``operators.data.PARAMETERS``) as constant input channels. A plant does not reveal them, so
    #: such a model cannot drive a controller; it bounds what inferring them from the window could give
    known_parameters: bool = False
    #: whether the PAA feed is an input. On the env plant (IndPenSim's PAA loop on) the loop sets the feed from
    #: the PAA it measures, after the PAA the production consumed: a model given the feed takes it as a cause of
    #: the production it follows. False: the model reads the six inputs an agent moves and learns the loop with
    #: the plant
    paa_feed: bool = True
    #: interventional pairs (``operators.pairs``): this many base batches simulated on the dataset's plant, each
    #: with ``pair_moves`` copies of one input moved from a switch step on; the model is also trained on the
    #: difference between each pair's rollouts, weighted ``pair_weight`` against the rollout loss. 0: none
    response_pairs: int = 0
    pair_moves: int = 4
    pair_weight: float = 1.0
    #: within the pairs' loss, the weight of the difference in penicillin gained over the rollout (the response
    #: a planner or an agent reads) beside the states' (weight 1)
    pair_yield_weight: float = 0.0
    #: the pairs' moves last this many steps (a pulse, its windows from the move on; ``operators.pairs``);
    #: 0: from the switch to the end of the batch
    pair_pulse: int = 0
    #: pairs whose plant difference passes this many spreads are events (``operators.pairs.pair_events``: a
    #: controller's switch or a discharge the move shifted in time) and neither train nor validate; 0: all kept
    pair_event_limit: float = 0.0
    #: the pairs' loss units per part of the batch the switch falls in (this many equal parts,
    #: ``operators.pairs.pair_scale``), so an early move's smaller response weighs as much as a late one's; 0: one
    #: spread over all pairs
    pair_time_bins: int = 0
    #: dataset channels added to the model's state after ``STATES`` (e.g. ``("CO2_d",)``, the dissolved CO2: the
    #: plant's growth and production switch off where it nears 7570 mg/L, and more aeration strips it while more
    #: back pressure holds it, so the yield's response to Fg and pressure passes through it); a dissolved-CO2
    #: probe measures it online in a real plant. Empty: ``STATES``
    extra_states: tuple = ()
    #: a second set of pairs (``response_pairs`` base batches, ``pair_moves`` moves each) whose moves are held to the
    #: end of the batch, trained on rollouts of this many steps from the switch on: the response a planner reads
    #: over tens of hours (a sustained change of aeration or back pressure moves the yield through the dissolved
    #: CO2 it lets build up), which the ``rollout_steps`` windows of the pulse pairs do not reach. 0: none
    hold_steps: int = 0
    #: the held moves' events (as ``pair_event_limit``; 0: all kept). A held change of aeration or back pressure that
    #: lets the dissolved CO2 reach its inhibition switch answers by tens of spreads over 50 h, as a discrete event
    #: does: at 20 spreads 17 of 122 Fg pairs were left out, their mean yield change 67 kg against 19 kg for all
    hold_event_limit: float = 0.0
    #: start from the weights of this checkpoint (a folder or a zoo name; of an ensemble, its member trained with
    #: this ``seed``) instead of fresh ones: the same family, hyper-parameters, channels, history and training data,
    #: whose normalisation the model keeps. Empty: fresh weights
    init: str = ""
    #: before the rollout epochs, this many optimizer steps on one-step predictions (``batch_size`` windows
    #: each, the strides in turn; their own AdamW at ``lr``, cosine-annealed over the steps). The rollout epochs
    #: take ``samples_per_epoch / batch_size`` steps each (320 in 10 epochs): too few for what one step in a
    #: hundred shows, an input's step and the jump it gives the next state (a 10 % cut in aeration raises the
    #: dissolved CO2 by about 8 % within 12 min; fno-pensim-v8 answers with about none of it,
    #: ``operators.response.step_gains``); a one-step step costs a thirtieth of a 32-step one. 0: none
    pretrain_steps: int = 0
    #: in every rollout-epoch step, also this many one-step windows (the step's stride; their loss, in the
    #: rollout loss's units, added with weight 1): the rollout loss gives an input's jump in the next state
    #: one step in ``rollout_steps``, and over the epochs a model loses part of the one-step answer its
    #: pretraining gave it (``pretrain_steps`` alone: a third to a half of the plant's, against two thirds
    #: after the pretraining). 1024 windows cost about a tenth of a 256 x 32-step rollout step. Measured on
    #: three held-move epochs from a pretrained model (scripts/response.py's ``v8-arates-pre4000-hold250-os1024``):
    #: their loss still climbs over the epochs to three to four times the pretraining's last, and the one-step
    #: answers, the response cells and the gradient move by less than two seeds differ. 0: none
    onestep_windows: int = 0
    seed: int = 0
    threads: int = 2
    hyper: tuple = ()

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ModelError(f"unknown model family {self.family!r} (choose {', '.join(FAMILIES)})")
        for name in ("epochs", "batch_size", "rollout_steps", "samples_per_epoch", "val_samples", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ModelError(f"{name} must be a positive integer (got {v!r})")
        if not (self.history_hours > 0 and math.isfinite(self.history_hours)):
            raise ModelError(f"history_hours must be positive (got {self.history_hours})")
        if not self.strides or any(not isinstance(k, int) or k < 1 for k in self.strides):
            raise ModelError(f"strides must be positive integers (got {self.strides!r})")
        known = FAMILIES[self.family].defaults
        unknown = [k for k, _ in self.hyper if k not in known]
        if unknown:
            raise ModelError(f"unknown {self.family} hyper-parameter(s) {', '.join(unknown)} "
                             f"(choose {', '.join(known)})")
        FAMILIES[self.family].check_hyper(dict(self.hyper))
        for name in ("input_noise", "weight_decay", "pair_weight", "pair_yield_weight", "pair_event_limit",
                     "hold_event_limit"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ModelError(f"{name} must be a finite number >= 0 (got {v})")
        if self.history_hours > BATCH_HOURS:
            raise ModelError(f"history_hours must be at most {BATCH_HOURS:g} (got {self.history_hours})")
        from pendata.schema import BY_NAME

        object.__setattr__(self, "extra_states", tuple(self.extra_states))
        for c in self.extra_states:
            if not isinstance(c, str) or c not in BY_NAME or BY_NAME[c].kind not in ("state", "measured"):
                raise ModelError(f"extra_states: {c!r} is not a state or measured channel of the dataset schema")
            if c in STATES or c == "Fpaa" or self.extra_states.count(c) > 1:
                raise ModelError(f"extra_states: {c} is already a state")
        for name in ("known_parameters", "paa_feed"):
            v = getattr(self, name)
            if type(v) is int and v in (0, 1):    # KEY=1 on a command line
                object.__setattr__(self, name, bool(v))
            if not isinstance(getattr(self, name), bool):
                raise ModelError(f"{name} must be true or false (got {v!r})")
        for name, lowest, what in (("response_pairs", 0, "an integer >= 0"), ("pair_moves", 1, "a positive integer"),
                                   ("pair_pulse", 0, "an integer number of steps >= 0"),
                                   ("pair_time_bins", 0, "an integer >= 0"),
                                   ("hold_steps", 0, "an integer number of steps >= 0"),
                                   ("pretrain_steps", 0, "an integer number of steps >= 0"),
                                   ("onestep_windows", 0, "an integer number of windows >= 0")):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lowest:
                raise ModelError(f"{name} must be {what} (got {v!r})")
        if self.response_pairs and self.known_parameters:
            raise ModelError("response_pairs: simulated pairs carry no seeded-parameter channels "
                             "(known_parameters must be false)")
        if self.hold_steps and not self.response_pairs:
            raise ModelError("hold_steps: held-move pairs need response_pairs > 0")
        if not isinstance(self.init, str):
            raise ModelError(f"init must be a checkpoint folder or a zoo name (got {self.init!r})")
        if not (self.lr > 0):
            raise ModelError(f"lr must be positive (got {self.lr})")


def same_training(training: dict, cfg: TrainConfig) -> bool:
    """Whether a checkpoint's recorded training config is ``cfg`` (a field added since it was trained
    took its default then)."""
    want = json.loads(json.dumps(asdict(cfg)))
    defaults = json.loads(json.dumps(asdict(TrainConfig(family=cfg.family))))
    return {**defaults, **training} == want


def _loss(model: WorldModel, batch: dict, noise: float = 0.0, gen: torch.Generator | None = None) -> torch.Tensor:
    """Mean squared rollout error, each channel in units of its typical change in one step.

    (In units of the states' spread a slow channel, X, P or V, whose change per
    step is a thousandth of its spread, weighs a millionth of a noisy loop's, and
    the model learns it no better than "no change".)
    """
    states = batch["states"]
    if noise > 0:
        states = model.unwarp(model.warp(states) + noise * model.state_std * torch.randn(states.shape, generator=gen))
    h = History(states, batch["actions"], batch["t"])
    pred = model.rollout(h, batch["future_actions"], batch["dts"])
    err = model.warp(pred) - model.warp(batch["targets"])        # in the model's units (``WorldModel.warp``)
    return ((err / (model.rate_std * batch["dts"][..., None])) ** 2).mean()


def train(dataset: str | Path, cfg: TrainConfig, root: Path | None = None,
          log: Callable[[str], None] = print, sample_batches: np.ndarray | None = None) -> tuple[WorldModel, dict]:
    """Train a model; return it (best validation epoch, eval mode) and the training record.

    ``sample_batches``: indices into the train split (repeats allowed, e.g. a bootstrap
    resample) that the training windows are drawn from; the normalisation statistics
    still come from the whole split. None: every batch once.
    """
    set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    rng = np.random.default_rng(cfg.seed)
    # without the PAA feed as an input the model predicts it, as it predicts the acid and base flows of the pH loop
    states = (*STATES, *cfg.extra_states) if cfg.paa_feed else (*STATES, *cfg.extra_states, "Fpaa")
    inputs = MODEL_INPUTS if cfg.paa_feed else tuple(c for c in MODEL_INPUTS if c != "Fpaa")
    actions = (*inputs, *PARAMETERS) if cfg.known_parameters else inputs
    tr = load_trajectories(dataset, "train", states=states, actions=actions, root=root)
    va = load_trajectories(dataset, "validation", states=states, actions=actions, root=root)
    n_hist = window_points(cfg.history_hours, tr.dt_h)
    if n_hist >= tr.t.shape[1] - cfg.rollout_steps:
        raise ModelError(f"history of {cfg.history_hours} h is longer than the batches")
    hyper = {**FAMILIES[cfg.family].defaults, **dict(cfg.hyper)}      # every hyper-parameter, written out
    ws = warp_array(tr.states, *warp_index({**COMMON, **hyper}, states))  # the statistics in the model's units
    rates = np.diff(ws, axis=1) / np.diff(tr.t, axis=1)[:, :, None]
    stats = compute_stats(ws.reshape(-1, ws.shape[2]), tr.actions[:, :-1].reshape(-1, len(actions)),
                          rates.reshape(-1, rates.shape[2]))
    config = ModelConfig(family=cfg.family, hyper=hyper, states=states, actions=actions,
                         history_hours=cfg.history_hours, train_dt_h=tr.dt_h, stats=stats, dataset=tr.source,
                         training=json.loads(json.dumps(asdict(cfg))))
    start = _init_weights(cfg, config) if cfg.init else None
    if start is not None:
        config = replace(config, stats=start.config.stats)        # the normalisation its weights were trained in
    model = FAMILIES[cfg.family](config)
    if start is not None:
        model.load_state_dict(start.state_dict())
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = max(1, cfg.samples_per_epoch // cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.epochs * steps_per_epoch)

    if sample_batches is not None:                    # after the statistics, which read the whole split
        tr = _subset(tr, np.asarray(sample_batches, dtype=np.int64))
    hists = {k: window_points(cfg.history_hours, k * tr.dt_h) for k in cfg.strides}
    starts = {k: all_starts(tr, hists[k], cfg.rollout_steps, k) for k in cfg.strides}
    if any(b.size == 0 for b, _ in starts.values()):
        raise ModelError(f"strides {cfg.strides}: the batches are too short for {cfg.history_hours} h windows")
    vb, vk = all_starts(va, n_hist, cfg.rollout_steps)
    vsel = rng.choice(vb.size, size=min(cfg.val_samples, vb.size), replace=False)
    val = windows(va, n_hist, vk[vsel], vb[vsel], cfg.rollout_steps)

    t0 = time.perf_counter()
    pairs = hold = None
    if cfg.response_pairs:
        sim = {"n_hist": n_hist, "seed": cfg.seed, "plant": _plant_of(dataset, root), "dt_minutes": tr.dt_h * 60.0,
               "states": states, "actions": actions}
        floor = 0.01 * model.rate_std.detach() * float(tr.dt_h)
        # validation pairs on their own base batches; the best epoch is the best of all losses together
        pairs = _PairSet.simulate(cfg, sim, cfg.rollout_steps, cfg.pair_pulse, (0, 1), floor,
                                  min(cfg.val_samples // 4, 1024), [cfg.seed, 1], cfg.pair_event_limit)
        if cfg.hold_steps:
            hold = _PairSet.simulate(cfg, sim, cfg.hold_steps, 0, (2, 3), floor, min(cfg.val_samples // 16, 256),
                                     [cfg.seed, 2], cfg.hold_event_limit)
        pair_batch, hold_batch = max(1, cfg.batch_size // 4), max(1, cfg.batch_size // 8)
        log(f"{pairs.pairs.of.size} + {pairs.val_size} response pairs on {cfg.response_pairs} + "
            f"{pairs.val_batches} base batches"
            + (f", {hold.pairs.of.size} + {hold.val_size} held moves over {cfg.hold_steps} steps" if hold else "")
            + f" ({time.perf_counter() - t0:.0f} s)"
            + (f"; {pairs.events[0]} + {pairs.events[1]} events left out" if cfg.pair_event_limit else "")
            + (f"; {hold.events[0]} + {hold.events[1]} held-move events left out" if cfg.hold_event_limit else ""))

    one = {k: all_starts(tr, hists[k], 1, k) for k in cfg.strides} if cfg.pretrain_steps or cfg.onestep_windows \
        else None                                      # one-step windows: every start with one point after it
    pretrain = _pretrain(model, cfg, tr, hists, one, rng, gen, log) if cfg.pretrain_steps else None
    best, best_epoch, best_state, bad, history = math.inf, 0, None, 0, []
    for epoch in range(cfg.epochs):
        model.train()
        losses, pair_losses, hold_losses, onestep_losses = [], [], [], []
        for i in range(steps_per_epoch):
            k = cfg.strides[i % len(cfg.strides)]
            tb, tk = starts[k]
            idx = rng.choice(tb.size, size=min(cfg.batch_size, tb.size), replace=False)
            batch = windows(tr, hists[k], tk[idx], tb[idx], cfg.rollout_steps, k)
            loss = _loss(model, batch, cfg.input_noise, gen)
            losses.append(loss.item())
            if cfg.onestep_windows:
                ob, ok = one[k]
                idx = rng.choice(ob.size, size=min(cfg.onestep_windows, ob.size), replace=False)
                lo = _loss(model, windows(tr, hists[k], ok[idx], ob[idx], 1, k), cfg.input_noise, gen)
                onestep_losses.append(lo.item())
                loss = loss + lo
            if pairs is not None:
                lp = pairs.loss(model, rng, pair_batch, cfg.pair_yield_weight)
                pair_losses.append(lp.item())
                loss = loss + cfg.pair_weight * lp
            if hold is not None:
                lh = hold.loss(model, rng, hold_batch, cfg.pair_yield_weight)
                hold_losses.append(lh.item())
                loss = loss + cfg.pair_weight * lh
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
        model.eval()
        with torch.no_grad():
            v = float(np.mean([_loss(model, {k: x[i:i + 1024] for k, x in val.items()}).item()
                               for i in range(0, len(val["states"]), 1024)]))
            vp = pairs.val_loss(model, cfg.pair_yield_weight) if pairs is not None else None
            vh = hold.val_loss(model, cfg.pair_yield_weight) if hold is not None else None
        history.append({"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "val_loss": v,
                        "seconds": time.perf_counter() - t0}
                       | ({"pair_loss": float(np.mean(pair_losses)), "val_pair_loss": vp} if pairs is not None else {})
                       | ({"hold_loss": float(np.mean(hold_losses)), "val_hold_loss": vh} if hold is not None else {})
                       | ({"onestep_loss": float(np.mean(onestep_losses))} if onestep_losses else {}))
        log(f"epoch {epoch + 1:>3}  train {np.mean(losses):.5f}  val {v:.5f}"
            + (f"  pairs {np.mean(pair_losses):.4f} val {vp:.4f}" if pairs is not None else "")
            + (f"  held {np.mean(hold_losses):.4f} val {vh:.4f}" if hold is not None else "")
            + (f"  one-step {np.mean(onestep_losses):.4f}" if onestep_losses else "")
            + f"  ({time.perf_counter() - t0:.0f} s)")
        if pairs is not None:
            v = v + cfg.pair_weight * vp
        if hold is not None:
            v = v + cfg.pair_weight * vh
        if v < best - 1e-6:
            best, best_epoch, bad = v, epoch + 1, 0
            best_state = {k: x.detach().clone() for k, x in model.state_dict().items()}
        else:
            bad += 1
            if bad >= cfg.patience:
                log(f"early stop: no validation gain in {cfg.patience} epochs")
                break
    model.load_state_dict(best_state)
    record = {"epochs_run": len(history), "best_epoch": best_epoch, "best_val_loss": best, "history": history,
              "train_seconds": time.perf_counter() - t0, "n_params": model.n_params(),
              "code": source_fingerprint(*CODE_PACKAGES)}
    if pairs is not None and cfg.pair_event_limit:
        record["pair_events"] = pairs.events                # left out: training, validation
    if hold is not None and cfg.hold_event_limit:
        record["hold_events"] = hold.events
    if start is not None:
        record["init_weights"] = weights_fingerprint(start)
    if pretrain is not None:
        record["pretrain"] = pretrain
    return model.eval(), record


def _pretrain(model: WorldModel, cfg: TrainConfig, tr, hists: dict, starts: dict, rng, gen, log) -> dict:
    """``TrainConfig.pretrain_steps`` one-step optimizer steps; their loss at the start and at the end (the mean
    of the first and the last 50 steps) and their seconds."""
    t0 = time.perf_counter()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.pretrain_steps)
    model.train()
    losses = []
    for i in range(cfg.pretrain_steps):
        k = cfg.strides[i % len(cfg.strides)]
        tb, tk = starts[k]
        idx = rng.choice(tb.size, size=min(cfg.batch_size, tb.size), replace=False)
        loss = _loss(model, windows(tr, hists[k], tk[idx], tb[idx], 1, k), cfg.input_noise, gen)
        losses.append(loss.item())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
    n = min(50, len(losses))
    out = {"steps": cfg.pretrain_steps, "first_loss": float(np.mean(losses[:n])), "last_loss": float(np.mean(losses[-n:])),
           "seconds": time.perf_counter() - t0}
    log(f"one-step pretraining: {cfg.pretrain_steps} steps, loss {out['first_loss']:.4f} -> {out['last_loss']:.4f} "
        f"({out['seconds']:.0f} s)")
    return out


@dataclass
class _PairSet:
    """A set of interventional pairs (``operators.pairs``) as training draws them: the moved runs kept (the events
    left out), their loss units, and a fixed sample of validation pairs on their own base batches."""

    pairs: object           # operators.pairs.PairData, its scale and yield_scale set
    keep: np.ndarray        # the moved runs training draws from
    steps: int              # the windows' rollout steps
    n_hist: int
    val: tuple              # (base, moved) validation windows
    val_units: tuple        # their loss units
    events: list            # moved runs left out as events: training, validation
    val_size: int           # validation moved runs, and their base batches
    val_batches: int

    @classmethod
    def simulate(cls, cfg: TrainConfig, sim: dict, steps: int, pulse: int, parts: tuple, floor: torch.Tensor,
                 n_val: int, val_seed: list, event_limit: float) -> _PairSet:
        from . import pairs as pr

        sim = {**sim, "steps": steps, "pulse": pulse}
        n_hist = sim["n_hist"]
        pairs = pr.simulate_pairs(cfg.response_pairs, cfg.pair_moves, part=parts[0], **sim)
        pairs.scale, pairs.yield_scale = pr.pair_scale(pairs, n_hist, steps, floor, seed=cfg.seed,
                                                       bins=cfg.pair_time_bins)
        vpairs = pr.simulate_pairs(max(2, cfg.response_pairs // 8), cfg.pair_moves, part=parts[1], **sim)

        def kept(p):            # the moved runs windows are drawn from: all, or all but the events
            if not event_limit:
                return np.arange(p.of.size)
            keep = np.flatnonzero(~pr.pair_events(p, n_hist, steps, pairs.scale, pairs.yield_scale, event_limit))
            if keep.size == 0:
                raise ModelError(f"event limit {event_limit:g}: every pair is an event")
            return keep

        keep, vkeep = kept(pairs), kept(vpairs)
        vrng = np.random.default_rng(val_seed)
        vidx = vkeep[vrng.integers(0, vkeep.size, n_val)]
        val = pr.pair_windows(vpairs, n_hist, steps, vidx, vrng)
        return cls(pairs, keep, steps, n_hist, val, _units(pairs, vpairs, vidx),
                   [int(pairs.of.size - keep.size), int(vpairs.of.size - vkeep.size)], vpairs.of.size,
                   vpairs.base.n_batches)

    def loss(self, model: WorldModel, rng: np.random.Generator, n: int, yield_weight: float) -> torch.Tensor:
        """The pair loss of ``n`` training pairs drawn with ``rng``."""
        from . import pairs as pr

        idx = self.keep[rng.integers(0, self.keep.size, n)]
        base, moved = pr.pair_windows(self.pairs, self.n_hist, self.steps, idx, rng)
        return pr.pair_loss(model, base, moved, *_units(self.pairs, self.pairs, idx), yield_weight)

    def val_loss(self, model: WorldModel, yield_weight: float) -> float:
        from . import pairs as pr

        return pr.pair_loss(model, *self.val, *self.val_units, yield_weight).item()


def _units(pairs, p, idx):
    """The loss units of ``p``'s moved runs ``idx``: ``pairs``' spreads, by the part of the batch they switch in."""
    from . import pairs as pr

    return pr.scales_at(pairs.scale, pairs.yield_scale, p.switch[idx], pairs.base.t.shape[1])


def weights_fingerprint(model: WorldModel) -> str:
    """The first 16 hex digits of the sha256 of a model's tensors (names and bytes, in state-dict order)."""
    import hashlib

    h = hashlib.sha256()
    for k, t in model.state_dict().items():
        h.update(k.encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def _init_weights(cfg: TrainConfig, config: ModelConfig) -> WorldModel:
    """The model ``cfg.init`` names (of an ensemble, its member trained with ``cfg.seed``), checked to be the
    model ``config`` describes: the same family, hyper-parameters, channels, history and training data."""
    from .zoo import load_pretrained

    try:
        start = load_pretrained(cfg.init)
    except (ValueError, OSError) as exc:
        raise ModelError(f"init {cfg.init!r}: {str(exc).splitlines()[0]}") from None
    if hasattr(start, "members"):
        same = [m for m in start.members if m.config.training.get("seed") == cfg.seed]
        if not same:
            raise ModelError(f"init {cfg.init!r}: no member was trained with seed {cfg.seed}")
        start = same[0]
    c = start.config
    for name in ("family", "hyper", "states", "actions", "history_hours", "dataset"):
        a, b = getattr(c, name), getattr(config, name)
        if name == "hyper":                  # a common key the checkpoint predates reads as COMMON's
            a, b = {**COMMON, **a}, {**COMMON, **b}
        if json.loads(json.dumps(a)) != json.loads(json.dumps(b)):
            raise ModelError(f"init {cfg.init!r} is not this model: its {name} is {a!r}, this training's {b!r}")
    return start


def _plant_of(dataset, root) -> str:
    """The plant a generated dataset ran on (``pendata.strategies.PLANTS``; the manifest leaves out the default)."""
    from pendata import store

    manifest = store.read_manifest(store.resolve(dataset, root))
    return (manifest.get("config") or {}).get("plant", "indpensim")


def _subset(tr, idx: np.ndarray):
    """The trajectories of batches ``idx`` (in that order, repeats kept)."""
    import dataclasses

    if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= tr.n_batches:
        raise ModelError(f"sample_batches must index the {tr.n_batches} training batches")
    return dataclasses.replace(tr, states=tr.states[idx], actions=tr.actions[idx], t=tr.t[idx],
                               discharge=tr.discharge[idx], batch_ids=tr.batch_ids[idx])


def train_ensemble(dataset: str | Path, cfg: TrainConfig, members: int = 5, bootstrap: bool = False,
                   root: Path | None = None, log: Callable[[str], None] = print, calibrate: bool = True,
                   workers: int = 1):
    """Train ``members`` models of ``cfg`` (seeds cfg.seed, cfg.seed + 1, ...) as one ensemble.

    ``bootstrap``: each member draws its training windows from its own resample (with
    replacement, seeded by its seed) of the training batches. ``calibrate``: the spread
    factor of each state channel is fitted on the validation batches' full open-loop
    rollouts (``evaluate.spread_calibration``). ``workers``: members trained at once, each
    in its own process with ``cfg.threads`` torch threads (a member depends only on its
    config and seed, so the ensemble is the one ``workers=1`` trains). Returns (ensemble, record).
    """
    from .ensemble import Ensemble
    from .evaluate import spread_calibration

    for name, value in (("members", members), ("workers", workers)):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 64:
            raise ModelError(f"{name} must be an integer in 1 .. 64 (got {value!r})")
    if bootstrap and members < 2:
        raise ModelError("a bootstrapped ensemble needs at least 2 members")
    n_train = load_trajectories(dataset, "train", root=root).n_batches
    jobs = []
    for k in range(members):
        seed = cfg.seed + k
        idx = (np.random.default_rng([seed, _STREAM_BOOTSTRAP]).integers(0, n_train, n_train) if bootstrap
               else None)
        jobs.append((replace(cfg, seed=seed), idx))
    t0 = time.perf_counter()
    if workers == 1 or members == 1:
        out = [train(dataset, c, root=root, log=lambda s, k=k: log(f"member {k + 1}/{members}: {s}"),
                     sample_batches=idx) for k, (c, idx) in enumerate(jobs)]
    else:
        out = _train_in_processes(dataset, jobs, root, min(workers, members), log)
    trained, records = [m for m, _ in out], [r for _, r in out]
    ens = Ensemble.from_members(trained, bootstrap=bootstrap)
    scale = None
    if calibrate and members > 1:
        scale = spread_calibration(ens, load_for_model(dataset, "validation", ens.config, root))
        ens = Ensemble.from_members(trained, spread_scale=scale, bootstrap=bootstrap)
    record = {"members": records, "epochs_run": max(r["epochs_run"] for r in records),
              "best_val_loss": float(np.mean([r["best_val_loss"] for r in records])),
              "train_seconds": time.perf_counter() - t0, "n_params": ens.n_params(),
              "spread_scale": None if scale is None else list(scale), "code": source_fingerprint(*CODE_PACKAGES)}
    return ens, record


def _member_job(dataset, cfg: TrainConfig, root, idx, k: int, members: int, folder: str) -> dict:
    """One ensemble member trained in a worker process, saved to ``folder``; returns its record."""
    import sys

    model, rec = train(dataset, cfg, root=root, sample_batches=idx,
                       log=lambda s: print(f"member {k + 1}/{members}: {s}", file=sys.stderr, flush=True))
    model.save(Path(folder))
    return rec


def _train_in_processes(dataset, jobs: list, root, workers: int, log) -> list:
    """``train`` of each (config, sample_batches) job in ``workers`` spawned processes, in job order."""
    import multiprocessing as mp
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from .base import load

    with tempfile.TemporaryDirectory(prefix="members-") as tmp, \
            ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        folders = [str(Path(tmp) / f"m{k}") for k in range(len(jobs))]
        futures = [pool.submit(_member_job, dataset, c, root, idx, k, len(jobs), f)
                   for k, ((c, idx), f) in enumerate(zip(jobs, folders))]
        records = []
        for k, fut in enumerate(futures):
            records.append(fut.result())
            log(f"member {k + 1}/{len(jobs)}: trained in {records[-1]['train_seconds']:.0f} s")
        return [(load(f), r) for f, r in zip(folders, records)]


def fine_tune(model: WorldModel, trajectories: list, validation, epochs: int = 2, seed: int = 0,
              lr_factor: float = 0.25, log: Callable[[str], None] = print, note: dict | None = None):
    """Continue training a copy of ``model`` on the batches of ``trajectories`` (the method's periodic refit).

    The copy keeps the model's normalisation statistics and training config (its loss, rollout
    length, strides, batch size); the learning rate is ``lr_factor`` times the config's, cosine-annealed
    over ``epochs``; the weights kept are those of the best epoch on ``validation`` (the original's
    validation split), the starting weights included. An ensemble's members are refit one by one, each
    on its own seed. ``note`` is recorded in the copy's ``config.dataset["refit"]`` (what it was refit
    on). Returns (model, record).
    """
    import copy
    import dataclasses

    from .ensemble import Ensemble

    if isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < 1:
        raise ModelError(f"epochs must be a positive integer (got {epochs!r})")
    shapes = {(tr.dt_h, tr.states.shape[1:], tr.actions.shape[2]) for tr in [*trajectories, validation]}
    if len(shapes) != 1:
        raise ModelError("the refit's batches must share the sampling interval, length and channels")
    base = trajectories[0]
    tr = dataclasses.replace(base, states=np.concatenate([t.states for t in trajectories]),
                             actions=np.concatenate([t.actions for t in trajectories]),
                             t=np.concatenate([t.t for t in trajectories]),
                             discharge=np.concatenate([t.discharge for t in trajectories]),
                             batch_ids=np.concatenate([t.batch_ids for t in trajectories]))
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    tc = {k: (tuple(tuple(x) for x in v) if k == "hyper" else tuple(v) if k == "strides" else v)
          for k, v in model.config.training.items() if k in known}
    cfg = dataclasses.replace(TrainConfig(**tc), epochs=epochs, seed=seed)
    members = list(model.members) if isinstance(model, Ensemble) else [model]
    t0 = time.perf_counter()
    refit, best_losses = [], []
    for i, member in enumerate(members):
        m = copy.deepcopy(member).train()
        m.requires_grad_(True)
        torch.manual_seed(seed + i)
        gen = torch.Generator().manual_seed(seed + i + 1)
        rng = np.random.default_rng([seed, i])
        opt = torch.optim.AdamW(m.parameters(), lr=cfg.lr * lr_factor, weight_decay=cfg.weight_decay)
        steps = max(1, cfg.samples_per_epoch // cfg.batch_size)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs * steps)
        n_hist = window_points(m.config.history_hours, tr.dt_h)
        hists = {k: window_points(m.config.history_hours, k * tr.dt_h) for k in cfg.strides}
        starts = {k: all_starts(tr, hists[k], cfg.rollout_steps, k) for k in cfg.strides}
        vb, vk = all_starts(validation, n_hist, cfg.rollout_steps)
        vsel = np.random.default_rng([seed, i, 1]).choice(vb.size, size=min(cfg.val_samples, vb.size), replace=False)
        val = windows(validation, n_hist, vk[vsel], vb[vsel], cfg.rollout_steps)

        def val_loss(m=m, val=val):
            m.eval()
            with torch.no_grad():
                return float(np.mean([_loss(m, {k: x[j:j + 1024] for k, x in val.items()}).item()
                                      for j in range(0, len(val["states"]), 1024)]))

        best, best_state = val_loss(), {k: x.detach().clone() for k, x in m.state_dict().items()}
        for epoch in range(epochs):
            m.train()
            for j in range(steps):
                k = cfg.strides[j % len(cfg.strides)]
                tb, tk = starts[k]
                idx = rng.choice(tb.size, size=min(cfg.batch_size, tb.size), replace=False)
                loss = _loss(m, windows(tr, hists[k], tk[idx], tb[idx], cfg.rollout_steps, k), cfg.input_noise, gen)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
                opt.step()
                sched.step()
            v = val_loss()
            log(f"refit member {i + 1}/{len(members)} epoch {epoch + 1}: val {v:.5f} (best {best:.5f})")
            if v < best:
                best, best_state = v, {k: x.detach().clone() for k, x in m.state_dict().items()}
        m.load_state_dict(best_state)
        refit.append(m.eval().requires_grad_(False))
        best_losses.append(best)
    dataset = {**model.config.dataset, "refit": {**(note or {}), "batches_added": int(tr.n_batches - base.n_batches
                                                                                      if len(trajectories) > 1 else 0),
                                               "epochs": epochs, "seed": seed}}
    if isinstance(model, Ensemble):
        out = Ensemble.from_members(refit, spread_scale=model.spread_scale.tolist(),
                                    bootstrap=bool(model.config.hyper.get("bootstrap", False)))
        out.config = dataclasses.replace(out.config, dataset=dataset)
    else:
        out = refit[0]
        out.config = dataclasses.replace(out.config, dataset=dataset)
    out.requires_grad_(False)
    return out.eval(), {"best_val_loss": best_losses, "seconds": time.perf_counter() - t0,
                        "batches": int(tr.n_batches)}
