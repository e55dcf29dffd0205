"""Kalman filtering of unmeasured states: X, P, S and the assayed channels.

The process model is IndPenSim's own right-hand side, driven by the logged
inputs (feeds, aeration, pressure, discharge, and the acid/base and
cooling/heating flows the plant's loops applied), integrated open loop with
nominal (undisturbed) parameters. The filter state holds the unmeasured and
fast states in log or linear form, plus three seeded parameters as random
walks (mu_x,max, mu_p, the kLa constant, the PAA feed concentration), so the
filter learns each batch's kinetics:

    S, DO2, O2, CO2outgas, CO2_d, P, a0, a1, a3, a4, PAA, NH3, viscosity, mu_x,max, mu_p, alpha_kla, PAA_c

The other model states are known from online measurements (V, pH, T) or
carried along with the filtered mean (vacuole populations, culture age).

Measurements: online DO2, O2 and CO2 in the off-gas at every row; offline
assays of X, P, PAA, NH3 and viscosity at their sample times. An assay
arrives late; when it does, the filter rolls back to the assay's sample time,
applies it there, and re-filters forward through the rows already seen
(exact handling of out-of-sequence measurements). Estimates at a row use only
data available by that row's time; the RTS smoother uses all of it.

filterpy provides the unscented and extended Kalman filters; the sigma
points of the UKF are propagated through the model together, in one compiled
call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter, unscented_transform

from .sim import control as ctl
from .sim import model as m
from .sim.engine import nominal_params, propagate

# ---------------------------------------------------------------- filter state
# (model state or parameter index, transform offset; None = linear)
_LOG = "log"
STATE = (
    ("S", m.S, 0.05), ("DO2", m.DO2, None), ("O2", m.O2, None), ("CO2outgas", m.CO2OUT, None),
    ("CO2_d", m.CO2D, None), ("P", m.P, 0.05), ("a0", m.A0, 0.0), ("a1", m.A1, 0.0), ("a3", m.A3, 0.01),
    ("a4", m.A4, 0.01), ("PAA", m.PAA, 0.0), ("NH3", m.NH3, 0.0), ("viscosity", m.VISC, 0.0),
)
PARAMS = (("mu_x_max", 1, 0.41), ("mu_p", 0, 0.041), ("alpha_kla", 2, 85.0), ("PAA_c", 4, 530000.0))
N_X = len(STATE) + len(PARAMS)
NAMES = tuple(s[0] for s in STATE) + tuple(p[0] for p in PARAMS)
_I = {n: i for i, n in enumerate(NAMES)}
_IDX = np.array([s[1] for s in STATE])
_OFF = np.array([np.nan if s[2] is None else s[2] for s in STATE])
_ISLOG = ~np.isnan(_OFF)
_LOG_MAX = math.log(1e7)
S_MAX = 600.0

#: channels the filter estimates (with _hat and _std columns)
#: the dissolved CO2 last: the plant's growth and production switch off where it nears 7570 mg/L, so a model of
#: the response to aeration and back pressure reads it (``operators.train.TrainConfig.extra_states``)
OUTPUTS = ("X", "P", "S", "PAA", "NH3", "viscosity", "CO2_d")
ONLINE = ("DO2", "O2", "CO2outgas")
OFFLINE = ("X", "P", "PAA", "NH3", "viscosity")


@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of the measurements the filter fuses."""

    online: dict = field(default_factory=lambda: {"DO2": 0.2, "O2": 0.0005, "CO2outgas": 0.01})
    # relative (fraction of the value)
    offline_rel: dict = field(default_factory=lambda: {"X": 0.03, "P": 0.03, "PAA": 0.03, "NH3": 0.03,
                                                       "viscosity": 0.05})


# process noise per sqrt(hour), in filter coordinates (log states: relative)
_Q_PER_H = {
    "S": 0.1, "DO2": 0.3, "O2": 0.001, "CO2outgas": 0.01, "CO2_d": 0.1, "P": 0.01, "a0": 0.04, "a1": 0.025,
    "a3": 0.02, "a4": 0.02, "PAA": 0.01, "NH3": 0.01, "viscosity": 0.01,
    "mu_x_max": 0.01, "mu_p": 0.01, "alpha_kla": 0.003, "PAA_c": 0.005,
}
# initial uncertainty (from IndPenSim's seeding spreads)
_P0_SD = {
    "S": 0.15, "DO2": 0.6, "O2": 0.05, "CO2outgas": 0.002, "CO2_d": 0.05, "P": 0.05, "a0": 0.15, "a1": 0.15,
    "a3": 0.05, "a4": 0.05, "PAA": 0.04, "NH3": 0.03, "viscosity": 0.01,
    "mu_x_max": 0.06, "mu_p": 0.06, "alpha_kla": 0.12, "PAA_c": 0.04,
}
_NOMINAL = {"S": 1.0, "DO2": 15.0, "O2": 0.2, "CO2outgas": 0.038, "CO2_d": 0.0, "P": 0.0, "a0": 0.5 / 3,
            "a1": 1.0 / 3, "a3": 0.0, "a4": 0.0, "PAA": 1400.0, "NH3": 1700.0, "viscosity": 4.0}


