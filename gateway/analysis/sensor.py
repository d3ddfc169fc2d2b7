"""What every analysis of a sensor shares: the fit result, the pieces, the ECU-clock timebase.

One analysis per wheel and sensor (``sincos.SinCosAnalysis``, ``tonewheel.EncoderAnalysis``) and one for the
vehicle (wheel speeds against the vehicle model, ``vehicle.py``), each built complete by its constructor.
Each offers

``channels``                 the residual channels it has (``signal``, ``timebase`` / ``wheels``)
``fit(effects, part)``       joint LS fit of the effects on ``train``, ``test`` or ``all`` pieces
``residual(effects, fit, channel)``
                             held-out residual with the effect parameters fixed and only nuisances
                             (motion, amplitude, clock offset) re-estimated on the held-out pieces
``metrics(effects, fit, ref_effects, ref_fit)``
                             error of what the gateway computes with the nominal model (``effects=[]``)
                             or with a calibration, against the zero-phase reference of the final model,
                             on held-out time
``gateway_speed(sel, calibrated, part)``
                             the gateway's own speed estimate on the bus clock (the two sensors compared)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .common import Piece, batch_ids, ls_covariance
from .effects import ClockRate, Effect

TRIM = 0.03   # s trimmed at both ends of every piece for metrics (spline ends, estimator warm-up)
MAX_LS = 20_000   # Sin-Cos samples per part used in the non-linear LS (every k-th sample of long logs)
MAX_METRIC_S = 120.0   # s of held-out time over which the error metrics run the gateway's estimators


def metric_pieces(pieces, rate):
    """The held-out pieces, each cut to its central part so that together they last at most MAX_METRIC_S."""
    total = sum(len(p.sel) for p in pieces) / rate
    if total <= MAX_METRIC_S:
        return pieces
    keep = MAX_METRIC_S / total
    out = []
    for p in pieces:
        n = max(10, int(len(p.sel) * keep))
        i0 = (len(p.sel) - n) // 2
        out.append(Piece(p.sel[i0:i0 + n], p.block, p.train))
    return out


def ls_stride(pieces) -> int:
    """Every k-th sample in the LS so that a part has at most MAX_LS."""
    n = sum(len(p.sel) for p in pieces)
    return max(1, -(-n // MAX_LS))


@dataclass
class FitResult:
    names: list[str]
    values: np.ndarray
    cov: np.ndarray
    nuisance: dict = field(default_factory=dict)

    @property
    def params(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values)}

    @property
    def sigma(self) -> dict[str, float]:
        d = np.sqrt(np.maximum(np.diag(self.cov), 0.0)) if len(self.names) else []
        return {n: float(s) for n, s in zip(self.names, d)}

    def of(self, effect: Effect, analysis) -> tuple[dict, dict]:
        names = effect.param_names(analysis)
        p, s = self.params, self.sigma
        return {k: p[k] for k in names if k in p}, {k: s[k] for k in names if k in s}

    def wald(self, effect: Effect, analysis) -> float:
        """Chi-square of the effect's parameters against their 'absent' values."""
        names = list(effect.param_names(analysis))
        idx = [self.names.index(n) for n in names if n in self.names]
        if not idx:
            return 0.0
        d = self.values[idx] - np.array([effect.defaults.get(self.names[i], 0.0) for i in idx])
        C = self.cov[np.ix_(idx, idx)]
        try:
            return float(d @ np.linalg.solve(C, d))
        except np.linalg.LinAlgError:
            return float(d @ np.linalg.pinv(C) @ d)


def clock_effect(effects, sensor):
    return next((e for e in effects if isinstance(e, ClockRate) and e.sensor == sensor), None)


