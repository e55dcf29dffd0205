"""Benchmarking world models on held-out batches.

nRMSE = RMSE / range of the channel in the evaluation data. Rollouts are
open loop over the whole batch from its first ``history_hours`` with the
logged actions; the yield of a rollout is IndPenSim's bookkeeping on the
predicted V and P (V_end P_end / 1000 + sum of discharge P dt / 1000) with
the first hours taken from the data, against the same on the truth.
"""
from __future__ import annotations

import time
import warnings

import numpy as np
import torch

from pendata.schema import window_points

from .base import History, ModelError, WorldModel
from .data import Trajectories, all_starts, simulated_trajectories, windows

PENSIMPY_STEPS_PER_S = 1150 / 2.73      # PenSimPy's C++ path: 1150 steps in 2.73 s per batch
HORIZONS_H = {"1h": 1.0, "10h": 10.0, "full": None}


def _nrmse(pred: np.ndarray, true: np.ndarray, rng_: np.ndarray) -> np.ndarray:
    return np.sqrt(np.nanmean((pred - true) ** 2, axis=0)) / rng_


def channel_range(tr: Trajectories) -> np.ndarray:
    flat = tr.states.reshape(-1, tr.states.shape[2])
    r = np.nanmax(flat, axis=0) - np.nanmin(flat, axis=0)
    return np.where(r > 0, r, 1.0)


def n_history(model: WorldModel, tr: Trajectories) -> int:
    """History points of the model's window at the data's interval."""
    return window_points(model.config.history_hours, tr.dt_h)


@torch.no_grad()
def one_step(model: WorldModel, tr: Trajectories, max_samples: int = 20000, seed: int = 0) -> dict:
    """One-step nRMSE per channel."""
    n_hist = n_history(model, tr)
    b, k = all_starts(tr, n_hist, 1)
    if b.size > max_samples:
        sel = np.random.default_rng(seed).choice(b.size, max_samples, replace=False)
        b, k = b[sel], k[sel]
    preds, trues = [], []
    for i in range(0, b.size, 2048):
        w = windows(tr, n_hist, k[i:i + 2048], b[i:i + 2048], 1)
        preds.append(model(History(w["states"], w["actions"], w["t"]), w["dts"][:, 0]).numpy())
        trues.append(w["targets"][:, 0].numpy())
    r = _nrmse(np.concatenate(preds), np.concatenate(trues), channel_range(tr))
    return dict(zip(model.config.states, r.tolist()))


def _history_and_future(model: WorldModel, tr: Trajectories, sl=slice(None)):
    n_hist = n_history(model, tr)
    k0 = n_hist - 1
    h = History(torch.from_numpy(tr.states[sl, :n_hist]), torch.from_numpy(tr.actions[sl, :n_hist]),
                torch.from_numpy(tr.t[sl, :n_hist].astype(np.float32)))
    fut = torch.from_numpy(tr.actions[sl, k0:-1])
    dts = torch.from_numpy(np.diff(tr.t[sl, k0:], axis=1).astype(np.float32))
    return n_hist, h, fut, dts


def _loop(model: WorldModel, tr: Trajectories, h: History, loop: bool):
    """With ``loop``, the feedback of the plant's PAA loop run on the model's own PAA (None where the model
    does not read the PAA feed: it predicts it); else None, the logged inputs."""
    if not loop:
        return None
    from .surrogate import PaaLoop

    pl = PaaLoop.for_model(model.config, h, tr.dt_h)
    return None if pl is None else pl.actions


@torch.no_grad()
def full_rollouts(model: WorldModel, tr: Trajectories, loop: bool = False) -> np.ndarray:
    """Open-loop predictions (B, n, S) of whole batches; the first window is the data.

    ``loop``: a model that reads the PAA feed gets the feed of the plant's PAA loop run on its own
    predicted PAA (``operators.surrogate.PaaLoop``, as every imagined batch in control) instead of the
    logged feed, which on a plant with the loop on is the loop's answer to the batch's true PAA.
    """
    n_hist, h, fut, dts = _history_and_future(model, tr)
    pred = model.rollout(h, fut, dts, feedback=_loop(model, tr, h, loop)).numpy()
    return np.concatenate([tr.states[:, :n_hist], pred], axis=1)