def to_model(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Filter coordinates (k x N_X) -> (state values k x len(STATE), parameters k x 3)."""
    x = np.atleast_2d(x)
    ns = len(STATE)
    vals = x[:, :ns].copy()
    vals[:, _ISLOG] = np.exp(np.minimum(vals[:, _ISLOG], _LOG_MAX)) - _OFF[_ISLOG]
    # sugar cannot exceed its 600 g/L feed; wide log-space sigma points would say otherwise
    vals[:, 0] = np.minimum(vals[:, 0], S_MAX)
    return vals, np.exp(np.minimum(x[:, ns:], _LOG_MAX))


def from_model(vals: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_model`."""
    vals = np.atleast_2d(vals).copy()
    vals[:, _ISLOG] = np.log(np.maximum(vals[:, _ISLOG] + _OFF[_ISLOG], 1e-12))
    return np.hstack([vals, np.log(np.atleast_2d(params))])


def outputs(x: np.ndarray) -> np.ndarray:
    """Estimated channels (k x len(OUTPUTS)) of filter points x (k x N_X)."""
    v, _ = to_model(x)
    g = {n: v[:, i] for i, (n, _, _) in enumerate(STATE)}
    return np.stack([g["a0"] + g["a1"] + g["a3"] + g["a4"], g["P"], g["S"], g["PAA"], g["NH3"], g["viscosity"],
                     g["CO2_d"]], axis=1)


# ---------------------------------------------------------------- process model
class Process:
    """The mechanistic model as the filter's transition over one interval."""

    def __init__(self, n_conc_paa: float = 150000.0, rtol: float = 1e-4) -> None:
        self.full = np.zeros(m.N_STATES)
        self.full[m.VISC] = 4.0
        self.n_conc_paa = n_conc_paa
        self.rtol = rtol

    def set_measured(self, v: float, ph: float, temp: float, wt: float) -> None:
        """Known states from the online measurements at the current time."""
        self.full[m.V] = v
        self.full[m.H] = 10.0 ** (-ph)
        self.full[m.T] = temp
        self.full[m.WT] = wt

    def run(self, x: np.ndarray, u: np.ndarray, t0: float, t1: float, carry: bool) -> np.ndarray:
        """Propagate filter points x (k x N_X) over (t0, t1] under applied inputs u (11,).

        With ``carry``, the first point is the mean: the carried states (vacuoles,
        culture age, volume, ...) follow it.
        """
        k = x.shape[0]
        vals, prm = to_model(x)
        y = np.tile(self.full, (k, 1))
        y[:, _IDX] = vals
        y[:, m.MUP_INT] = 0.0
        y[:, m.MUX_INT] = 0.0
        base = np.empty((k, 5))
        base[:, 0] = prm[:, 1]
        base[:, 1] = prm[:, 0]
        base[:, 2] = prm[:, 2]
        base[:, 3] = self.n_conc_paa
        base[:, 4] = prm[:, 3]
        p = nominal_params(base, np.tile(u, (k, 1)), SWITCH_WIDTH)
        if t1 > t0:
            ok = propagate(y, p, t0, t1, self.rtol)
            if not ok.all():  # a diverging point keeps its start (the filter's Q covers the rest)
                bad = ~ok
                y[bad] = np.tile(self.full, (bad.sum(), 1))
                y[np.ix_(bad, _IDX)] = vals[bad]
            # the plant's own guard (IndPenSim floors its states after every step)
            head = y[:, :m.N_FLOORED]
            head[head <= 0.0] = 0.001
        if carry:
            self.full = y[0].copy()
        return np.hstack([from_model(y[:, _IDX], prm)])


#: states that measurements do not update (Schmidt "consider" states): sugar is fast,
#: unmeasured and set by the model from the rest; letting off-gas residuals move it
#: through sigma-point correlations made it jump by orders of magnitude
CONSIDER = np.array([_I["S"]])


#: physical bounds of the filter's states and parameters (model units); the mean is
#: projected onto them after every update (a linearised update can overshoot wildly)
BOUNDS = {"S": (0.0, S_MAX), "DO2": (-5.0, 60.0), "O2": (0.0, 0.25), "CO2outgas": (0.0, 10.0),
          "CO2_d": (0.0, 50.0), "P": (0.0, 80.0), "a0": (1e-4, 50.0), "a1": (1e-4, 80.0), "a3": (0.0, 50.0),
          "a4": (0.0, 50.0), "PAA": (1.0, 20000.0), "NH3": (1.0, 20000.0), "viscosity": (1.0, 500.0)}
_PARAM_RANGE = (0.25, 4.0)   # times the nominal value


def project(x: np.ndarray) -> np.ndarray:
    """The filter mean moved into the physical bounds."""
    vals, prm = to_model(x[None, :])
    for i, (name, _, _) in enumerate(STATE):
        lo, hi = BOUNDS[name]
        vals[0, i] = min(max(vals[0, i], lo), hi)
    nominal = np.array([p[2] for p in PARAMS])
    prm[0] = np.clip(prm[0], nominal * _PARAM_RANGE[0], nominal * _PARAM_RANGE[1])
    return from_model(vals, prm)[0]


def consider_update(x, P, Pxz, S, y):
    """Kalman update whose gain leaves the CONSIDER states alone (covariance in the any-gain form)."""
    K = Pxz @ np.linalg.inv(S)
    K[CONSIDER] = 0.0
    x = project(x + K @ y)
    P = P - K @ Pxz.T - Pxz @ K.T + K @ S @ K.T
    return K, x, 0.5 * (P + P.T)


#: the filter's model smooths IndPenSim's PAA (1 mg/L wide) and CO2 inhibition switches
#: to about its own uncertainty in PAA (tens of mg/L) and dissolved CO2: with a step,
#: a PAA estimate a few mg/L off the 2400 threshold stops or starts all growth
SWITCH_WIDTH = (50.0, 50.0)


def _q(dt_h: float) -> np.ndarray:
    return np.diag([(_Q_PER_H[n] ** 2) * max(dt_h, 1e-6) for n in NAMES])


# ---------------------------------------------------------------- filters
class _BatchedUKF(UnscentedKalmanFilter):
    """filterpy's UKF with all sigma points propagated (and measured) in one call each."""

    def update(self, z, R=None, UT=None, hx=None, **hx_args):
        # filterpy's update, with hx applied to all sigma points at once
        sigmas_h = np.atleast_2d(hx(self.sigmas_f))
        self.sigmas_h = sigmas_h
        zp, self.S = unscented_transform(sigmas_h, self.Wm, self.Wc, R, self.z_mean, self.residual_z)
        self.SI = self.inv(self.S)
        Pxz = self.cross_variance(self.x, zp, self.sigmas_f, sigmas_h)
        self.y = self.residual_z(z, zp)
        self.K, self.x, self.P = consider_update(self.x, self.P, Pxz, self.S, self.y)
        self.z = np.array(z, copy=True)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        sig = self.points_fn.sigma_points(self.x, self.P)
        self._sigmas_prior = sig
        # Merwe's first sigma point is the mean: the carried model states follow it
        self.sigmas_f = fx_args["process"].run(sig, fx_args["u"], fx_args["t0"], fx_args["t1"], carry=True)
        # filterpy's predict redraws sigmas_f around the prior afterwards; the smoother needs these
        self._sigmas_propagated = self.sigmas_f.copy()


@dataclass
class _Record:
    t: float
    x: np.ndarray
    P: np.ndarray
    full: np.ndarray
    x_pred: np.ndarray | None = None   # prior at t (after the predict into t)
    P_pred: np.ndarray | None = None
    C: np.ndarray | None = None        # cross-covariance of the previous posterior and this prior


class Estimator:
    """UKF or EKF over one batch's rows, with late assays and an RTS smoother."""

    def __init__(self, method: str = "ukf", noise: NoiseModel | None = None) -> None:
        if method not in ("ukf", "ekf"):
            raise ValueError(f"unknown filter {method!r} (choose ukf or ekf)")
        self.method = method
        self.noise = noise or NoiseModel()
        self.process = Process()

    # -- filter objects
    def _init(self, z0: dict) -> None:
        x0_vals = np.array([_NOMINAL[n] for n, _, _ in STATE])
        params = np.array([p[2] for p in PARAMS])
        x0 = from_model(x0_vals, params)[0]
        P0 = np.diag([_P0_SD[n] ** 2 for n in NAMES])
        if self.method == "ukf":
            pts = MerweScaledSigmaPoints(N_X, alpha=0.5, beta=2.0, kappa=0.0)
            f = _BatchedUKF(dim_x=N_X, dim_z=len(ONLINE), dt=0.2, hx=None, fx=None, points=pts)
        else:
            f = ExtendedKalmanFilter(dim_x=N_X, dim_z=len(ONLINE))
        f.x = x0.copy()
        f.P = P0
        self.f = f
        self.process.full[_IDX] = to_model(x0)[0][0]

    def _predict(self, u: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """Predict from t0 to t1; return the cross-covariance for the smoother."""
        f = self.f
        q = _q(t1 - t0)
        x_prev, P_prev = f.x.copy(), f.P.copy()
        if self.method == "ukf":
            f.Q = q
            f.predict(dt=t1 - t0, process=self.process, u=u, t0=t0, t1=t1)
            sig = f._sigmas_prior
            C = ((sig - x_prev).T * f.Wc) @ (f._sigmas_propagated - f.x)
        else:
            eps = 1e-4
            pts = np.vstack([x_prev, x_prev + eps * np.eye(N_X)])
            out = self.process.run(pts, u, t0, t1, carry=True)
            F = (out[1:] - out[0]).T / eps
            f.x = out[0]
            f.F = F
            f.P = F @ P_prev @ F.T + q
            C = P_prev @ F.T
        f.P = 0.5 * (f.P + f.P.T)
        return C

    def _update(self, z_on: np.ndarray | None, z_off: dict | None) -> None:
        f = self.f
        names, vals, sds = [], [], []
        if z_on is not None:
            for name, v in zip(ONLINE, z_on):
                if np.isfinite(v):
                    names.append(name)
                    vals.append(v)
                    sds.append(self.noise.online[name])
        if z_off:
            for name, v in z_off.items():
                if np.isfinite(v):
                    names.append(name)
                    vals.append(v)
                    sds.append(max(self.noise.offline_rel[name] * abs(v), 1e-3))
        if not names:
            return
        z = np.array(vals)
        R = np.diag(np.square(sds))

        def hx(x):
            x2 = np.atleast_2d(x)
            v, _ = to_model(x2)
            out = outputs(x2)
            cols = []
            for n in names:
                if n in ONLINE:
                    cols.append(v[:, [s[0] for s in STATE].index(n)])
                else:
                    cols.append(out[:, OUTPUTS.index(n)])
            res = np.stack(cols, axis=1)
            return res[0] if np.ndim(x) == 1 else res

        if self.method == "ukf":
            f.update(z, R=R, hx=hx)   # on sigma points filterpy redrew around the prior (x, P)
        else:
            eps = 1e-5
            h0 = hx(f.x)
            H = np.stack([(hx(f.x + eps * e) - h0) / eps for e in np.eye(N_X)], axis=1)
            Pxz = f.P @ H.T
            f.K, f.x, f.P = consider_update(f.x, f.P, Pxz, H @ f.P @ H.T + R, z - h0)
        f.P = 0.5 * (f.P + f.P.T) + 1e-12 * np.eye(N_X)

    _POINTS = MerweScaledSigmaPoints(N_X, alpha=0.5, beta=2.0, kappa=0.0)

    def _moments(self, x: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of the OUTPUTS under N(x, P) (unscented transform)."""
        pts = self._POINTS
        try:
            sig = pts.sigma_points(x, P)
        except np.linalg.LinAlgError:
            sig = pts.sigma_points(x, P + 1e-9 * np.eye(N_X))
        mean, cov = unscented_transform(outputs(sig), pts.Wm, pts.Wc)
        return mean, np.sqrt(np.maximum(np.diag(cov), 0.0))

    # -- one batch, row by row
    def begin(self, t0: float, online0: np.ndarray, measured0: np.ndarray, capacity: int = 16384):
        """Start a batch at its first row; return (estimates, stds) of OUTPUTS there."""
        self._t = np.full(capacity, np.nan)
        self._u = np.full((capacity, ctl.N_APPLIED), np.nan)
        self._on = np.full((capacity, len(ONLINE)), np.nan)
        self._me = np.full((capacity, 4), np.nan)
        self._t[0], self._on[0], self._me[0] = t0, online0, measured0
        self._n = 1
        self._offrow: dict[float, dict] = {}
        self._applied: dict[float, dict] = {}
        self._init({})
        self.process.set_measured(*measured0)
        self._predict(np.zeros(ctl.N_APPLIED), t0, t0)     # sigma points of the prior, no motion
        self._update(online0, None)
        self._hist = [_Record(t0, self.f.x.copy(), self.f.P.copy(), self.process.full.copy())]
        self._rows = [0]
        return self._moments(self.f.x, self.f.P)

    def add_row(self, t: float, u: np.ndarray, online: np.ndarray, measured: np.ndarray,
                assays: list[tuple[float, dict]] = ()):
        """Add the next row (inputs u held over the interval that ends at t) and the assays
        reported by t ((sample time, {channel: value})); return (estimates, stds) at t."""
        k = self._n
        if k >= self._t.size:
            raise ValueError("more rows than the estimator's capacity")
        self._t[k], self._u[k], self._on[k], self._me[k] = t, u, online, measured
        self._n = k + 1
        view = self._views()
        for ts, zs in assays:
            self._rollback_and_apply(self._hist, self._rows, ts, zs, *view, self._applied, k)
        self._advance(self._hist, self._rows, k, *view, self._applied)
        return self._moments(self.f.x, self.f.P)

    def plant_state(self) -> tuple[np.ndarray, np.ndarray]:
        """What a mechanistic model knows of this batch from its measurements so far: the filter mean as
        IndPenSim's model state (``N_STATES``; the filtered states from the mean, the measured V, pH, T, Wt,
        the rest carried along with the mean) and the engine's base parameters (5: the estimated mu_p,
        mu_x,max, kLa constant and PAA_c; N_conc_paa, which the filter does not estimate, at its nominal
        value; ``pendata.sim.disturbances.BASE_NAMES``)."""
        vals, prm = to_model(self.f.x[None, :])
        y = self.process.full.copy()
        y[_IDX] = vals[0]
        y[m.MUP_INT] = y[m.MUX_INT] = 0.0
        return y, np.array([prm[0, 1], prm[0, 0], prm[0, 2], self.process.n_conc_paa, prm[0, 3]])

    def smoothed(self) -> tuple[np.ndarray, np.ndarray]:
        """RTS-smoothed (estimates, stds) of every row added so far."""
        return self._rts(self._hist, self._rows, self._n)

    def _views(self):
        n = self._n
        return self._t[:n], self._u[:n], self._on[:n], self._me[:n]

    def run(self, t: np.ndarray, u: np.ndarray, online: np.ndarray, measured: np.ndarray,
            assays: list[tuple[float, float, dict]], smooth: bool = False) -> dict[str, np.ndarray]:
        """Filter one batch.

        t (rows,) times; u (rows, 11) applied inputs over (t[k-1], t[k]];
        online (rows, 3) DO2, O2, CO2outgas; measured (rows, 4) V, pH, T, Wt;
        assays: (sample time, report time, {channel: value}).
        Returns {<channel>_hat, <channel>_std} (and _smooth, _smooth_std) per row.
        """
        n = len(t)
        hat = np.full((n, len(OUTPUTS)), np.nan)
        std = np.full((n, len(OUTPUTS)), np.nan)
        hat[0], std[0] = self.begin(t[0], online[0], measured[0], capacity=n)
        pending = sorted(assays, key=lambda a: a[1])
        for k in range(1, n):
            due = []
            while pending and pending[0][1] <= t[k] + 1e-9:
                ts, _, zs = pending.pop(0)
                due.append((ts, zs))
            hat[k], std[k] = self.add_row(t[k], u[k], online[k], measured[k], due)
        out = {}
        for j, name in enumerate(OUTPUTS):
            out[f"{name}_hat"] = hat[:, j]
            out[f"{name}_std"] = std[:, j]
        if smooth:
            view = self._views()
            for ts, _, zs in pending:   # assays reported after the last row still inform the smoother
                self._rollback_and_apply(self._hist, self._rows, ts, zs, *view, self._applied, n)
            sm, ss = self.smoothed()
            for j, name in enumerate(OUTPUTS):
                out[f"{name}_smooth"] = sm[:, j]
                out[f"{name}_smooth_std"] = ss[:, j]
        return out

    def _advance(self, hist, row_of_record, k, t, u, online, measured, applied):
        """Process row k (predict into t[k], update with its online data and any assay sampled at t[k])."""
        t0 = hist[-1].t
        C = self._predict(u[k], t0, t[k])
        x_pred, P_pred = self.f.x.copy(), self.f.P.copy()
        self.process.set_measured(*measured[k])
        self._update(online[k], applied.get(round(float(t[k]), 9)))
        hist.append(_Record(t[k], self.f.x.copy(), self.f.P.copy(), self.process.full.copy(), x_pred, P_pred, C))
        row_of_record.append(k)

    def _restore(self, rec: _Record) -> None:
        self.f.x = rec.x.copy()
        self.f.P = rec.P.copy()
        self.process.full = rec.full.copy()

    def _rollback_and_apply(self, hist, row_of_record, ts, zs, t, u, online, measured, applied, k_now):
        """An assay sampled at ts arrives: re-filter from ts with it, up to the rows already seen."""
        on_row = np.nonzero(np.abs(t - ts) < 1e-9)[0]
        if on_row.size:
            applied[round(float(ts), 9)] = zs
        else:
            self._offrow[round(float(ts), 9)] = zs
        # back to the last record strictly before ts, then forward again
        i = max([j for j, r in enumerate(hist) if r.t < ts - 1e-9], default=0)
        t_from = hist[i].t
        del hist[i + 1:]
        del row_of_record[i + 1:]
        self._restore(hist[-1])
        rows = [k for k in range(k_now) if t[k] > t_from + 1e-9]
        offs = [(tt, z) for tt, z in self._offrow.items() if t_from + 1e-9 < tt < t[k_now - 1] + 1e-9
                or (not rows and tt > t_from + 1e-9)]
        events = sorted([(float(t[k]), 0, k) for k in rows] + [(tt, 1, z) for tt, z in offs],
                        key=lambda e: (e[0], e[1]))
        for time_, kind, item in events:
            if kind == 0:
                self._advance(hist, row_of_record, item, t, u, online, measured, applied)
            else:
                self._assay_between_rows(hist, row_of_record, time_, item, t, u)

    def _assay_between_rows(self, hist, row_of_record, ts, zs, t, u):
        # predict to the sample time with the inputs of the interval it falls in, update with the assay
        k_in = min(int(np.searchsorted(t, ts)), len(t) - 1)
        C = self._predict(u[k_in], hist[-1].t, ts)
        x_pred, P_pred = self.f.x.copy(), self.f.P.copy()
        self._update(None, zs)
        hist.append(_Record(ts, self.f.x.copy(), self.f.P.copy(), self.process.full.copy(), x_pred, P_pred, C))
        row_of_record.append(-1)

    def _rts(self, hist, row_of_record, n):
        xs = [r.x for r in hist]
        Ps = [r.P for r in hist]
        x_s, P_s = xs[-1].copy(), Ps[-1].copy()
        sm = np.full((n, len(OUTPUTS)), np.nan)
        ss = np.full((n, len(OUTPUTS)), np.nan)
        for j in range(len(hist) - 1, -1, -1):
            if j < len(hist) - 1:
                nxt = hist[j + 1]
                # smooth as if the consider states' prior held no information (+ a huge
                # variance): their fast spikes otherwise give gains in the hundreds. The form
                # G = C (P^- + L)^-1 keeps P - G P^- G^T positive semi-definite.
                Pp = nxt.P_pred.copy()
                Pp[CONSIDER, CONSIDER] += 1e6
                G = np.linalg.solve(Pp, nxt.C.T).T
                G[CONSIDER, :] = 0.0          # and they keep their filtered value
                x_s = xs[j] + G @ (x_s - nxt.x_pred)
                P_s = Ps[j] + G @ (P_s - nxt.P_pred) @ G.T
                w, v = np.linalg.eigh(0.5 * (P_s + P_s.T))
                P_s = (v * np.maximum(w, 1e-12)) @ v.T
            if row_of_record[j] >= 0:
                sm[row_of_record[j]], ss[row_of_record[j]] = self._moments(x_s, P_s)
        return sm, ss


def naive_estimates(t: np.ndarray, assays: list[tuple[float, float, dict]], channel: str) -> np.ndarray:
    """The last assay of `channel` available at each row (NaN before the first)."""
    out = np.full(len(t), np.nan)
    for _ts, tr, zs in sorted(assays, key=lambda a: a[1]):
        if channel in zs and np.isfinite(zs[channel]):
            out[t >= tr - 1e-9] = zs[channel]
    return out
