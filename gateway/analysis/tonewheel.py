"""The tone wheel's analysis: per-tooth pitch errors (and the other catalogued tone-wheel effects) fitted
jointly with the motion, held-out residuals and the gateway estimator's error before and after.

The edge model is that of ``../shared/papers/imperfect-encoder-acceleration.md`` (time stamps of imperfect
teeth); the motion reference is a spline of the nominal angle with knots one revolution apart (finer where
the wheel demonstrably moves faster), or, in a motion-limited log, the Sin-Cos motion of the same wheel.
"""
from __future__ import annotations

import math

import numpy as np

from ..calibration import EncoderCorrection
from ..estimators import ESTIMATORS, DEFAULT_ENCODER, sensor_of
from .common import angle_knots, batch_ids, locked_teeth, ls_covariance, lstsq, make_pieces, motion_reference, \
    reference_knots, rms, spline_residual
from .common import followed_motion as _followed
from .effects import ToneWheelEffect
from .sensor import TRIM, FitResult, SensorAnalysis, clock_effect

# knots of the smooth tone-wheel - Sin-Cos angle difference (offset, relative latency): three revolutions, so
# that it does not take the once-per-revolution eccentricity while the speed varies within a revolution
PARTNER_DIFF_PERIOD = 6 * np.pi
#: a tone-wheel residual beyond this share of a tooth pitch (RMS) is no tooth error (those are 1-3 % of a
#: pitch): it is wheel motion the one-revolution reference does not follow (ABS cycling)
MOTION_PITCH_SHARE = 0.05


class _SumRef:
    """theta(t) + (d(t) - c): the tone wheel's reference built on the Sin-Cos motion (see EncoderAnalysis)."""

    def __init__(self, theta, d, c):
        self.theta, self.d, self.c = theta, d, c

    def __call__(self, t, nu=0):
        return self.theta(t, nu) + self.d(t, nu) - (self.c if nu == 0 else 0.0)


# ==================================================================== tone wheel
class EncoderAnalysis(SensorAnalysis):
    """``sincos_angle``: the calibrated Sin-Cos motion of the same wheel (``SinCosAnalysis.angle_on_bus``,
    shifted by the sensors' relative delay), for a motion-limited log: the tooth errors are then measured
    against it instead of against a one-revolution spline that ABS cycling swamps (``pair.tonewheel_for``).
    ``follow_motion``: finer reference knots where the wheel moves faster than one-revolution knots follow;
    off on a wheel whose Sin-Cos log is motion-limited, which has its own handling."""
    kind = "encoder"

    def __init__(self, stream, spec, edges, sincos_angle=None, follow_motion=True):
        self.wheel = stream.wheel
        self.stream, self.spec = stream, spec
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
        self._timebase(stream.frame_time, stream.t, make_pieces(stream.t, seg, edges, min_len=20))
        self.partner_angle = sincos_angle
        self.follow_motion = bool(follow_motion)
        # the Sin-Cos reference per piece, and the knots chosen per piece (every model compared on a piece is
        # measured against the same reference)
        self._partner_ref, self._knots = {}, {}

    def followed_motion(self):
        return _followed(self._knots, 1)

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

    def _partner_on(self, p):
        """(theta(t_ecu, nu) of the Sin-Cos reference, None) for a piece wholly inside one Sin-Cos span."""
        pa = self.partner_angle
        if pa is None:
            return None
        key = (int(p.sel[0]), len(p.sel))
        cache = self._partner_ref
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
                                  cache=self._knots, follow=self.follow_motion)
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
                                        self._knots, self.follow_motion)
            R = spline_residual(t - t[0], np.column_stack([y, B]), knots)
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
            return self.clock_residual(effects, fit, part)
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
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and clock_effect(effects, self.kind)) else 0.0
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

    def gateway_speed(self, sel, calibrated: bool, part="test"):
        eff = sel.active if calibrated else []
        fit = sel.fit_train if calibrated else None
        ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and "clock_ppm" in fit.params) else 0.0
        b = self.corrected_batch(self.correction(eff, fit, ppm))
        ok = np.isfinite(b["speed"]) & ~b["stale"]
        if part != "all":
            blk = np.clip(np.searchsorted(self.edges, self.stream.t, side="right") - 1, 0, len(self.edges) - 2)
            ok &= (blk % 2 == 1) if part == "test" else (blk % 2 == 0)
        return self.bus_time(b["t"][ok] * (1 + ppm * 1e-6)), b["speed"][ok]

    def metrics(self, effects, fit, ref_effects, ref_fit, part="test", series=False):
        clock = clock_effect(effects, self.kind)
        ppm = fit.params.get("clock_ppm", 0.0) if (clock is not None and fit is not None) else 0.0
        ref_clock = ref_fit.params.get("clock_ppm", 0.0) if (ref_fit is not None and
                                                             clock_effect(ref_effects, self.kind)) else 0.0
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