def batch_yield(states: np.ndarray, tr: Trajectories, names) -> np.ndarray:
    """IndPenSim's yield (kg) of trajectories (B, n, S)."""
    v = states[:, :, list(names).index("V")]
    p = states[:, :, list(names).index("P")]
    dt = np.diff(tr.t, axis=1)
    removed = np.nansum(tr.discharge[:, 1:] * p[:, 1:] * dt, axis=1)
    return (v[:, -1] * p[:, -1] + removed) / 1000.0


def rollout_metrics(model: WorldModel, tr: Trajectories, loop: bool = False) -> dict:
    """nRMSE per channel at the horizons of HORIZONS_H, and the final-yield errors (``loop``: ``full_rollouts``'s)."""
    return metrics_of_rollouts(full_rollouts(model, tr, loop), tr, n_history(model, tr), model.config.states)


def metrics_of_rollouts(pred: np.ndarray, tr: Trajectories, n_hist: int, names) -> dict:
    """``rollout_metrics`` of given whole-batch predictions (B, n, S), the first ``n_hist`` points the data's."""
    rng_ = channel_range(tr)
    out = {}
    for name, hours in HORIZONS_H.items():
        end = pred.shape[1] if hours is None else n_hist + int(round(hours / tr.dt_h))
        p = pred[:, n_hist:end].reshape(-1, pred.shape[2])
        t = tr.states[:, n_hist:end].reshape(-1, pred.shape[2])
        out[name] = dict(zip(names, _nrmse(p, t, rng_).tolist()))
    return {"rollout_nrmse": out, **yield_errors(pred, tr, names)}


@torch.no_grad()
def member_full_rollouts(model, tr: Trajectories, chunk: int = 64, loop: bool = False) -> np.ndarray:
    """Every ensemble member's open-loop predictions (K, B, n, S) of whole batches; the first window is the data
    (``loop``: as ``full_rollouts``'s, each member's feed from its own PAA)."""
    out = []
    for i in range(0, tr.n_batches, chunk):
        sl = slice(i, i + chunk)
        n_hist, h, fut, dts = _history_and_future(model, tr, sl)
        pred = model.member_rollouts(h, fut, dts, feedback=_loop(model, tr, h, loop)).numpy()
        first = np.broadcast_to(tr.states[None, sl, :n_hist], (pred.shape[0],) + tr.states[sl, :n_hist].shape)
        out.append(np.concatenate([first, pred], axis=2))
    return np.concatenate(out, axis=1)


#: the nominal coverage of +-2 standard deviations of a normal distribution
COVERAGE_2SD = 0.9545


def spread_calibration(model, tr: Trajectories) -> list[float]:
    """Per state channel, the factor on the members' std that makes +-2 spreads hold 95.45 % of ``tr``'s points.

    Scored on the points after the window of whole-batch rollouts (meant for the
    validation split, never the test split); 1 where the members never disagree.
    """
    pred = member_full_rollouts(model, tr)
    n_hist = n_history(model, tr)
    mean, sd = pred.mean(axis=0)[:, n_hist:], pred.std(axis=0, ddof=1)[:, n_hist:]
    err = np.abs(tr.states[:, n_hist:] - mean)
    out = []
    for c in range(mean.shape[-1]):
        ok = sd[..., c] > 0
        z = err[..., c][ok] / sd[..., c][ok]
        out.append(float(np.quantile(z, COVERAGE_2SD) / 2) if z.size else 1.0)
    return [v if np.isfinite(v) and v > 0 else 1.0 for v in out]


