"""The Sin-Cos sensor's analysis: the channel model, its joint LS fit against a zero-phase motion reference,
held-out residuals and the gateway estimator's error before and after a calibration.

The sensor model is that of ``../shared/papers/sincos-savitzky-golay-wheel-speed.md`` (offsets, unequal
gains, quadrature, a channel delay, harmonics of the electrical angle); in a motion-limited log (ABS
cycling) the effects are fitted on the radius alone and confirmed by the angle change they predict.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from ..calibration import SinCosCorrection
from ..codec import SINCOS_RATE
from ..estimators import ESTIMATORS, DEFAULT_SINCOS, sensor_of
from .common import Piece, angle_knots, batch_ids, fit_spline, locked_orders, ls_covariance, make_pieces, \
    motion_reference, rms
from .common import followed_motion as _followed
from .effects import SinCosEffect
from .pair import NOMINAL, sensor_lag
from .sensor import TRIM, FitResult, SensorAnalysis, clock_effect, ls_stride, metric_pieces, travel_direction

# tangential / radial residual RMS above which the angle residual is mostly wheel motion the one-period spline does
# not follow (ABS cycling): channel effects and noise distort the circle about equally in both directions
MOTION_RATIO = 1.5     # measured: 0.1-1.05 on smooth scenarios with or without effects, 1.6-48 on ABS stops
# the angle-locked errors a Sin-Cos reference must never take for motion: electrical orders 1-6 (offsets,
# gains, quadrature, a channel delay and the 3rd harmonic show at orders 1-4 of the angle)
SINCOS_LOCKED = locked_orders(6)
CONFIRM_MIN = 0.5      # radial mode with a tone wheel: share of its predicted angle change a correction must find
CONFIRM_Z = 3.0        # ... at this z; without one, only a share opposite at this z refuses
#: the series ``structure_inputs`` gives the structure search
STRUCTURE_KEYS = ("angle", "t", "t_ecu", "speed", "accel", "res_radius", "res_angle", "index")


class PiecewiseAngle:
    """Angle splines on disjoint time spans: ``(t, nu)`` -> value, NaN outside; ``span(t)`` -> index or -1.
    ``shift`` s: evaluated at t + shift (the Sin-Cos sensor lagging by ``shift``)."""

    def __init__(self, parts, shift=0.0):
        self.parts = parts
        self.shift = float(shift)

    def shifted(self, shift: float) -> "PiecewiseAngle":
        return PiecewiseAngle(self.parts, shift)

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


class SinCosAnalysis(SensorAnalysis):
    """``tonewheel``: the tone-wheel analysis of the same wheel, or None. Its edges are a motion reference that
    shares none of the Sin-Cos channel errors: in a motion-limited log it confirms radius-only fits and
    measures the speed error, compared at t - ``tonewheel_shift`` (the Sin-Cos sensor's ECU latency behind it,
    found from the two nominal speeds, ``pair.sensor_lag``)."""
    kind = "sincos"

    def __init__(self, stream, spec, edges, tonewheel=None):
        self.wheel = stream.wheel
        self.stream = stream
        self.periods = int(spec.periods)
        self.estimator = spec.primary if sensor_of(spec.primary) == "sincos" else DEFAULT_SINCOS
        self.t_ecu = stream.index / SINCOS_RATE
        self.t_bus = np.repeat(stream.frame_t, 2)          # block assignment by arrival time
        self.s, self.c = stream.sin, stream.cos
        self.edges = edges
        self._pieces = make_pieces(self.t_bus, stream.segment, edges, min_len=200)
        # timebase: ECU time of sample 1 of each frame vs arrival
        self._timebase((stream.frame_index + 1) / SINCOS_RATE, stream.frame_t,
                       make_pieces(stream.frame_t, stream.segment[::2], edges, min_len=20))
        self.amplitude0 = float(np.median(np.hypot(self.s, self.c))) if len(self.s) else 4.5
        d = np.diff(np.arctan2(self.s, self.c))
        d = (d + np.pi) % (2 * np.pi) - np.pi
        #: electrical rad/s the wheel reaches (99th percentile of the sample-to-sample angle step)
        self.top_speed = float(np.nanpercentile(np.abs(d), 99)) * SINCOS_RATE if len(d) else 0.0
        # memo of the two costly steps, keyed by the piece and the correction: every model compared on a
        # piece is measured against the reference it gives (and the knots it chose, kept per piece)
        self._references, self._estimates, self._knots, self._corrected = {}, {}, {}, {}
        self.motion_ratio = self._motion_ratio()
        self.motion_limited = bool(self.motion_ratio > MOTION_RATIO)
        self.tonewheel = tonewheel
        self._tw_edges = self._tonewheel_edges(tonewheel, d)
        self._tw_spline = None if self._tw_edges is None else (CubicSpline(*self._tw_edges), self._tw_edges[0])
        self.tonewheel_shift = (sensor_lag(self, NOMINAL, tonewheel, calibrated_tonewheel=False)
                                if tonewheel is not None and self.motion_limited else 0.0)

    @property
    def has_tonewheel(self) -> bool:
        """A tone wheel on this wheel whose edges can be compared (not reversing)."""
        return self._tw_edges is not None

    def followed_motion(self):
        return _followed(self._knots, self.periods)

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

    def corrected(self, p: Piece, corr: SinCosCorrection):
        """The piece's samples after the correction (``apply_arrays``), memoised: the metrics, the estimator's
        speeds, the radius residual, the drift and the revolution fits ask for the same (piece, correction)
        again and again (callers must not write into them)."""
        key = (int(p.sel[0]), len(p.sel), int(p.sel[-1]), corr.offset_sin, corr.offset_cos, corr.gain_ratio,
               corr.quadrature, corr.channel_delay, corr.amplitude, tuple(corr.harmonics), corr.sample_dt,
               corr.rate_sin, corr.rate_cos, corr.t_ref, corr.revolution_cos, corr.revolution_sin,
               corr.revolution_periods)
        cache = self._corrected
        got = cache.pop(key, None)
        if got is None:
            got = corr.apply_arrays(self.s[p.sel], self.c[p.sel], self.stream.segment[p.sel])
            if len(cache) >= 8:
                cache.pop(next(iter(cache)))     # the least recently used
        cache[key] = got
        return got

    def _reference(self, p: Piece, corr: SinCosCorrection, stride: int = 1, follow: bool | None = None):
        """Motion reference of one piece after the correction: spline of the corrected electrical angle.

        ``stride`` > 1 fits the spline to every k-th sample (long logs in the selection loop); the
        correction and the unwrapping always see every sample. ``follow``: finer knots allowed
        (``reference``); by default unless the log is motion-limited."""
        follow = self._follows_motion() if follow is None else follow
        key = (int(p.sel[0]), len(p.sel), stride, corr.offset_sin, corr.offset_cos, corr.gain_ratio,
               corr.quadrature, corr.channel_delay, corr.amplitude, tuple(corr.harmonics), follow)
        cache = self._references
        if key in cache:
            cache[key] = cache.pop(key)         # least recently used last
            return cache[key]
        s, c = self.corrected(p, corr)
        phi = np.unwrap(np.arctan2(s, c))
        t = self.t_ecu[p.sel]
        spl = self.reference(t[::stride], phi[::stride], follow) if stride > 1 else self.reference(t, phi, follow)
        if len(cache) > 24:      # the least recently used goes (the nominal and the current model's stay)
            cache.pop(next(iter(cache)))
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
                                  cache=self._knots, follow=follow)
        return spl

    def _spline_stride(self, k: int) -> int:
        """Sub-sampling allowed for the spline: keep >= 12 samples per electrical period at the top speed."""
        if k <= 1:
            return 1
        w = self.top_speed
        per_period = 2 * np.pi / max(w, 1e-6) * SINCOS_RATE
        return int(max(1, min(k, per_period // 12)))

    # -------------------------------------------------------- motion-limited logs (ABS)
    def _motion_ratio(self) -> float:
        """Tangential / radial RMS of the nominal residual on the training blocks, against the one-period
        reference. Above MOTION_RATIO the log is motion-limited (``motion_limited``): the angle residual is
        mostly wheel motion the one-period spline cannot follow (ABS cycling), not a channel effect (those,
        and noise, move the samples off the circle as much as along it). Then effects are fitted on the
        radius alone (``_fit_radial``), which needs no motion reference, and each must be confirmed by the
        angle change it predicts (``confirms``)."""
        corr = self.correction([], None)
        pcs = self.pieces("train")
        ks = self._spline_stride(ls_stride(pcs))
        ang, rad = [], []
        for p in pcs:
            spl, t, s, c, phi = self._reference(p, corr, ks, follow=False)
            a = phi - spl(t)
            ang.append(a - a.mean())
            r = np.hypot(s, c)
            rad.append(r - r.mean())
        tangential = self.amplitude0 * rms(np.concatenate(ang)) if ang else 0.0
        radial = rms(np.concatenate(rad)) if rad else 0.0
        return float(tangential / radial) if radial > 0 else 0.0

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
        k = ls_stride(self.pieces(part))
        scale = np.array([1.0] + [_scale(n) for n in names[1:]])
        res = least_squares(lambda v: self._corrected_radius(sc_eff, v, part, k), x0, x_scale=scale, method="lm")
        cov = ls_covariance(res.jac, res.fun, batch_ids(len(res.fun), 60))
        return FitResult(names, res.x, cov, {"rms": rms(res.fun), "phase": 0.0, "radial": True})

    def _tonewheel_edges(self, tw, increments):
        """The tone wheel's edge instants on the bus clock and its nominal mechanical angle, signed like the
        Sin-Cos angle; None without a tone wheel or when the wheel reverses (a tone wheel cannot tell)."""
        if tw is None or len(tw.te) <= 50 or len(self.s) <= 50:
            return None
        # 0.1 rad per 20 ms = 5 rad/s: above the noise, not locked
        sign = travel_direction(increments, 0.1, min_windows=11)
        if not sign:
            return None
        t = tw.bus_time(tw.te)
        o = np.argsort(t, kind="stable")
        t, a = t[o], sign * tw.ang_nom[o]
        keep = np.concatenate(([True], np.diff(t) > 0))
        return t[keep], a[keep]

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
        return PiecewiseAngle(parts, lag) if parts else None

    def _speed_error_vs_tonewheel(self, t_ecu, speed):
        """Estimator speed (mechanical, at ECU instants) minus the tone wheel's, where its edges are dense."""
        spl, te = self._tw_spline
        tb = self.bus_time(t_ecu) - self.tonewheel_shift   # the instant it describes
        k = np.clip(np.searchsorted(te, tb), 1, len(te) - 1)
        ok = (tb > te[0]) & (tb < te[-1]) & (te[k] - te[k - 1] < 0.01)
        return np.asarray(speed)[ok] - spl(tb[ok], 1)

    def _angle_error_vs_tonewheel(self, phi, t_ecu):
        """Sin-Cos angle (mechanical) minus the tone wheel's, smooth part removed: the Sin-Cos channel errors
        (plus the tone wheel's own tooth errors), without the wheel's motion. None where edges are sparse."""
        spl_e, te = self._tw_spline
        tb = self.bus_time(t_ecu) - self.tonewheel_shift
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
        ks = self._spline_stride(ls_stride(self.pieces(part)))
        partner = self.has_tonewheel
        num, den = [], []
        for p in self.pieces(part):
            spl, t, s0, c0, phi0 = self._reference(p, prev, ks)
            s1, c1 = self.corrected(p, corr)
            dphi = np.angle(np.exp(1j * (np.arctan2(s1, c1) - np.arctan2(s0, c0)))) / self.periods
            if partner:
                res, ok = self._angle_error_vs_tonewheel(phi0, t)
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
        k = ls_stride(pcs)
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
            return self.clock_residual(effects, fit, part)
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        out = []
        if channel == "angle":
            # the corrected angle against its own zero-phase reference (what the speed is computed from)
            k = ls_stride(self.pieces(part))
            ks = self._spline_stride(k)
            for p in self.pieces(part):
                spl, t, _, _, phi = self._reference(p, corr, ks)
                a = phi[::k] - spl(t[::k])           # the spline at the samples used only (same values)
                out.append(a - a.mean())
            return np.concatenate(out) if out else np.zeros(0)
        if channel == "radius" or (channel == "signal" and self.motion_limited):
            # distance from the circle: needs no motion reference at all (in a motion-limited log the signal
            # channel too: its tangential part is the wheel's motion, not the sensor's)
            k = ls_stride(self.pieces(part))
            for p in self.pieces(part):
                s, c = self.corrected(p, corr)
                r = np.hypot(s[::k], c[::k])
                out.append(r - r.mean())
            return np.concatenate(out) if out else np.zeros(0)
        base = self.full(sc_eff, [fit.params.get(n, 0.0) for n in self.keys(sc_eff, self)] if fit else
                         [self.amplitude0])
        k = ls_stride(self.pieces(part))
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
        clock = clock_effect(effects, self.kind)
        ppm = fit.params.get("clock_ppm", 0.0) if (clock is not None and fit is not None) else 0.0
        ref_clock = ref_fit.params.get("clock_ppm", 0.0) if (ref_fit is not None and
                                                             clock_effect(ref_effects, self.kind)) else 0.0
        corr = self.correction(sc_eff, fit if sc_eff else None, ppm)
        ref_corr = self.correction(ref_sc, ref_fit if ref_sc else None)
        # motion-limited log with a tone wheel: the speed error against it too (the spline misses the motion)
        partner = self.has_tonewheel and self.motion_limited
        spd_tw = []
        rad, ang, spd, out = [], [], [], {"t": [], "angle": [], "angle_u": [], "radius_res": [], "angle_res": [],
                                          "speed_err": [], "speed": []}
        for p in metric_pieces(self.pieces(part), SINCOS_RATE):
            spl, t, _, _, _ = self._reference(p, ref_corr)
            s, c = self.corrected(p, corr)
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
            if partner:
                spd_tw.append(self._speed_error_vs_tonewheel(b["t"][ok], b["speed"][ok] * (1.0 + ppm * 1e-6)))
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
        if partner:
            e = np.concatenate(spd_tw) if spd_tw else np.zeros(0)
            m["speed_rms_vs_tonewheel"] = rms(e) if len(e) else math.nan
        if series:
            return m, {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in out.items()}
        return m

    def reference_speed(self, effects, fit):
        """Zero-phase reference speed (rad/s, on the bus clock) over the whole record, with the effects undone."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and clock_effect(effects, self.kind)) else 0.0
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
        cache = self._estimates
        if key in cache:
            cache[key] = cache.pop(key)
        else:
            if len(cache) > 24:
                cache.pop(next(iter(cache)))
            cache[key] = ESTIMATORS[self.estimator].batch(t, s, c, sample_rate=SINCOS_RATE, periods=self.periods)
        return cache[key]

    def gateway_speed(self, sel, calibrated: bool, part="test"):
        final, ft = sel.active, sel.fit_train
        eff = final if calibrated else []
        fit = ft if calibrated else None
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and "clock_ppm" in fit.params) else 0.0
        corr = self.correction([e for e in eff if e.sensor == "sincos"], fit, ppm)
        ts, vs = [], []
        for p in metric_pieces(self.pieces(part), SINCOS_RATE):   # the estimator's runs cached with the metrics
            t_p = self.t_ecu[p.sel]
            s, c = self.corrected(p, corr)
            b = self.speed_batch(p, corr, t_p, s, c)
            ok = np.isfinite(b["speed"])
            ts.append(b["t"][ok])
            vs.append(np.abs(b["speed"][ok]) * (1 + ppm * 1e-6))
        t = np.concatenate(ts) if ts else np.zeros(0)
        v = np.concatenate(vs) if vs else np.zeros(0)
        return self.bus_time(t), v

    def structure_inputs(self, effects, fit, part="test"):
        """Residual series for the structure search: radius and angle residual against the electrical angle,
        with speed, acceleration and time per sample."""
        sc_eff = [e for e in effects if isinstance(e, SinCosEffect)]
        corr = self.correction(sc_eff, fit if sc_eff else None)
        rows = []
        for p in self.pieces(part):
            spl, t, s, c, phi = self._reference(p, corr)
            rows.append(self.structure_rows(p, t, s, c, phi, spl))
        return {k: np.concatenate([r[k] for r in rows]) if rows else np.zeros(0) for k in STRUCTURE_KEYS}

    def structure_rows(self, p, t, s, c, phi, spl) -> dict:
        """One piece's structure inputs from its corrected samples ``s, c`` (angle ``phi``) at ECU times ``t``
        against its reference ``spl``, the ends trimmed."""
        keep = (t > t[0] + TRIM) & (t < t[-1] - TRIM)
        th = spl(t)
        ar, r = phi - th, np.hypot(s, c)
        return {"index": p.sel[keep],        # sample indices (the mechanical angle is a stream property)
                "t_ecu": t[keep], "angle": th[keep], "t": self.t_bus[p.sel][keep],
                "speed": spl(t, 1)[keep] / self.periods, "accel": spl(t, 2)[keep] / self.periods,
                "res_radius": (r - np.mean(r))[keep], "res_angle": (ar - np.mean(ar))[keep]}


def _scale(name):
    if name.startswith("offset"):
        return 0.01
    if name == "channel_delay":
        return 1e-5
    return 0.01
