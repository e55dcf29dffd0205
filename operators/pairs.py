"""Interventional pairs: the plant's response to one moved input, as training data for a world model.

Logged batches show how a batch evolved under the inputs it got, never how the
same batch would have evolved under other inputs: a model can fit them and
still answer "what if Fs were 10 % higher from here" with the wrong sign
(``results/response-v1``). A simulator can answer it: a pair is one batch run
twice from t = 0, the second time with one manipulated input (Fs, Foil, Fg,
pressure, discharge or Fw, ``pendata.env.ENV_ACTIONS``) scaled by a factor
from a switch step on, within the input's bounds. The simulator's disturbances
are a per-seed table, so both runs see the same disturbances and differ only
by the move and what the plant's loops do about it.

``simulate_pairs`` runs ``batches`` base batches (``pendata.strategies``'
``mix-excite`` plans on the dataset's plant) and ``moves`` moved copies of
each; ``pair_windows`` cuts paired training windows from them, both runs'
windows at the same start, at or after the switch. A *pulse* (``pulse`` > 0)
moves the input for that many steps only and its windows start at the switch:
the transient the move sets off, which a hybrid agent's short imagined
rollouts differentiate (the plant's H = 10 gradient is almost all of it: more
sugar for one step makes more penicillin in that same step, through the
production rate's Gaussian in S), and which logged trials that hold a step
for 4-24 h show about once a day. ``pair_loss`` is the error
of the model's predicted difference between the two rollouts against the
plant's, each (step, channel) in units of the spread, over all pairs, of the
difference the plant accrues within a window (``pair_scale``): what the model
is asked is the response, not the level, which the ordinary rollout loss
already trains. ``results/response-ablation-v1`` measures what it does.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pendata.env import ENV_ACTIONS
from pendata.sim.engine import Engine
from pendata.strategies import assign, on_plant, plan_batches

from .base import MODEL_INPUTS, STATES, History, ModelError, WorldModel
from .data import Trajectories, simulated_trajectories, windows
from .response import _simulate, moved_table
from .surrogate import step_yield_kg

#: simulator seeds of the pairs' base batches, per training seed: ``pendata generate --seed S`` uses
#: 1 + S * 10^6 .., so these are dataset seed 900's, which no shipped dataset, script or test uses
PAIR_SEED0 = 900_000_000
#: the relative size of a move: |factor - 1| uniform in this range, either sign
MOVE_RANGE = (0.05, 0.10)
#: how far after the switch a pair's windows may start (steps): at the switch the rollout's first step sees the
#: move; a few steps later it continues a response already under way (farther on, the difference the window
#: already holds dominates, and continuing it asks the rollout's accuracy, not the response)
START_AFTER = 10
_STREAM_PAIRS = 0x50414952  # "PAIR"
#: a pair whose plant difference passes this many of the pairs' spreads is an event, not a response
#: (``pair_events``): about 2 % of the pulse pairs, whose differences reach 300-1900 spreads
EVENT_LIMIT = 20.0
#: the pulse pairs as TrainConfig fields: 400 base batches x 8 one-step pulses, the pairs' loss weighted 5 against
#: the rollout loss and its yield term as much as the states' (results/response-ablation-v2: the H = 10 gradient's
#: median cosine 0.26 -> 0.59 per model, 0.69 as a 5-member ensemble), events left out; fno-pensim-v4's members
#: train with it (fno-pensim-v3's kept the events: it was trained before the limit)
PULSES = {"response_pairs": 400, "pair_moves": 8, "pair_weight": 5.0, "pair_yield_weight": 1.0, "pair_pulse": 1,
          "pair_event_limit": EVENT_LIMIT}


@dataclass
class PairData:
    """Base and moved runs as trajectories; per moved run its base batch, input, factor and switch step."""

    base: Trajectories
    moved: Trajectories
    of: np.ndarray          # (M,) the base batch of each moved run
    switch: np.ndarray      # (M,) the switch step (row index of the last unmoved state)
    inputs: list            # (M,) the moved input's name
    factors: np.ndarray     # (M,)
    pulse: int = 0          # steps a move lasts (0: to the end of the batch)
    scale: torch.Tensor | None = None   # ([bins,] steps, states) the plant's difference spread, set by pair_scale
    yield_scale: torch.Tensor | None = None   # ([bins,] steps) the spread of the pairs' yield differences, likewise


def switch_bins(switch: np.ndarray, n_rows: int, bins: int) -> np.ndarray:
    """Which of ``bins`` equal parts of a batch of ``n_rows`` rows each switch step falls in."""
    return np.minimum(np.asarray(switch) * bins // n_rows, bins - 1)


def scales_at(scale: torch.Tensor, yield_scale: torch.Tensor, switch: np.ndarray, n_rows: int):
    """The loss units of windows switching at ``switch``: ``pair_scale``'s, per window where it has switch-time
    bins (scale (bins, steps, states)), as they are where it has one spread over all pairs."""
    if scale.ndim == 2:
        return scale, yield_scale
    b = torch.from_numpy(switch_bins(switch, n_rows, scale.shape[0]))
    return scale[b], yield_scale[b]


def simulate_pairs(batches: int, moves: int, n_hist: int, steps: int, seed: int = 0, plant: str = "env",
                   dt_minutes: float = 12.0, states=None, actions=None, part: int = 0, pulse: int = 0) -> PairData:
    """``batches`` base batches and ``moves`` moved copies of each (one input scaled from a random switch step
    after the model's first history window to ``steps`` before the end, for ``pulse`` steps or, 0, to the end),
    simulated from t = 0. ``part`` picks disjoint base seeds and draws (e.g. 0 for training, 1 for validation)."""
    if batches < 1 or moves < 1:
        raise ModelError(f"pairs need at least one base batch and one move (got {batches}, {moves})")
    if isinstance(pulse, bool) or not isinstance(pulse, int) or pulse < 0:
        raise ModelError(f"pairs: pulse must be an integer number of steps >= 0 (got {pulse!r})")
    if seed < 0:
        raise ModelError(f"pairs: seed must be >= 0 (got {seed})")
    states = STATES if states is None else states
    actions = MODEL_INPUTS if actions is None else actions
    if not 0 <= part < 10 or batches > 1000:
        raise ModelError(f"pairs: part in 0 .. 9 and at most 1000 base batches (got part {part}, {batches})")
    rng = np.random.default_rng([seed, _STREAM_PAIRS, part])
    seeds = [PAIR_SEED0 + 10_000 * seed + 1000 * part + i for i in range(batches)]
    plans = on_plant(plan_batches(seeds, assign(batches, "mix-excite"), PAIR_SEED0 + seed), plant)
    eng = Engine(dt_minutes)
    if n_hist >= eng.n_steps - steps:
        raise ModelError(f"a {n_hist}-point history and {steps} targets do not fit in a batch")
    tables = np.stack([p.inputs(eng.dt_h, eng.n_steps) for p in plans])
    of = np.repeat(np.arange(batches), moves)
    names = [ENV_ACTIONS[j] for j in rng.integers(0, len(ENV_ACTIONS), of.size)]
    factors = 1.0 + rng.choice([-1.0, 1.0], of.size) * rng.uniform(*MOVE_RANGE, of.size)
    # the switch: row k0 is the last state before the move (table row k0 is the input over (k0, k0 + 1])
    switch = rng.integers(n_hist - 1, eng.n_steps - steps, of.size)
    moved_tabs = np.stack([moved_table(tables[b], n, f, k, k + pulse if pulse else None)
                           for b, n, f, k in zip(of, names, factors, switch)])
    # "dataset": each plan under its own settings, which on_plant set to the dataset's plant
    base = simulated_trajectories(_simulate(plans, tables, "dataset", dt_minutes), eng.dt_h, seeds, states, actions)
    moved = simulated_trajectories(_simulate([plans[b] for b in of], moved_tabs, "dataset", dt_minutes), eng.dt_h,
                                   [seeds[b] for b in of], states, actions)
    return PairData(base, moved, of, switch, names, factors, pulse)


def pair_windows(pairs: PairData, n_hist: int, steps: int, idx: np.ndarray, rng: np.random.Generator,
                 start_after: int = START_AFTER) -> tuple[dict, dict]:
    """Windows of the moved runs ``idx`` and of their base batches, both starting at the switch plus a uniform
    0 .. ``start_after`` steps (within the batch); a pulse's at the switch."""
    n = pairs.base.t.shape[1]
    k0 = pairs.switch[idx]
    last = n - 1 - steps
    after = 0 if pairs.pulse else start_after
    k = k0 + np.minimum(rng.integers(0, after + 1, idx.size), last - k0)
    return (windows(pairs.base, n_hist, k, pairs.of[idx], steps), windows(pairs.moved, n_hist, k, idx, steps))


def pair_events(pairs: PairData, n_hist: int, steps: int, scale: torch.Tensor, yield_scale: torch.Tensor,
                limit: float) -> np.ndarray:
    """Which moved runs (bool, (M,)) are events: their plant difference over the window at the switch passes
    ``limit`` spreads (``pair_scale``'s) in some state at some step, or in the penicillin gained.

    A move of a few percent can shift in time something discrete the plant does: an acid or base
    controller's switch, the PAA loop's, a discharge. The two runs then part by hundreds of spreads in
    those channels (about 2 % of the pulse pairs, up to 1900 spreads in Fa, DO2, O2, pH), a difference no
    smooth response predicts. Left in, they are most of the pairs' loss: one such validation pair (an Fg
    pulse 17 h before the end, 186 spreads of penicillin) made fno-pensim-v3's member 3 keep its second
    epoch, its validation pair loss a mean 29.8 over a median 0.037."""
    idx = np.arange(pairs.of.size)
    base, moved = pair_windows(pairs, n_hist, steps, idx, np.random.default_rng(0), start_after=0)
    scale, yield_scale = scales_at(scale, yield_scale, pairs.switch[idx], pairs.base.t.shape[1])
    d = ((moved["targets"] - base["targets"]) - (moved["states"][:, -1:] - base["states"][:, -1:])) / scale
    dy = (gained_kg(moved["targets"], moved) - gained_kg(base["targets"], base)) / yield_scale
    return ((d.abs().amax((1, 2)) > limit) | (dy.abs().amax(1) > limit)).numpy()


def pair_scale(pairs: PairData, n_hist: int, steps: int, floor: torch.Tensor, samples: int = 4096,
               seed: int = 0, bins: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The spread (steps, states) of the difference the plant's pairs accrue over a window's rollout (the
    difference after k steps minus the one at the window's last state), at least ``floor`` (states,): the
    unit of ``pair_loss``. (The difference itself, carried over from before the window, would swamp the
    response to the move.) Also the spread (steps,) of the pairs' difference in penicillin gained since the
    window's last state (kg, IndPenSim's bookkeeping), at least 1 g.

    ``bins`` > 0: one spread per part of the batch the switch falls in (``switch_bins``; (bins, steps, states)
    and (bins, steps), ``scales_at`` picks a window's): early in a batch the plant answers a move by a
    fraction of what it answers later (the H = 10 yield gradient at 50 h is about a fifth of the one at
    120 h, results/response-nofeed-v1), so in one spread over all pairs an early response's error, its sign
    included, costs little. A bin without samples takes the spread over all pairs."""
    rng = np.random.default_rng([seed, _STREAM_PAIRS, 100])
    idx = rng.integers(0, pairs.of.size, samples)
    b, m = pair_windows(pairs, n_hist, steps, idx, rng)
    d = ((m["targets"] - b["targets"]) - (m["states"][:, -1:] - b["states"][:, -1:])).double()
    dy = (gained_kg(m["targets"], m) - gained_kg(b["targets"], b)).double()

    def spread(sel):
        return (torch.maximum(d[sel].pow(2).mean(0).sqrt(), floor.double()[None]).float(),
                dy[sel].pow(2).mean(0).sqrt().clamp_min(1e-3).float())

    if not bins:
        return spread(slice(None))
    which = torch.from_numpy(switch_bins(pairs.switch[idx], pairs.base.t.shape[1], bins))
    per = [spread(which == i) if bool((which == i).any()) else spread(slice(None)) for i in range(bins)]
    return torch.stack([s for s, _ in per]), torch.stack([y for _, y in per])


_V, _P, _DISCHARGE = STATES.index("V"), STATES.index("P"), MODEL_INPUTS.index("discharge")


def gained_kg(states: torch.Tensor, window: dict) -> torch.Tensor:
    """Penicillin gained (B, steps) since a window's last state along predicted or true ``states`` (B, steps, S)
    under the window's future inputs (``operators.surrogate.step_yield_kg``, summed)."""
    last = window["states"][:, -1:]
    v = torch.cat([last[..., _V], states[..., _V]], dim=1)
    p = torch.cat([last[..., _P], states[..., _P]], dim=1)
    g = step_yield_kg(v[:, :-1], p[:, :-1], v[:, 1:], p[:, 1:], window["future_actions"][..., _DISCHARGE],
                      window["dts"])
    return g.cumsum(1)


def pair_loss(model: WorldModel, base: dict, moved: dict, scale: torch.Tensor, yield_scale: torch.Tensor | None = None,
              yield_weight: float = 0.0) -> torch.Tensor:
    """Mean squared error of the model's predicted pair difference against the plant's, in units of ``scale``;
    plus ``yield_weight`` times that of the difference in penicillin gained (``gained_kg``, in units of
    ``yield_scale``); both rollouts in one batch."""
    cat = {k: torch.cat([base[k], moved[k]]) for k in base}
    pred = model.rollout(History(cat["states"], cat["actions"], cat["t"]), cat["future_actions"], cat["dts"])
    nb = base["states"].shape[0]
    d_pred = pred[nb:] - pred[:nb]
    d_true = moved["targets"] - base["targets"]
    loss = (((d_pred - d_true) / scale) ** 2).mean()
    if yield_weight:
        dy_pred = gained_kg(pred[nb:], moved) - gained_kg(pred[:nb], base)
        dy_true = gained_kg(moved["targets"], moved) - gained_kg(base["targets"], base)
        loss = loss + yield_weight * (((dy_pred - dy_true) / yield_scale) ** 2).mean()
    return loss