def coverage(pred: np.ndarray, tr: Trajectories, n_hist: int, names, scale=None) -> dict:
    """Fraction of true points inside the members' mean +- 2 spreads, per horizon of HORIZONS_H and channel.

    ``pred``: member predictions (K, B, n, S); ``scale``: the spread factor per channel (default 1).
    """
    mean, sd = pred.mean(axis=0), pred.std(axis=0, ddof=1)
    if scale is not None:
        sd = sd * np.asarray(scale)
    inside = np.abs(tr.states - mean) <= 2 * sd
    out = {}
    for name, hours in HORIZONS_H.items():
        end = pred.shape[2] if hours is None else n_hist + int(round(hours / tr.dt_h))
        out[name] = dict(zip(names, inside[:, n_hist:end].reshape(-1, len(names)).mean(axis=0).tolist()))
    return out


def ensemble_metrics(model, tr: Trajectories, loop: bool = False) -> dict:
    """Each member's rollout metrics beside the ensemble's, and the coverage of its spread (raw and calibrated);
    ``loop``: ``full_rollouts``'s."""
    pred = member_full_rollouts(model, tr, loop=loop)
    n_hist, names = n_history(model, tr), model.config.states
    scale = model.spread_scale.numpy()
    return {"members": [metrics_of_rollouts(p, tr, n_hist, names) for p in pred],
            "coverage": coverage(pred, tr, n_hist, names, scale), "coverage_raw": coverage(pred, tr, n_hist, names),
            "spread_scale": dict(zip(names, scale.tolist()))}


def yield_errors(pred: np.ndarray, tr: Trajectories, names) -> dict:
    """Final-yield errors (%) of predicted trajectories against the data's, and their median |error|."""
    err = (batch_yield(pred, tr, names) / batch_yield(tr.states.astype(np.float64), tr, names) - 1) * 100
    return {"yield_error_pct": err.tolist(), "yield_error_pct_median": float(np.median(np.abs(err)))}


@torch.no_grad()
def throughput(model: WorldModel, batch: int, seconds: float = 2.0, n_hist: int | None = None) -> float:
    """Predicted batch-steps per second (forward passes on batch x history, no grad)."""
    n_hist = n_hist or model.config.n_history
    g = torch.Generator().manual_seed(0)
    h = History(torch.randn(batch, n_hist, model.n_states, generator=g) * model.state_std + model.state_mean,
                torch.randn(batch, n_hist, len(model.config.actions), generator=g),
                torch.arange(n_hist, dtype=torch.float32).repeat(batch, 1) * model.config.train_dt_h)
    dt = torch.full((batch,), model.config.train_dt_h)
    model(h, dt)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        model(h, dt)
        n += 1
    return n * batch / (time.perf_counter() - t0)


def simulator_steps_per_s(n: int = 100) -> float:
    """Batch-steps per second of pendata's own simulator on n default batches."""
    from pendata import Engine, Recipe

    eng = Engine()
    eng.reset(list(range(1, n + 1)))
    tab = Recipe().table(eng.dt_h, eng.n_steps)
    u = np.broadcast_to(tab, (n,) + tab.shape)
    eng2 = Engine()
    eng2.reset([1])
    eng2.run(tab[None])                    # the compiled kernel is loaded
    t0 = time.perf_counter()
    eng.run(u)
    return n * eng.n_steps / (time.perf_counter() - t0)


def transfer(model: WorldModel, datasets, root=None) -> list[dict]:
    """Rollout metrics of one model on the test split of each dataset (other sampling rates), no retraining.

    Each record carries ``ratio_to_training_rate``: its full-rollout nRMSE over
    that of the dataset at the model's training interval (the first one if none is).
    """
    from .data import load_for_model

    records = []
    for ds in datasets:
        tr = load_for_model(ds, "test", model.config, root)
        rec = {"model": model.family, "dataset": tr.source["id"], "dt_h": tr.dt_h,
               "train_dt_h": model.config.train_dt_h}
        rec.update(rollout_metrics(model, tr))
        records.append(rec)
    base = next((r for r in records if abs(r["dt_h"] - model.config.train_dt_h) < 1e-9), records[0])
    for r in records:
        f, b = r["rollout_nrmse"]["full"], base["rollout_nrmse"]["full"]
        r["ratio_to_training_rate"] = {c: f[c] / b[c] for c in f}
    return records


