"""The sensor analyses: nominal model, joint LS fit of active effects, held-out residuals, error metrics.

One ``SensorAnalysis`` per wheel and sensor (Sin-Cos, tone wheel) and one for the
vehicle (wheel speeds against the vehicle model, ``vehicle.py``). Each offers

``channels``                 the residual channels it has (``signal``, ``timebase`` / ``wheels``)
``fit(effects, part)``       joint LS fit of the effects on ``train``, ``test`` or ``all`` pieces
``residual(effects, fit, channel)``
                             held-out residual with the effect parameters fixed and only nuisances
                             (motion, amplitude, clock offset) re-estimated on the held-out pieces
``metrics(effects, fit, ref_effects, ref_fit)``
                             error of what the gateway computes with the nominal model (``effects=[]``)
                             or with a calibration, against the zero-phase reference of the final model,
                             on held-out time
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ..calibration import EncoderCorrection, SinCosCorrection
from ..codec import SINCOS_RATE
from ..estimators import ESTIMATORS, DEFAULT_ENCODER, DEFAULT_SINCOS, sensor_of
from .common import (Piece, angle_knots, batch_ids, fit_spline, locked_orders, locked_teeth, ls_covariance,
                     lstsq, make_pieces, motion_reference, reference_knots, rms)
from .effects import ClockRate, Effect, SinCosEffect, ToneWheelEffect

TRIM = 0.03   # s trimmed at both ends of every piece for metrics (spline ends, estimator warm-up)
MAX_LS = 20_000   # Sin-Cos samples per part used in the non-linear LS (every k-th sample of long logs)
MAX_METRIC_S = 120.0   # s of held-out time over which the error metrics run the gateway's estimators
# tangential / radial residual RMS above which the angle residual is mostly wheel motion the one-period spline does
# not follow (ABS cycling): channel effects and noise distort the circle about equally in both directions
MOTION_RATIO = 1.5     # measured: 0.1-1.05 on smooth scenarios with or without effects, 1.6-48 on ABS stops
# knots of the smooth tone-wheel - Sin-Cos angle difference (offset, relative latency): three revolutions, so
# that it does not take the once-per-revolution eccentricity while the speed varies within a revolution
PARTNER_DIFF_PERIOD = 6 * np.pi
# the angle-locked errors a Sin-Cos reference must never take for motion: electrical orders 1-6 (offsets,
# gains, quadrature, a channel delay and the 3rd harmonic show at orders 1-4 of the angle)
SINCOS_LOCKED = locked_orders(6)
CONFIRM_MIN = 0.5      # radial mode with a tone wheel: share of its predicted angle change a correction must find
CONFIRM_Z = 3.0        # ... at this z; without one, only a share opposite at this z refuses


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


def _stride(pieces) -> int:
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


def _clock_effect(effects, sensor):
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
    def bus_time(self, t_ecu):
        """ECU time -> bus time by the straight line through (ECU time, arrival) of the whole record."""
        if "_bus_map" not in self.__dict__:
            x, y = self.tb_x, self.tb_y
            self._bus_map = (np.polyfit(x - x[0], y, 1), x[0])
        (slope, off), x0 = self._bus_map
        return off + slope * (np.asarray(t_ecu, float) - x0)

    @property
    def bus_slope(self) -> float:
        """d(bus time) / d(ECU time) of ``bus_time``."""
        self.bus_time(0.0)
        return float(self._bus_map[0][0])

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

    def clock_fit(self, effects, part):
        ce = _clock_effect(effects, self.kind)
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


class _PiecewiseAngle:
    """Angle splines on disjoint time spans: ``(t, nu)`` -> value, NaN outside; ``span(t)`` -> index or -1."""

    def __init__(self, parts, shift=0.0):
        self.parts = parts
        self.shift = float(shift)   # s: evaluated at t + shift (the Sin-Cos sensor lagging by ``shift``)

    def span(self, t):
        t = np.asarray(t, float) + self.shift
        out = np.full(len(t), -1)
        for i, (t0, t1, _) in enumerate(self.parts):
            out[(t >= t0) & (t <= t1)] = i
        return out

    def __call__(self, t, nu=0):
        t = np.asarray(t, float) + self.shift
        out = np.full(len(t), np.nan)
        for t0, t1, spl in self.parts:
            m = (t >= t0) & (t <= t1)
            if m.any():
                out[m] = spl(t[m] - t0, nu)
        return out


class _SumRef:
    """theta(t) + (d(t) - c): the tone wheel's reference built on the Sin-Cos motion (see EncoderAnalysis)."""

    def __init__(self, theta, d, c):
        self.theta, self.d, self.c = theta, d, c

    def __call__(self, t, nu=0):
        return self.theta(t, nu) + self.d(t, nu) - (self.c if nu == 0 else 0.0)


