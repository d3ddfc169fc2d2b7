"""Between-wheel analysis: the wheels' speed signals against the vehicle model.

Nominal model (the one the gateway's slip and lock logic assume): every wheel
moves at the vehicle's speed, ``v_w = V``, V being the reference speed
(``VEHICLE_REF`` or a mapped signal) or, without one, the mean of the wheels.
The residual ``v_w - V`` is explained by a linear model whose columns come from
the effects of the catalogue (``effects.VehicleEffect``): rolling radius per
wheel, cornering with a fitted track width per axle, longitudinal slip per axle
against acceleration, a signal delay, tyre growth with speed. Fitted by linear
least squares on train blocks, judged on held-out blocks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from .common import ls_covariance, lstsq, make_pieces, rms
from .effects import VehicleEffect
from .model import FitResult

AXLE = {"FL": "front", "FR": "front", "RL": "rear", "RR": "rear"}
SIDE = {"FL": -1.0, "RL": -1.0, "FR": 1.0, "RR": 1.0}


@dataclass
class VehicleData:
    t: np.ndarray                         # common grid, s
    speed: dict[str, np.ndarray]          # wheel -> m/s on the grid (NaN = none)
    radius: dict[str, float]              # m, to express errors in rad/s
    ref: np.ndarray | None = None         # reference vehicle speed, m/s
    yaw: np.ndarray | None = None         # rad/s
    ax: np.ndarray | None = None          # m/s^2 (None: derived from the reference)
    source: str = ""
    ref_name: str = "VEHICLE_REF"
    min_speed: float = 2.0                # m/s: below, wheel-speed signals (and slip) are not meaningful
    direction: np.ndarray | None = None   # +1 forward, -1 reversing (wheel speeds are magnitudes)


def _derivative(t, v):
    if len(t) < 9:
        return np.gradient(v, t)
    dt = float(np.median(np.diff(t)))
    win = max(5, int(round(0.5 / dt)) | 1)
    win = min(win, (len(v) - 1) | 1 if len(v) % 2 == 0 else len(v))
    if win < 5:
        return np.gradient(v, t)
    return savgol_filter(v, win, 2, deriv=1, delta=dt, mode="interp")


class VehicleAnalysis:
    kind = "wheel_speed"
    channels = ("wheels",)
    floors = {"wheels": 0.0}

    def __init__(self, data: VehicleData, edges, against_reference: bool = False):
        """``against_reference``: V = the reference speed; otherwise V = the mean of the wheels at each
        instant, so that the residual is purely *between* the wheels."""
        self.data = data
        self.wheels = [w for w in ("FL", "FR", "RL", "RR") if w in data.speed]
        t = data.t
        W = np.column_stack([data.speed[w] for w in self.wheels])
        self.has_reference = bool(against_reference and data.ref is not None)
        self.kind = "wheel_speed_vs_ref" if self.has_reference else "wheel_speed"
        self.ref_name = data.ref_name if self.has_reference else "the mean of the wheels"
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)     # instants where no wheel has a value
            mean_w = np.nanmean(W, axis=1) if W.shape[1] else np.full(len(t), np.nan)
        V = data.ref if self.has_reference else mean_w
        V = np.asarray(V, float)
        good_v = np.isfinite(V)
        Vf = np.interp(t, t[good_v], V[good_v]) if good_v.any() else np.zeros_like(t)
        dV = _derivative(t, Vf)
        ax = data.ax if data.ax is not None else dV
        vmin = data.ref if data.ref is not None else V      # moving time: by the reference when there is one
        valid = np.isfinite(V) & (np.nan_to_num(vmin) > data.min_speed) & np.all(np.isfinite(W), axis=1)
        if data.yaw is not None:
            valid &= np.isfinite(data.yaw)
        if data.ax is not None:
            valid &= np.isfinite(data.ax)
        self.time_idx = np.flatnonzero(valid)
        nt = len(self.time_idx)
        nw = len(self.wheels)
        rows_t = np.tile(self.time_idx, nw)
        self.row_wheel = np.repeat(np.arange(nw), nt)
        self.t = t[rows_t]
        self.V = Vf[rows_t]
        self.dV = dV[rows_t]
        self.ax = np.asarray(ax, float)[rows_t]
        self.yaw = None if data.yaw is None else np.asarray(data.yaw, float)[rows_t]
        direction = np.ones(len(t)) if data.direction is None else np.asarray(data.direction, float)
        self.direction = direction[rows_t]
        self.y = W[self.time_idx].T.reshape(-1) - self.V
        self.side_sign = np.array([SIDE[w] for w in self.wheels])[self.row_wheel]
        self.axles = [a for a in ("front", "rear") if any(AXLE[w] == a for w in self.wheels)]
        self.row_axle = np.array([self.axles.index(AXLE[w]) for w in self.wheels])[self.row_wheel]
        # pieces over time (shared by all wheels); each piece lists the rows of all wheels at those times
        tp = make_pieces(t[self.time_idx], None, edges, min_len=10)
        self._pieces = []
        for p in tp:
            rows = np.concatenate([p.sel + j * nt for j in range(nw)])
            p.sel = np.sort(rows)
            self._pieces.append(p)

    # -------------------------------------------------------- the context effects build columns from
    def has_side(self, s):
        return any((SIDE[w] < 0) == (s == "L") for w in self.wheels)

    def per_wheel(self, x):
        return np.column_stack([np.where(self.row_wheel == j, x, 0.0) for j in range(len(self.wheels))])

    def per_axle(self, x):
        return np.column_stack([np.where(self.row_axle == j, x, 0.0) for j in range(len(self.axles))])

    def pieces(self, part):
        if part == "all":
            return self._pieces
        return [p for p in self._pieces if p.train == (part == "train")]

    def rows(self, part):
        ps = self.pieces(part)
        return np.concatenate([p.sel for p in ps]) if ps else np.zeros(0, int)

    def design(self, effects):
        cols, names = [], []
        for e in effects:
            if isinstance(e, VehicleEffect):
                X = e.columns(self)
                cols.append(X)
                names += list(e.param_names(self))
        return (np.column_stack(cols) if cols else np.zeros((len(self.y), 0))), names

    def fit(self, effects, part="train") -> FitResult:
        X, names = self.design(effects)
        r = self.rows(part)
        if not names:
            return FitResult([], np.zeros(0), np.zeros((0, 0)), {"rms": rms(self.y[r])})
        coef = lstsq(X[r], self.y[r])
        res = self.y[r] - X[r] @ coef
        # groups: 1 s of time (all wheels together) - residuals are correlated in time and across wheels
        groups = np.floor((self.t[r] - self.t.min()) / 1.0).astype(int)
        cov = ls_covariance(X[r], res, groups)
        return FitResult(names, coef, cov, {"rms": rms(res)})

    def residual(self, effects, fit, channel="wheels", part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        return res

    def metrics_by_wheel(self, effects, fit, part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        out = {}
        for j, w in enumerate(self.wheels):
            m = self.row_wheel[r] == j
            e = res[m]
            rad = self.data.radius.get(w, 0.3)
            out[w] = {"speed_rms": rms(e) / rad, "speed_rms_mps": rms(e), "bias_mps": float(np.mean(e)) if len(e)
                      else math.nan}
        # between wheels: each wheel minus the mean of the wheels at the same instant
        if len(self.wheels) > 1:
            nt = len(self.time_idx)
            full = np.full(len(self.y), np.nan)
            full[r] = res
            M = full.reshape(len(self.wheels), nt)
            with np.errstate(all="ignore"):
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    dev = M - np.nanmean(M, axis=0)
            for j, w in enumerate(self.wheels):
                out[w]["between_wheels_rms_mps"] = rms(dev[j])
        return out

    def series(self, effects, fit, part="test"):
        X, names = self.design(effects)
        r = self.rows(part)
        res = self.y[r].copy()
        if names and fit is not None:
            res -= X[r] @ np.array([fit.params[n] for n in names])
        return {"t": self.t[r], "wheel": self.row_wheel[r], "res": res, "V": self.V[r], "ax": self.ax[r],
                "dV": self.dV[r], "yaw": None if self.yaw is None else self.yaw[r]}