REFERENCES = ("mean", "floor", "true", "estimated")
#: futures of the disturbance process the floor averages
FLOOR_DRAWS = 16


def _estimated_replay(eng, folder, split, inputs: np.ndarray, n_hist: int, dt_h: float) -> np.ndarray:
    """Rows (B, n - 1, RECORD) after t = 0: the plant to the window's last point, then the UKF's estimate on."""
    import pendata
    from pendata.env import filter_rows
    from pendata.schema import BY_NAME
    from pendata.sim.engine import RECORD

    recorded = [c for c in RECORD if c in BY_NAME]
    data = pendata.arrays(folder, split=split, channels=recorded, dtype=np.float64).values
    rows = np.full(data.shape[:2] + (len(RECORD),), np.nan)
    rows[:, :, [RECORD.index(c) for c in recorded]] = data
    k0 = n_hist - 1
    est = [filter_rows(r, dt_h, [k0])[0] for r in rows]
    head = np.stack([eng.step(inputs[:, j]) for j in range(1, k0 + 1)], axis=1)
    eng.make_estimated(np.stack([y for y, _ in est]), np.stack([b for _, b in est]))
    return np.concatenate([head, eng.run(inputs[:, k0 + 1:])], axis=1)


def mechanistic_replay(dataset, tr: Trajectories, names, split: str = "test", root=None, hidden: str = "mean",
                       known_h: float = 8.0, draws: int = FLOOR_DRAWS, seed: int = 0) -> np.ndarray | None:
    """IndPenSim's own equations replaying each batch's logged manipulated inputs (its loops included):
    whole-batch predictions (B, n, len(names)), float64, the first point each batch's true initial state.

    Every batch starts from its true initial state. What the replay knows of
    the batch's hidden random parameters (mu_p, mu_x, the kLa constant, the
    PAA and nitrogen feed concentrations) and of its disturbances sets the row:

    - ``"mean"``: parameters at their mean over the training batches, no
      disturbances: a model of the right structure that does not know the batch.
    - ``"floor"``: the batch's true parameters and its true disturbances up to
      ``known_h`` hours (a model's history window), then ``draws`` fresh
      futures of the same disturbance process; the prediction is their mean.
      No model that reads the first ``known_h`` hours and the logged inputs
      knows more of the batch, so its error estimates the floor of open-loop
      prediction. An estimate: the draws are finite, a model without that
      knowledge can land below it on one channel by chance, and the logged
      inputs of feedback-controlled batches (IndPenSim's PAA loop) carry some
      information about the future disturbances.
    - ``"true"``: true parameters and disturbances: the replay reproduces the data.
    - ``"estimated"``: the batch's own run up to the end of the ``known_h`` window, then the state and the
      four seeded parameters as the control environment's UKF estimates them from the batch's measurements
      in that window (``pendata.env.filter_rows``: online DO2 and off-gas, the assays as reported), the other
      parameters nominal, no disturbances: a right-structure model identified in context from the data.

    None for datasets that are not plain ``pendata generate`` output (variants, foreign data).
    """
    import pendata
    from pendata import store
    from pendata.sim import Engine, Settings
    from pendata.sim import control as ctl
    from pendata.sim.disturbances import DIST_STEP_H, redraw_disturbances
    from pendata.sim.engine import RECORD

    if hidden not in REFERENCES:
        raise ModelError(f"unknown reference {hidden!r} (choose {', '.join(REFERENCES)})")
    folder = store.resolve(dataset, root)
    config = store.read_manifest(folder).get("config", {})
    if "batches" not in config or "transform" in config or "dt_minutes" not in config:
        return None
    arr = pendata.arrays(folder, split=split, channels=list(ctl.MANIPULATED), dtype=np.float64)
    if arr.values.shape[1] != tr.t.shape[1] or not np.array_equal(arr.batches["batch"], tr.batch_ids):
        return None
    k = draws if hidden == "floor" else 1
    eng = Engine(float(config["dt_minutes"]))
    eng.reset(np.repeat(tr.batch_ids, k), Settings(fault=np.repeat(np.asarray(arr.batches["fault"], dtype=int), k),
                                                   paa_control=np.zeros(tr.n_batches * k, dtype=bool)))
    if hidden == "mean":
        train_meta = pendata.arrays(folder, split="train", channels=["Fs"]).batches
        eng.BASE[:] = [np.mean(train_meta[f"ic_{c}"]) for c in ("mup", "mux", "alpha_kla", "N_conc_paa", "PAA_c")]
        eng.C[:, ctl.C_MUX] = eng.BASE[:, 1]       # the loop's copy of mu_x,max, set at reset
        eng.DIST[:] = 0.0
    n_hist = window_points(known_h, tr.dt_h)
    if hidden == "floor":
        # row j acts over IndPenSim's loop step j, (j, j + 1] x 12 min: keep those that act inside the window
        end_h = (n_hist - 1) * tr.dt_h
        eng.DIST[:] = redraw_disturbances(eng.DIST, int(np.ceil(end_h / DIST_STEP_H - 1e-9)) - 1,
                                          np.random.default_rng(seed))
    if hidden == "estimated":
        rec = _estimated_replay(eng, folder, split, arr.values, n_hist, tr.dt_h)
    else:
        rec = eng.run(np.repeat(arr.values[:, 1:], k, axis=0))
    rec = rec[:, :, [RECORD.index(c) for c in names]].reshape(tr.n_batches, k, rec.shape[1], len(names))
    with warnings.catch_warnings():                     # a batch whose every draw failed stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        rec = np.nanmean(rec, axis=1)
    return np.concatenate([tr.states[:, :1].astype(np.float64), rec], axis=1)