class SensorAnalysis:
    channels: tuple[str, ...] = ("signal", "timebase")
    kind = ""
    #: measurement resolution per residual channel: the log's timestamps are 1 us
    floors = {"timebase": 1e-6}

    def fit(self, effects, part="train") -> FitResult:
        """Signal-channel effects jointly by LS, the clock effect on the timebase; one FitResult."""
        f = self.fit_signal(effects, part)
        clock = self.clock_fit(effects, part)
        if clock is None:
            return f
        n = len(f.names)
        cov = np.zeros((n + 1, n + 1))
        cov[:n, :n] = f.cov
        cov[n, n] = clock[1] ** 2
        return FitResult(f.names + ["clock_ppm"], np.append(f.values, clock[0]), cov, f.nuisance)

    def pieces(self, part: str) -> list[Piece]:
        if part == "all":
            return self._pieces
        return [p for p in self._pieces if p.train == (part == "train")]

    # -------------------------------------------------------- timebase (ECU clock vs bus clock)
    def _timebase(self, tb_x, tb_y, pieces):
        """The (ECU time, arrival) pairs of the record and their pieces; ``bus_time`` is the straight line
        through all of them."""
        self.tb_x, self.tb_y, self._tb = tb_x, tb_y, pieces
        self._bus_line = (np.polyfit(tb_x - tb_x[0], tb_y, 1), tb_x[0]) if len(tb_x) > 1 else \
            ((1.0, float(tb_y[0]) if len(tb_y) else 0.0), float(tb_x[0]) if len(tb_x) else 0.0)

    def bus_time(self, t_ecu):
        """ECU time -> bus time by the straight line through (ECU time, arrival) of the whole record."""
        (slope, off), x0 = self._bus_line
        return off + slope * (np.asarray(t_ecu, float) - x0)

    @property
    def bus_slope(self) -> float:
        """d(bus time) / d(ECU time) of ``bus_time``."""
        return float(self._bus_line[0][0])

    def gateway_speed(self, sel, calibrated: bool, part="test"):
        """(t_bus, |speed|) of the gateway's estimator for nominal or calibrated processing (``sel``'s
        effects and training fit) over the ``part`` pieces."""
        raise NotImplementedError

    def followed_motion(self) -> dict | None:
        """Where this sensor's reference followed the motion (``common.followed_motion``), or None."""
        return None

    def _tb_pieces(self, part):
        return [p for p in self._tb if part == "all" or p.train == (part == "train")]

    def fit_timebase(self, with_clock: bool, part: str):
        """Arrival = a_piece + ecu_time (1 + beta); beta = 1/(1+d) - 1 when the clock effect is active."""
        pcs = self._tb_pieces(part)
        if not with_clock:
            return 0.0, 0.0
        # beta from the within-piece regression (offsets per piece eliminated)
        num = den = 0.0
        res_parts, x_parts = [], []
        for p in pcs:
            x = self.tb_x[p.sel] - self.tb_x[p.sel].mean()
            y = self.tb_y[p.sel] - self.tb_x[p.sel]
            y = y - y.mean()
            num += float(x @ y)
            den += float(x @ x)
            res_parts.append(y)
            x_parts.append(x)
        if den <= 0:
            return 0.0, math.inf
        beta = num / den
        r = np.concatenate([y - beta * x for x, y in zip(x_parts, res_parts)])
        J = np.concatenate(x_parts)[:, None]
        cov = ls_covariance(J, r, batch_ids(len(r), 40))
        return beta, float(math.sqrt(cov[0, 0]))

    def timebase_residual(self, beta: float, part: str) -> np.ndarray:
        out = []
        for p in self._tb_pieces(part):
            y = self.tb_y[p.sel] - self.tb_x[p.sel] * (1.0 + beta)
            out.append(y - y.mean())
        r = np.concatenate(out) if out else np.zeros(0)
        # the log's timestamp resolution is a floor no model can go below (1 us candump)
        return r

    def clock_residual(self, effects, fit, part):
        """The held-out timebase residual with the fitted ECU clock rate undone (none without ``ClockRate``)."""
        beta = 0.0
        if clock_effect(effects, self.kind) is not None and fit is not None and "clock_ppm" in fit.params:
            beta = 1.0 / (1.0 + fit.params["clock_ppm"] * 1e-6) - 1.0
        return self.timebase_residual(beta, part)

    def clock_fit(self, effects, part):
        ce = clock_effect(effects, self.kind)
        if ce is None:
            return None
        beta, sb = self.fit_timebase(True, part)
        d = 1.0 / (1.0 + beta) - 1.0
        return d * 1e6, sb * 1e6 / (1.0 + beta) ** 2


# ==================================================================== Sin-Cos
def travel_direction(increments, threshold, min_windows=1) -> float:
    """+1 / -1 when the angle travelled in every 20-sample window that moves (|travel| > ``threshold``)
    goes the same way and at least ``min_windows`` do; 0 when the wheel reverses or hardly moves."""
    w = np.add.reduceat(increments, np.arange(0, len(increments), 20))
    moving = np.abs(w) > threshold
    sign = float(np.sign(np.sum(w[moving])))
    if sign == 0 or moving.sum() < min_windows or not np.all(np.sign(w[moving]) == sign):
        return 0.0
    return sign