class SinCosAnalysis(SensorAnalysis):
    kind = "sincos"

    def __init__(self, stream, spec, edges):
        self.wheel = stream.wheel
        self.stream = stream
        self.periods = int(spec.periods)
        self.estimator = spec.primary if sensor_of(spec.primary) == "sincos" else DEFAULT_SINCOS
        self.t_ecu = stream.index / SINCOS_RATE
        t_bus = np.repeat(stream.frame_t, 2)          # block assignment by arrival time
        self.t_bus = t_bus
        self.s, self.c = stream.sin, stream.cos
        self.edges = edges
        self._pieces = make_pieces(t_bus, stream.segment, edges, min_len=200)
        # timebase: ECU time of sample 1 of each frame vs arrival
        self.tb_x = (stream.frame_index + 1) / SINCOS_RATE
        self.tb_y = stream.frame_t
        seg_f = stream.segment[::2]
        self._tb = make_pieces(stream.frame_t, seg_f, edges, min_len=20)
        self.amplitude0 = float(np.median(np.hypot(self.s, self.c))) if len(self.s) else 4.5

    # -------------------------------------------------------- model
    @staticmethod
    def keys(effects, analysis=None):
        names = ["amplitude"]
        for e in effects:
            if isinstance(e, SinCosEffect):
                names += list(e.param_names(analysis))
        return names

    @staticmethod
    def full(effects, values):
        d = {"offset_sin": 0.0, "offset_cos": 0.0, "gain_ratio": 1.0, "quadrature": 0.0, "channel_delay": 0.0}
        harm = []
        names = SinCosAnalysis.keys(effects)
        for n, v in zip(names, values):
            d[n] = float(v)
        for e in effects:
            if hasattr(e, "order"):
                harm.append((e.order, d[e.params[0]], d[e.params[1]]))
        d["harmonics"] = harm
        return d

    @staticmethod
    def forward(theta, omega, d, psi=0.0, basis=None):
        """Channel samples of the sensor model at true electrical angle ``theta + psi`` and speed ``omega``.
        ``basis`` = precomputed ``{m: exp(j m theta)}`` (the LS calls this many times with theta fixed)."""
        if basis is None:
            basis = {}
        e1 = basis.get(1)
        z = (np.exp(1j * theta) if e1 is None else e1) * (np.exp(1j * psi) if psi else 1.0)
        for m, hr, hi in d["harmonics"]:
            em = basis.get(m)
            em = np.exp(1j * m * theta) if em is None else em
            z = z + (hr + 1j * hi) * np.exp(1j * m * psi) * em
        q = d["quadrature"] + d["channel_delay"] * omega
        if np.ndim(q) or q:
            c = z.real * np.cos(q) - z.imag * np.sin(q)
        else:
            c = z.real
        s = z.imag
        g = math.sqrt(d["gain_ratio"])
        A = d["amplitude"]
        return A * g * s + d["offset_sin"], A / g * c + d["offset_cos"]

    def correction(self, effects, fit: FitResult | None, clock_ppm=0.0) -> SinCosCorrection:
        if fit is None:
            return SinCosCorrection(amplitude=self.amplitude0, clock_ppm=clock_ppm)
        d = self.full(effects, [fit.params.get(n, 0.0) for n in self.keys(effects, self)])
        return SinCosCorrection(d["offset_sin"], d["offset_cos"], d["gain_ratio"], d["quadrature"],
                                d["channel_delay"], d["amplitude"], d["harmonics"], clock_ppm)

    def _reference(self, p: Piece, corr: SinCosCorrection, stride: int = 1, follow: bool | None = None):
        """Motion reference of one piece after the correction: spline of the corrected electrical angle.

        ``stride`` > 1 fits the spline to every k-th sample (long logs in the selection loop); the
        correction and the unwrapping always see every sample. ``follow``: finer knots allowed
        (``reference``); by default unless the log is motion-limited."""
        follow = self._follows_motion() if follow is None else follow
        key = (int(p.sel[0]), len(p.sel), stride, corr.offset_sin, corr.offset_cos, corr.gain_ratio,
               corr.quadrature, corr.channel_delay, corr.amplitude, tuple(corr.harmonics), follow)
        cache = self.__dict__.setdefault("_ref_cache", {})
        if key in cache:
            return cache[key]
        s, c = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
        phi = np.unwrap(np.arctan2(s, c))
        t = self.t_ecu[p.sel]
        spl = self.reference(t[::stride], phi[::stride], follow) if stride > 1 else self.reference(t, phi, follow)
        if len(cache) > 64:
            cache.clear()
        cache[key] = (spl, t, s, c, phi)
        return cache[key]

    def _follows_motion(self) -> bool:
        """Finer knots where the wheel moves faster than one-period knots follow, except on a motion-limited
        log (ABS cycling), which is judged against the one-period reference and has its own handling (radius
        fit, teeth against the Sin-Cos motion, the two sensors' common residual)."""
        return not self.motion_limited

    def reference(self, t, phi, follow: bool | None = None):
        """The zero-phase motion reference of one piece's (corrected) electrical angle ``phi`` at ECU times
        ``t``: knots one period apart, or finer where the wheel moves faster (``reference_knots``)."""
        follow = self._follows_motion() if follow is None else follow
        spl, _ = motion_reference(t, phi, 2 * np.pi, locked=SINCOS_LOCKED,
                                  cache=self.__dict__.setdefault("_knots", {}), follow=follow)
        return spl

    def _spline_stride(self, k: int) -> int:
        """Sub-sampling allowed for the spline: keep >= 12 samples per electrical period at the top speed."""
        if k <= 1:
            return 1
        if "_top_speed" not in self.__dict__:
            d = np.diff(np.arctan2(self.s, self.c))
            d = (d + np.pi) % (2 * np.pi) - np.pi
            self._top_speed = float(np.nanpercentile(np.abs(d), 99)) * SINCOS_RATE
        w = self._top_speed
        per_period = 2 * np.pi / max(w, 1e-6) * SINCOS_RATE
        return int(max(1, min(k, per_period // 12)))

    # -------------------------------------------------------- motion-limited logs (ABS)
    @property
    def motion_limited(self) -> bool:
        """True when the nominal angle residual is mostly tangential: wheel motion the one-period spline
        cannot follow (ABS cycling), not a channel effect (those, and noise, move the samples off the circle
        as much as along it). Then effects are fitted on the radius alone (``_fit_radial``), which needs no
        motion reference, and each must be confirmed by the angle change it predicts (``confirms``)."""
        if "_motion_limited" not in self.__dict__:
            corr = self.correction([], None)
            pcs = self.pieces("train")
            ks = self._spline_stride(_stride(pcs))
            ang, rad = [], []
            for p in pcs:
                # the ratio is defined against the one-period reference
                spl, t, s, c, phi = self._reference(p, corr, ks, follow=False)
                a = phi - spl(t)
                ang.append(a - a.mean())
                r = np.hypot(s, c)
                rad.append(r - r.mean())
            tangential = self.amplitude0 * rms(np.concatenate(ang)) if ang else 0.0
            radial = rms(np.concatenate(rad)) if rad else 0.0
            self.motion_ratio = float(tangential / radial) if radial > 0 else 0.0
            self._motion_limited = bool(self.motion_ratio > MOTION_RATIO)
        return self._motion_limited

    def _corrected_radius(self, effects, values, part, stride):
        d = self.full(effects, values)
        corr = SinCosCorrection(d["offset_sin"], d["offset_cos"], d["gain_ratio"], d["quadrature"],
                                d["channel_delay"], d["amplitude"], d["harmonics"])
        out = []
        for p in self.pieces(part):
            s, c = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
            out.append(np.hypot(s, c)[::stride] - d["amplitude"])
        return np.concatenate(out) if out else np.zeros(0)

    def _fit_radial(self, sc_eff, part) -> FitResult:
        """LS of the effects on the radius of the corrected samples: the correction the gateway applies must
        put them on a circle. No motion reference is involved, so ABS cycling does not bias it."""
        names = self.keys(sc_eff, self)
        x0 = np.array([self.amplitude0] + [e.defaults.get(n, 0.0) for e in sc_eff for n in e.param_names(self)])
        k = _stride(self.pieces(part))
        scale = np.array([1.0] + [_scale(n) for n in names[1:]])
        res = least_squares(lambda v: self._corrected_radius(sc_eff, v, part, k), x0, x_scale=scale, method="lm")
        cov = ls_covariance(res.jac, res.fun, batch_ids(len(res.fun), 60))
        return FitResult(names, res.x, cov, {"rms": rms(res.fun), "phase": 0.0, "radial": True})

    #: the tone-wheel analysis of the same wheel (set by the caller): a motion reference that shares none of
    #: the Sin-Cos channel errors, used to confirm radius-only fits in motion-limited logs
    partner = None
    #: s, the Sin-Cos sensor's delay behind the partner (an ECU latency, ``pair.relative_delay``): the partner's
    #: angle is compared at t - partner_shift
    partner_shift = 0.0

    def _partner_edges(self):
        """The partner's edge instants on the bus clock and its nominal mechanical angle, signed like the
        Sin-Cos angle; None when there is no partner or the wheel reverses (a tone wheel cannot tell)."""
        if "_partner_cache" not in self.__dict__:
            out = None
            en = self.partner
            if en is not None and len(en.te) > 50 and len(self.s) > 50:
                d = np.diff(np.arctan2(self.s, self.c))
                d = (d + np.pi) % (2 * np.pi) - np.pi
                # 0.1 rad per 20 ms = 5 rad/s: above the noise, not locked
                sign = travel_direction(d, 0.1, min_windows=11)
                if sign:
                    t = en.bus_time(en.te)
                    o = np.argsort(t, kind="stable")
                    t, a = t[o], sign * en.ang_nom[o]
                    keep = np.concatenate(([True], np.diff(t) > 0))
                    out = (t[keep], a[keep])
            self._partner_cache = out
        return self._partner_cache

    def angle_on_bus(self, effects, fit, lag=0.0):
        """The corrected electrical angle / periods (mechanical, rad) as a smooth function of bus time, one
        least-squares spline per contiguous segment with knots every 5 ms (follows ABS cycling; a fit to the
        Sin-Cos data only, so it carries none of the tone wheel's errors) - the tone wheel's motion reference
        in a motion-limited log. Signed so that it increases; None when the wheel reverses or too short.
        ``lag``: the Sin-Cos speed's delay behind the tone wheel's (``pair.relative_delay``), undone."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        s, c = corr.apply_arrays(self.s, self.c, self.stream.segment)
        tb = self.bus_time(self.t_ecu)
        seg = self.stream.segment
        cuts = np.flatnonzero(np.diff(seg) != 0) + 1
        parts, sign = [], 0.0
        for lo, hi in zip(np.concatenate(([0], cuts)), np.concatenate((cuts, [len(seg)]))):
            if hi - lo < 50:
                continue
            phi = np.unwrap(np.arctan2(s[lo:hi], c[lo:hi])) / self.periods
            sg = travel_direction(np.diff(phi), 0.1 / self.periods)
            if sg == 0 or (sign and sg != sign):
                return None                      # reversing: a tone wheel cannot follow it
            sign = sg
            t = tb[lo:hi]
            knots = np.arange(0.005, t[-1] - t[0] - 0.0025, 0.005)
            parts.append((t[0], t[-1], fit_spline(t - t[0], sign * phi, knots)))
        return _PiecewiseAngle(parts, lag) if parts else None

    def _partner_spline(self):
        """Interpolating cubic of the tone wheel's angle over its edges (bus clock) and the edge times."""
        if "_partner_spl" not in self.__dict__:
            from scipy.interpolate import CubicSpline
            pe = self._partner_edges()
            self._partner_spl = None if pe is None else (CubicSpline(*pe), pe[0])
        return self._partner_spl

    def _speed_error_vs_partner(self, t_ecu, speed, partner):
        """Estimator speed (mechanical, at ECU instants) minus the tone wheel's, where its edges are dense."""
        spl, te = partner
        tb = self.bus_time(t_ecu) - self.partner_shift   # the instant it describes
        k = np.clip(np.searchsorted(te, tb), 1, len(te) - 1)
        ok = (tb > te[0]) & (tb < te[-1]) & (te[k] - te[k - 1] < 0.01)
        return np.asarray(speed)[ok] - spl(tb[ok], 1)

    def _angle_error_vs_partner(self, p, phi, t_ecu):
        """Sin-Cos angle (mechanical) minus the tone wheel's, smooth part removed: the Sin-Cos channel errors
        (plus the tone wheel's own tooth errors), without the wheel's motion. None where edges are sparse."""
        spl_e, te = self._partner_spline()
        tb = self.bus_time(t_ecu) - self.partner_shift
        k = np.clip(np.searchsorted(te, tb), 1, len(te) - 1)
        ok = (tb > te[0]) & (tb < te[-1]) & (te[k] - te[k - 1] < 0.01)   # cubic between edges: < 2 mrad in ABS
        if ok.sum() < 200:
            return None, ok
        th = spl_e(tb[ok])
        diff = phi[ok] / self.periods - th
        ts = tb[ok] - tb[ok][0]
        spl = fit_spline(ts, diff, angle_knots(ts, th, 2 * np.pi, 0.01, 0.25))
        return diff - spl(ts), ok

    def confirms(self, active, effect, fit, part="test"):
        """Radial mode only: the radius cannot tell some effects apart (a 3rd harmonic distorts it like
        unequal gains, with the opposite angle error), the angle can. The held-out angle error before the
        candidate is projected on the angle change its correction makes: a right correction finds its own
        pattern there (share ~1), a look-alike the opposite (~-1). With a tone wheel on the wheel the angle
        error is measured against it (the motion cancels): the share must then be >= CONFIRM_MIN at
        z >= CONFIRM_Z. Without, against the spline, which ABS cycling swamps: only a clearly opposite share
        refuses. Returns (ok, share, z)."""
        if not self.motion_limited:
            return True, math.nan, math.nan
        old = [e for e in active if isinstance(e, SinCosEffect)]
        prev = self.correction(old, fit if old else None)
        corr = self.correction(old + [effect], fit)
        ks = self._spline_stride(_stride(self.pieces(part)))
        partner = self._partner_edges() is not None
        num, den = [], []
        for p in self.pieces(part):
            spl, t, s0, c0, phi0 = self._reference(p, prev, ks)
            s1, c1 = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
            dphi = np.angle(np.exp(1j * (np.arctan2(s1, c1) - np.arctan2(s0, c0)))) / self.periods
            if partner:
                res, ok = self._angle_error_vs_partner(p, phi0, t)
                if res is None:
                    continue
                dphi = dphi[ok]
            else:
                res = (phi0 - spl(t)) / self.periods
            res, dphi = res - res.mean(), dphi - dphi.mean()
            nb = max(1, len(res) // 100)     # batches of 0.1 s: the projection's spread over them gives z
            for r, d in zip(np.array_split(res, nb), np.array_split(dphi, nb)):
                num.append(float(-(r @ d)))
                den.append(float(d @ d))
        num, den = np.array(num), np.array(den)
        if len(num) < 4 or den.sum() <= 0:
            return (not partner), math.nan, math.nan
        share = float(num.sum() / den.sum())
        per = num / np.maximum(den, 1e-300)
        w = den / den.sum()
        se = float(math.sqrt(np.sum(w ** 2 * (per - share) ** 2) * len(per) / max(len(per) - 1, 1)))
        z = share / se if se > 0 else math.inf
        if partner:
            return bool(share >= CONFIRM_MIN and z >= CONFIRM_Z), share, float(z)
        return bool(not (share < 0 and z <= -CONFIRM_Z)), share, float(z)

    # -------------------------------------------------------- fit
    def fit_signal(self, effects, part="train", iterations=None) -> FitResult:
        """Joint LS of the Sin-Cos effects' parameters on the channel samples, alternating with the motion
        reference (spline of the corrected angle). Nuisances: amplitude A and a constant phase between the
        spline and the electrical angle (a quadrature error shifts the mean measured angle).
        In a motion-limited log (``motion_limited``) the radius alone (``_fit_radial``)."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        if sc_eff and self.motion_limited:
            return self._fit_radial(sc_eff, part)
        names = self.keys(sc_eff, self)
        x0 = [self.amplitude0] + [e.defaults.get(n, 0.0) for e in sc_eff for n in e.param_names(self)]
        x = np.array(x0, float)
        pcs = self.pieces(part)
        fitres = FitResult(names, x, np.zeros((len(x), len(x))))
        psi = 0.0
        k = _stride(pcs)
        ks = self._spline_stride(k)
        if iterations is None:      # the phase nuisance makes the alternation converge fast; 3 for the final fit
            iterations = 3 if part == "all" else 2
        for it in range(iterations if sc_eff else 1):
            corr = self.correction(sc_eff, fitres)
            th, om, S, C = [], [], [], []
            for p in pcs:
                spl, t, _, _, _ = self._reference(p, corr, ks)
                t = t[::k]
                th.append(spl(t))
                om.append(spl(t, 1))
                S.append(self.s[p.sel][::k])
                C.append(self.c[p.sel][::k])
            th, om, S, C = (np.concatenate(a) for a in (th, om, S, C))
            basis = {1: np.exp(1j * th)}
            for e in sc_eff:
                if hasattr(e, "order"):
                    basis[e.order] = np.exp(1j * e.order * th)

            def resid(v):
                s_m, c_m = self.forward(th, om, self.full(sc_eff, v[:-1]), psi=v[-1], basis=basis)
                return np.concatenate([S - s_m, C - c_m])

            scale = np.array([1.0] + [_scale(n) for n in names[1:]] + [0.01])
            res = least_squares(resid, np.append(x, psi), x_scale=scale, method="lm")
            x, psi = res.x[:-1], float(res.x[-1])
            fitres = FitResult(names, x, np.zeros((len(x), len(x))))
        n = len(th)
        groups = np.concatenate([batch_ids(n, 60)] * 2)
        cov = ls_covariance(res.jac, res.fun, groups)[:-1, :-1]
        return FitResult(names, x, cov, {"rms": rms(res.fun), "phase": psi})

    # -------------------------------------------------------- held-out residual
    def residual(self, effects, fit, channel="signal", part="test"):
        if channel == "timebase":
            ce = _clock_effect(effects, self.kind)
            beta = 0.0
            if ce is not None and fit is not None and "clock_ppm" in fit.params:
                beta = 1.0 / (1.0 + fit.params["clock_ppm"] * 1e-6) - 1.0
            return self.timebase_residual(beta, part)
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        out = []
        if channel == "angle":
            # the corrected angle against its own zero-phase reference (what the speed is computed from)
            k = _stride(self.pieces(part))
            ks = self._spline_stride(k)
            for p in self.pieces(part):
                spl, t, _, _, phi = self._reference(p, corr, ks)
                a = (phi - spl(t))[::k]
                out.append(a - a.mean())
            return np.concatenate(out) if out else np.zeros(0)
        if channel == "radius" or (channel == "signal" and self.motion_limited):
            # distance from the circle: needs no motion reference at all (in a motion-limited log the signal
            # channel too: its tangential part is the wheel's motion, not the sensor's)
            k = _stride(self.pieces(part))
            for p in self.pieces(part):
                s, c = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
                r = np.hypot(s[::k], c[::k])
                out.append(r - r.mean())
            return np.concatenate(out) if out else np.zeros(0)
        base = self.full(sc_eff, [fit.params.get(n, 0.0) for n in self.keys(sc_eff, self)] if fit else
                         [self.amplitude0])
        k = _stride(self.pieces(part))
        ks = self._spline_stride(k)
        for p in self.pieces(part):
            spl, t, _, _, _ = self._reference(p, corr, ks)
            t = t[::k]
            th, om = spl(t), spl(t, 1)
            S, C = self.s[p.sel][::k], self.c[p.sel][::k]

            basis = {1: np.exp(1j * th)}
            for m, _, _ in base["harmonics"]:
                basis[m] = np.exp(1j * m * th)
            # nuisances re-fitted on the held-out piece: amplitude A and phase psi (linearised, two
            # Gauss-Newton steps); the effect parameters stay fixed
            unit = {**base, "amplitude": 1.0, "offset_sin": 0.0, "offset_cos": 0.0}
            S0, C0 = S - base["offset_sin"], C - base["offset_cos"]
            A, psi = base["amplitude"], 0.0
            for _ in range(2):
                s1, c1 = self.forward(th, om, unit, psi=psi, basis=basis)
                s2, c2 = self.forward(th, om, unit, psi=psi + 1e-4, basis=basis)
                J = np.column_stack([np.concatenate([s1, c1]), np.concatenate([s2 - s1, c2 - c1]) / 1e-4])
                y = np.concatenate([S0, C0])
                a, b = np.linalg.lstsq(J, y, rcond=None)[0]
                A, psi = float(a), psi + float(b / a)
            s1, c1 = self.forward(th, om, unit, psi=psi, basis=basis)
            out.append(np.concatenate([S0 - A * s1, C0 - A * c1]))
        return np.concatenate(out) if out else np.zeros(0)

    # -------------------------------------------------------- metrics (held-out)
    def metrics(self, effects, fit, ref_effects, ref_fit, part="test", series=False):
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        ref_sc = [e for e in ref_effects if isinstance(e, SinCosEffect)]
        clock = _clock_effect(effects, self.kind)
        ppm = fit.params.get("clock_ppm", 0.0) if (clock is not None and fit is not None) else 0.0
        ref_clock = ref_fit.params.get("clock_ppm", 0.0) if (ref_fit is not None and
                                                             _clock_effect(ref_effects, self.kind)) else 0.0
        corr = self.correction(sc_eff, fit if sc_eff else None, ppm)
        ref_corr = self.correction(ref_sc, ref_fit if ref_sc else None)
        # motion-limited log with a tone wheel: the speed error against it too (the spline misses the motion)
        partner = self._partner_spline() if self.motion_limited else None
        spd_tw = []
        rad, ang, spd, out = [], [], [], {"t": [], "angle": [], "angle_u": [], "radius_res": [], "angle_res": [],
                                          "speed_err": [], "speed": []}
        for p in metric_pieces(self.pieces(part), SINCOS_RATE):
            spl, t, _, _, _ = self._reference(p, ref_corr)
            s, c = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
            r = np.hypot(s, c)
            phi = np.unwrap(np.arctan2(s, c))
            th = spl(t)
            a_res = phi - th
            a_res -= np.mean(a_res)
            b = self.speed_batch(p, corr, t, s, c)
            ok = np.isfinite(b["speed"]) & (b["t"] > t[0] + TRIM) & (b["t"] < t[-1] - TRIM)
            ref_speed = spl(b["t"][ok], 1) / self.periods * (1.0 + ref_clock * 1e-6)
            err = b["speed"][ok] * (1.0 + ppm * 1e-6) - ref_speed
            keep = (t > t[0] + TRIM) & (t < t[-1] - TRIM)
            rad.append(r[keep] - np.mean(r[keep]))
            ang.append(a_res[keep])
            spd.append(err)
            if partner is not None:
                spd_tw.append(self._speed_error_vs_partner(b["t"][ok], b["speed"][ok] * (1.0 + ppm * 1e-6),
                                                           partner))
            if series:
                out["t"].append(self.t_bus[p.sel][keep])
                out["angle"].append(np.mod(th[keep], 2 * np.pi))
                out["angle_u"].append(th[keep])
                out["radius_res"].append(rad[-1])
                out["angle_res"].append(ang[-1])
                out["speed_err"].append(err)
                out["speed"].append(ref_speed)
        m = {"speed_rms": rms(np.concatenate(spd)) if spd else math.nan,
             "radius_rms": rms(np.concatenate(rad)) if rad else math.nan,
             "angle_rms": rms(np.concatenate(ang)) if ang else math.nan}
        if partner is not None:
            e = np.concatenate(spd_tw) if spd_tw else np.zeros(0)
            m["speed_rms_vs_tonewheel"] = rms(e) if len(e) else math.nan
        if series:
            return m, {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in out.items()}
        return m

    def reference_speed(self, effects, fit):
        """Zero-phase reference speed (rad/s, on the bus clock) over the whole record, with the effects undone."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and _clock_effect(effects, self.kind)) else 0.0
        ts, vs = [], []
        for p in self.pieces("all"):
            spl, t, _, _, _ = self._reference(p, corr)
            tt = t[::10]
            ts.append(self.bus_time(tt))
            vs.append(np.abs(spl(tt, 1)) / self.periods * (1 + ppm * 1e-6))
        if not ts:
            return np.zeros(0), np.zeros(0)
        t, v = np.concatenate(ts), np.concatenate(vs)
        o = np.argsort(t)
        return t[o], v[o]

    def speed_batch(self, p, corr, t, s, c):
        """The gateway's estimator over a piece (cached: the same correction is evaluated several times)."""
        key = (int(p.sel[0]), len(p.sel), corr.offset_sin, corr.offset_cos, corr.gain_ratio, corr.quadrature,
               corr.channel_delay, corr.amplitude, tuple(corr.harmonics))
        cache = self.__dict__.setdefault("_est_cache", {})
        if key not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[key] = ESTIMATORS[self.estimator].batch(t, s, c, sample_rate=SINCOS_RATE, periods=self.periods)
        return cache[key]

    def structure_inputs(self, effects, fit, part="test"):
        """Residual series for the structure search: radius and angle residual against the electrical angle,
        with speed, acceleration and time per sample."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        rows = {"angle": [], "t": [], "t_ecu": [], "speed": [], "accel": [], "res_radius": [], "res_angle": [],
                "index": []}
        for p in self.pieces(part):
            spl, t, s, c, phi = self._reference(p, corr)
            keep = (t > t[0] + TRIM) & (t < t[-1] - TRIM)
            th = spl(t)
            rows["index"].append(p.sel[keep])        # sample indices (the mechanical angle is a stream property)
            rows["t_ecu"].append(t[keep])
            ar = phi - th
            r = np.hypot(s, c)
            rows["angle"].append(th[keep])
            rows["t"].append(self.t_bus[p.sel][keep])
            rows["speed"].append(spl(t, 1)[keep] / self.periods)
            rows["accel"].append(spl(t, 2)[keep] / self.periods)
            rows["res_radius"].append((r - np.mean(r))[keep])
            rows["res_angle"].append((ar - np.mean(ar))[keep])
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in rows.items()}


def _scale(name):
    if name.startswith("offset"):
        return 0.01
    if name == "channel_delay":
        return 1e-5
    return 0.01


# ==================================================================== tone wheel
class EncoderAnalysis(SensorAnalysis):
    kind = "encoder"

    def __init__(self, stream, spec, edges):
        self.wheel = stream.wheel
        self.stream = stream
        self.ppr = int(spec.ppr)
        self.estimator = spec.primary if sensor_of(spec.primary) == "encoder" else DEFAULT_ENCODER
        n = len(stream.t)
        new = np.zeros(n, bool)
        new[1:] = (np.diff(stream.edge_count) > 0) & (np.diff(stream.last_edge_time) > 0)
        self.edge_sel = np.flatnonzero(new)
        self.k = stream.edge_count[self.edge_sel]
        self.te = stream.last_edge_time[self.edge_sel]
        self.tooth = np.mod(self.k, self.ppr)
        self.ang_nom = self.k * (2 * np.pi / self.ppr)
        self.t_bus = stream.t[self.edge_sel]
        seg = np.concatenate(([0], np.cumsum(np.diff(stream.frame_time) > 0.05)))  # long silences split
        self.edges = edges
        self._pieces = make_pieces(self.t_bus, seg[self.edge_sel], edges, min_len=30)
        self.tb_x = stream.frame_time
        self.tb_y = stream.t
        self._tb = make_pieces(stream.t, seg, edges, min_len=20)

    def keys(self, effects):
        return [n for e in effects if isinstance(e, ToneWheelEffect) for n in e.param_names(self)]

    def basis(self, effects, tooth):
        cols = [e.basis(tooth, self.ppr) for e in effects if isinstance(e, ToneWheelEffect)]
        return np.column_stack(cols) if cols else np.zeros((len(tooth), 0))

    def error_of(self, effects, fit, tooth):
        tw = [e for e in effects if isinstance(e, ToneWheelEffect)]
        if not tw or fit is None:
            return np.zeros(len(tooth))
        B = self.basis(tw, tooth)
        return B @ np.array([fit.params[n] for n in self.keys(tw)])

    #: motion reference from the Sin-Cos sensor of the same wheel (``SinCosAnalysis.angle_on_bus`` of its
    #: calibrated signal), set by the caller for a motion-limited log: the tone-wheel errors are then measured
    #: against it instead of against a one-revolution spline that ABS cycling swamps
    partner_angle = None
    #: finer reference knots where the wheel moves faster than one-revolution knots follow; off (set by the
    #: caller) on a wheel whose Sin-Cos log is motion-limited, which has its own handling
    follow_motion = True

    def _partner_on(self, p):
        """(theta(t_ecu, nu) of the Sin-Cos reference, None) for a piece wholly inside one Sin-Cos span."""
        pa = self.partner_angle
        if pa is None:
            return None
        key = (int(p.sel[0]), len(p.sel))
        cache = self.__dict__.setdefault("_partner_ref", {})
        if key not in cache:
            tb, slope = self.bus_time(self.te[p.sel]), self.bus_slope
            spans = pa.span(tb)
            cache[key] = None
            if spans[0] >= 0 and np.all(spans == spans[0]):
                def theta(t, nu=0, pa=pa, slope=slope):
                    v = pa(self.bus_time(t), nu)
                    return v * slope ** nu       # d/dt_ecu = d/dt_bus * dt_bus/dt_ecu
                cache[key] = theta
        return cache[key]

    def _ref(self, p, y, standalone=False):
        t = self.te[p.sel]
        theta = None if standalone else self._partner_on(p)
        if theta is not None:
            # reference = the Sin-Cos motion + a smooth (one-revolution knots) difference: the angle offset and
            # latency between the two sensors, never the tooth pattern
            th = theta(t)
            d_spl, _ = motion_reference(t, y - th + y[0], PARTNER_DIFF_PERIOD, min_dt=0.05, max_dt=0.5)
            return _SumRef(theta, d_spl, y[0]), t
        spl, _ = motion_reference(t, y, 2 * np.pi, min_dt=0.02, locked=locked_teeth(self.ppr),
                                  cache=self.__dict__.setdefault("_knots", {}), follow=self.follow_motion)
        return spl, t

    def fit_signal(self, effects, part="train") -> FitResult:
        """Exact joint LS of motion spline and per-tooth error: the tooth basis and the nominal angles are
        projected onto the orthogonal complement of the spline space of each piece (one spline fit with
        all columns as right-hand sides), then the tooth coefficients are an ordinary LS."""
        tw = [e for e in effects if isinstance(e, ToneWheelEffect)]
        names = self.keys(tw)
        pcs = self.pieces(part)
        ry, rB = [], []
        for p in pcs:
            t = self.te[p.sel]
            y = self.ang_nom[p.sel]
            B = self.basis(tw, self.tooth[p.sel])
            theta = self._partner_on(p)
            if theta is not None:        # motion from the Sin-Cos sensor: the spline takes only the difference
                knots = angle_knots(t - t[0], y, PARTNER_DIFF_PERIOD, 0.05, 0.5)
                y = y - theta(t)
            else:
                knots = reference_knots(t, y, 2 * np.pi, 0.02, locked_teeth(self.ppr),
                                        self.__dict__.setdefault("_knots", {}), self.follow_motion)
            Y = np.column_stack([y, B])
            spl = fit_spline(t - t[0], Y, knots)
            R = Y - spl(t - t[0])
            ry.append(R[:, 0])
            rB.append(R[:, 1:])
        ry, rB = np.concatenate(ry), np.vstack(rB)
        if not names:
            return FitResult([], np.zeros(0), np.zeros((0, 0)), {"rms": rms(ry)})
        # model: ang_nom + B c = motion  ->  (I - P) ang_nom = -(I - P) B c + noise
        coef = lstsq(-rB, ry)
        r = ry + rB @ coef
        cov = ls_covariance(-rB, r, batch_ids(len(r), 60))
        return FitResult(names, coef, cov, {"rms": rms(r)})

    def residual(self, effects, fit, channel="signal", part="test"):
        if channel == "timebase":
            ce = _clock_effect(effects, self.kind)
            beta = 0.0
            if ce is not None and fit is not None and "clock_ppm" in fit.params:
                beta = 1.0 / (1.0 + fit.params["clock_ppm"] * 1e-6) - 1.0
            return self.timebase_residual(beta, part)
        out = []
        for p in self.pieces(part):
            y = self.ang_nom[p.sel] + self.error_of(effects, fit, self.tooth[p.sel])
            spl, t = self._ref(p, y)
            out.append(y - spl(t))
        return np.concatenate(out) if out else np.zeros(0)

    def correction(self, effects, fit, clock_ppm=0.0) -> EncoderCorrection:
        tw = [e for e in effects if isinstance(e, ToneWheelEffect)]
        table = None
        if tw and fit is not None:
            table = list(self.error_of(tw, fit, np.arange(self.ppr)))
        return EncoderCorrection(self.ppr, table, clock_ppm)

    def reference_speed(self, effects, fit):
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and _clock_effect(effects, self.kind)) else 0.0
        ts, vs = [], []
        for p in self.pieces("all"):
            yv = self.ang_nom[p.sel] + self.error_of(effects, fit, self.tooth[p.sel])
            spl, t = self._ref(p, yv)
            tt = np.linspace(t[0], t[-1], max(2, int((t[-1] - t[0]) * 200)))
            ts.append(self.bus_time(tt))
            vs.append(np.abs(spl(tt, 1)) * (1 + ppm * 1e-6))
        if not ts:
            return np.zeros(0), np.zeros(0)
        t, v = np.concatenate(ts), np.concatenate(vs)
        o = np.argsort(t)
        return t[o], v[o]

    def corrected_batch(self, corr: EncoderCorrection, sel=None):
        """The estimator's batch output on corrected edge times (omega = the previous raw estimate, causal)."""
        st = self.stream
        sel = np.arange(len(st.t)) if sel is None else sel
        est = ESTIMATORS[self.estimator]
        count, le, ft = st.edge_count[sel], st.last_edge_time[sel], st.frame_time[sel]
        raw = est.batch(count, le, ft, ppr=self.ppr)
        if corr.identity:
            return raw
        omega = np.concatenate(([np.nan], raw["speed"][:-1]))
        le2, ft2 = corr.correct_times(count, le, ft, omega)
        le2 = np.minimum(le2, ft2)
        return est.batch(count, le2, ft2, ppr=self.ppr)

    def metrics(self, effects, fit, ref_effects, ref_fit, part="test", series=False):
        clock = _clock_effect(effects, self.kind)
        ppm = fit.params.get("clock_ppm", 0.0) if (clock is not None and fit is not None) else 0.0
        ref_clock = ref_fit.params.get("clock_ppm", 0.0) if (ref_fit is not None and
                                                             _clock_effect(ref_effects, self.kind)) else 0.0
        corr = self.correction(effects, fit, ppm)
        ang, spd = [], []
        out = {"t": [], "angle": [], "angle_u": [], "angle_res": [], "speed_err": [], "speed": []}
        st = self.stream
        for p in self.pieces(part):
            y_ref = self.ang_nom[p.sel] + self.error_of(ref_effects, ref_fit, self.tooth[p.sel])
            spl, t = self._ref(p, y_ref)
            y = self.ang_nom[p.sel] + self.error_of(effects, fit, self.tooth[p.sel])
            keep = (t > t[0] + TRIM) & (t < t[-1] - TRIM)
            a_res = (y - spl(t))[keep]
            ang.append(a_res - a_res.mean() if len(a_res) else a_res)
            # frames of this piece: between its first and last edge frame
            f0, f1 = self.edge_sel[p.sel[0]], self.edge_sel[p.sel[-1]]
            sel = np.arange(f0, f1 + 1)
            b = self.corrected_batch(corr, sel)
            ok = np.isfinite(b["speed"]) & ~b["stale"]
            ok[: 3] = False
            tt = b["t"] * (1.0 + ppm * 1e-6) if ppm else b["t"]   # back to the raw ECU time of the spline
            ok &= (tt > t[0] + 2 * TRIM) & (tt < t[-1] - TRIM)
            ref_speed = np.abs(spl(tt[ok], 1)) * (1.0 + ref_clock * 1e-6)
            err = b["speed"][ok] - ref_speed
            spd.append(err)
            if series:
                out["t"].append(self.t_bus[p.sel][keep])
                out["angle"].append(np.mod(spl(t[keep]), 2 * np.pi))
                out["angle_u"].append(spl(t[keep]))
                out["angle_res"].append(ang[-1])
                out.setdefault("speed_t", []).append(st.t[sel][ok])
                out["speed_err"].append(err)
                out["speed"].append(ref_speed)
        m = {"speed_rms": rms(np.concatenate(spd)) if spd else math.nan,
             "angle_rms": rms(np.concatenate(ang)) if ang else math.nan}
        if series:
            return m, {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in out.items()}
        return m

    def structure_inputs(self, effects, fit, part="test", standalone=False):
        """``standalone``: against the tone wheel's own one-revolution reference even where the Sin-Cos
        motion is its reference (the comparison of the two sensors' residuals needs each on its own)."""
        rows = {"angle": [], "t": [], "speed": [], "accel": [], "res_angle": []}
        for p in self.pieces(part):
            y = self.ang_nom[p.sel] + self.error_of(effects, fit, self.tooth[p.sel])
            spl, t = self._ref(p, y, standalone)
            keep = (t > t[0] + TRIM) & (t < t[-1] - TRIM)
            rows["angle"].append(spl(t)[keep])
            rows["t"].append(self.t_bus[p.sel][keep])
            rows["speed"].append(spl(t, 1)[keep])
            rows["accel"].append(spl(t, 2)[keep])
            r = (y - spl(t))[keep]
            rows["res_angle"].append(r - r.mean() if len(r) else r)
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in rows.items()}