def mechanistic_reference(dataset, tr: Trajectories, names, split: str = "test", root=None, hidden: str = "mean",
                          known_h: float = 8.0, draws: int = FLOOR_DRAWS, seed: int = 0) -> dict | None:
    """The metrics of ``mechanistic_replay``, scored on the points after a ``known_h`` window, as a model's
    rollout from that window is (``rollout_metrics``); None where the replay does not apply."""
    pred = mechanistic_replay(dataset, tr, names, split=split, root=root, hidden=hidden, known_h=known_h,
                              draws=draws, seed=seed)
    if pred is None:
        return None
    n_hist = window_points(known_h, tr.dt_h)
    rng_ = channel_range(tr)
    label = {"mean": "mean parameters", "floor": f"true parameters, disturbances known to {known_h:g} h",
             "true": "true parameters",
             "estimated": f"state and parameters a UKF identifies from the first {known_h:g} h"}[hidden]
    out = {"model": f"mechanistic ({label})", "family": "reference", "params": 0, "dataset": tr.source["id"],
           "reference": hidden, "rollout_nrmse": {"full": dict(zip(names, _nrmse(
               pred[:, n_hist:].reshape(-1, len(names)), tr.states[:, n_hist:].reshape(-1, len(names)),
               rng_).tolist()))}}
    if hidden == "floor":
        out.update(known_h=known_h, draws=draws)
    elif hidden == "estimated":
        out.update(known_h=known_h)
    out.update(yield_errors(pred, tr, names))
    return out


def references(dataset, tr: Trajectories, names, split: str = "test", root=None, known_h: float = 8.0) -> list[dict]:
    """The mean-parameter replay and the floor of ``mechanistic_reference``; [] where they do not apply."""
    rows = [mechanistic_reference(dataset, tr, names, split=split, root=root, hidden=h, known_h=known_h)
            for h in ("mean", "floor")]
    return [r for r in rows if r]


#: what the reference rows are, for tables that print them
REFERENCE_NOTE = ("The mechanistic rows are IndPenSim's own equations replaying the logged inputs from each batch's "
                  "true initial state. *Mean parameters*: the batch's random parameters (mu_p, mu_x, kLa, the PAA and "
                  "nitrogen feed concentrations) at their training-set means and no disturbances, a model of the "
                  "right structure that does not know the batch. *True parameters, disturbances known to h*: the "
                  "batch's own parameters and disturbances over the history window, then the mean over "
                  f"{FLOOR_DRAWS} fresh futures of IndPenSim's disturbance process; no model reading that window and "
                  "the logged inputs knows more of the batch, so this row estimates the floor of open-loop prediction "
                  "(an estimate: finite draws, and a model can land below it on one channel by chance). Both rows "
                  "are scored, as the models are, on the points after the window.")


def benchmark(model: WorldModel, tr: Trajectories, name: str, sim_steps_per_s: float | None = None,
              timing: bool = True) -> dict:
    """The benchmark record of one model on one dataset split."""
    rec = {"model": name, "family": model.family, "params": model.n_params(), "dataset": tr.source["id"],
           "one_step_nrmse": one_step(model, tr)}
    rec.update(rollout_metrics(model, tr))
    if hasattr(model, "member_rollouts"):
        rec["ensemble"] = ensemble_metrics(model, tr)
    if timing:
        rec.update(speed(model, sim_steps_per_s))
    return rec


def speed(model: WorldModel, sim_steps_per_s: float | None = None) -> dict:
    """A benchmark record's throughput fields, measured now: steps/s at batch 1, batch-steps/s at batch 1024 and
    the ratio to PenSimPy's (on a machine that runs nothing else, or the figures are the contention's)."""
    fast = throughput(model, 1024)
    return {"steps_per_s_batch1": throughput(model, 1), "steps_per_s_batch1024": fast,
            "simulator_steps_per_s": sim_steps_per_s, "pensimpy_speedup": fast / PENSIMPY_STEPS_PER_S}


def action_response(model: WorldModel, seeds, channel: str = "Fs", factor: float = 1.1) -> dict:
    """How well a model predicts the yield change of an input change, against the plant's.

    Each seed's batch runs twice on the simulator: under the recipe, and with
    ``channel`` scaled by ``factor`` (within its bounds) after the model's
    history window, the plant's loops reacting as they do. The model rolls out
    both open loop from the shared window under each run's applied inputs; the
    record holds the true and the predicted yield change (kg) per seed.
    """
    from pendata.sim import Engine
    from pendata.sim import control as ctl
    from pendata.sim.recipes import BOUNDS, Recipe

    if channel not in ctl.MANIPULATED:
        raise ValueError(f"unknown input {channel!r} (choose {', '.join(ctl.MANIPULATED)})")
    seeds = list(seeds)
    names = model.config.states
    eng = Engine(round(model.config.train_dt_h * 60, 6))
    base = Recipe().table(eng.dt_h, eng.n_steps)
    j = ctl.MANIPULATED.index(channel)
    after = window_points(model.config.history_hours, eng.dt_h) - 1     # the window's last point
    moved = base.copy()
    moved[after:, j] = np.clip(moved[after:, j] * factor, *BOUNDS[channel])
    out = {}
    for name, tab in (("base", base), ("moved", moved)):
        rows0 = eng.reset(seeds)
        rec = eng.run(np.broadcast_to(tab, (len(seeds),) + tab.shape))
        tr = simulated_trajectories(np.concatenate([rows0[:, None], rec], axis=1), eng.dt_h, seeds, names,
                                    model.config.actions)
        out[name] = (batch_yield(tr.states.astype(np.float64), tr, names),
                     batch_yield(full_rollouts(model, tr), tr, names))
    true = out["moved"][0] - out["base"][0]
    pred = out["moved"][1] - out["base"][1]
    return {"model": model.family, "channel": channel, "factor": factor, "seeds": seeds,
            "true_delta_kg": true.tolist(), "pred_delta_kg": pred.tolist(),
            "true_mean_kg": float(true.mean()), "pred_mean_kg": float(pred.mean()),
            "sign_agreement": float(np.mean(np.sign(true) == np.sign(pred)))}
