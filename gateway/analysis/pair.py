"""The two sensors of one wheel against each other: a relative delay between their speeds, the reference
each lends the other in a motion-limited log, and the checks that keep wheel motion from being corrected.

Both sensors see the same wheel, so their speeds differ only by their errors. A constant difference in
latency (acquisition, a filter, buffering or transport in one ECU that the gateway's clock mapping cannot
see, since it maps each ECU's clock to the arrival of its frames) makes the difference proportional to the
wheel's acceleration: ``v_enc(t) - v_sc(t) = v(t) - v(t - lag) ~ lag * dv/dt`` when the Sin-Cos speed lags;
the fit is the exact shift ``v_enc(t) = v_sc(t + lag)``.
Neither sensor alone can show it (it is indistinguishable from motion); only the pair can, and only while
the wheel accelerates. The effect is fitted on the training blocks and judged on the held-out ones, like
every catalogued effect, and reported; calibration.toml carries it (``sensor_lag_s``) so the gateway's
Sin-Cos/tone-wheel cross-check compares matching instants, but no output is shifted by it (which sensor is
late is not knowable from the log: only the difference is).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .common import rms
from .effects import ToneWheelEffect
from .selection import MIN_GAIN, MIN_Z    # held-out relative reduction and consistency, as for the catalogue
from .tonewheel import MOTION_PITCH_SHARE, EncoderAnalysis

MIN_T = 5.0            # the lag's own significance (estimate / sigma)
CHUNKS = 8
DERIVATIVE_HALF_WIDTH = 0.005   # s: acceleration from the Sin-Cos speed over +-5 ms


def acceleration_at(t_query, t, v, h=DERIVATIVE_HALF_WIDTH, max_gap=0.003):
    """Central difference of v(t) over +-h at t_query; NaN where the series has a gap inside the span."""
    t, v, tq = np.asarray(t, float), np.asarray(v, float), np.asarray(t_query, float)
    out = (np.interp(tq + h, t, v) - np.interp(tq - h, t, v)) / (2 * h)
    # a gap of the series anywhere within [tq - h, tq + h] would make the difference meaningless
    gaps = np.flatnonzero(np.diff(t) > max_gap)
    bad = (tq - h < t[0]) | (tq + h > t[-1])
    if len(gaps):
        g0, g1 = t[gaps], t[gaps + 1]
        k = np.searchsorted(g1, tq - h, side="right")   # first gap ending after the span begins
        kk = np.clip(k, 0, len(g0) - 1)
        bad |= (k < len(g0)) & (g0[kk] < tq + h)
    out[bad] = np.nan
    return out


MAX_LAG = 0.02          # s: searched range of the relative delay
LAG_STEP = 2e-4         # s: grid of the search, refined by a parabola through the best three
LAG_FLOOR = 1.5e-4      # s: systematic floor of the sigma - on clean simulated ABS stops the two estimators'
                        # own timing differs by 0.04-0.25 ms (found as a lag, rightly not added)


def _span_ok(tq, t, h, max_gap=0.003):
    """True where [tq - h, tq + h] lies inside the series t and contains none of its gaps."""
    gaps = np.flatnonzero(np.diff(t) > max_gap)
    ok = (tq - h >= t[0]) & (tq + h <= t[-1])
    if len(gaps):
        g0, g1 = t[gaps], t[gaps + 1]
        k = np.searchsorted(g1, tq - h, side="right")
        kk = np.clip(k, 0, len(g0) - 1)
        ok &= ~((k < len(g0)) & (g0[kk] < tq + h))
    return ok


def _sse(te, ve, ts, vs, lag):
    d = ve - np.interp(te + lag, ts, vs)      # the Sin-Cos speed lagging by ``lag`` matches at t + lag
    d = d - d.mean()
    return float(d @ d), d


def _best_lag(te, ve, ts, vs):
    """The shift of the Sin-Cos speed that best matches the tone wheel's: grid search over +-MAX_LAG (the
    exact shift, not a first-order ``lag x acceleration``: ABS changes the acceleration within a few ms)."""
    return _lags(te, ve, ts, vs, 1)[0]


def _lag_of(grid, sse):
    """The grid point of least SSE, refined by a parabola through it and its neighbours."""
    i = int(np.argmin(sse))
    if 0 < i < len(grid) - 1:
        a, b, c = sse[i - 1], sse[i], sse[i + 1]
        den = a - 2 * b + c
        if den > 0:
            return float(grid[i] + 0.5 * LAG_STEP * (a - c) / den)
    return float(grid[i])


def _lags(te, ve, ts, vs, chunks):
    """``_best_lag`` on all samples and on each leave-one-chunk-out subset (``chunks`` contiguous chunks of
    ``te``, as ``np.array_split``) from one pass over the lag grid: per chunk and lag the count, mean and
    centred sum of squares of the difference, combined exactly for every subset (the SSE of a subset about
    its own mean, as ``_sse``). Returns (lag of all, [lag without chunk k for each k])."""
    grid = np.arange(-MAX_LAG, MAX_LAG + LAG_STEP / 2, LAG_STEP)
    n = len(te)
    starts = np.array([c[0] for c in np.array_split(np.arange(n), chunks)])
    cnt = np.diff(np.append(starts, n)).astype(float)
    mean = np.empty((len(grid), chunks))
    css = np.empty((len(grid), chunks))
    step = max(1, 2_000_000 // max(n, 1))          # lags per vectorised block (bounded memory)
    for j0 in range(0, len(grid), step):
        g = grid[j0:j0 + step]
        d = ve[None, :] - np.interp(te[None, :] + g[:, None], ts, vs)
        m = np.add.reduceat(d, starts, axis=1) / cnt
        mean[j0:j0 + step] = m
        dc = d - np.repeat(m, cnt.astype(int), axis=1)
        css[j0:j0 + step] = np.add.reduceat(dc * dc, starts, axis=1)

    def subset_sse(keep):
        c, mu, q = cnt[keep], mean[:, keep], css[:, keep]
        m_all = (mu * c).sum(axis=1) / c.sum()
        return q.sum(axis=1) + ((mu - m_all[:, None]) ** 2 * c).sum(axis=1)

    every = np.ones(chunks, bool)
    lag = _lag_of(grid, subset_sse(every))
    loo = []
    for k in range(chunks):
        keep = every.copy()
        keep[k] = False
        loo.append(_lag_of(grid, subset_sse(keep)) if chunks > 1 else lag)
    return lag, loo


def relative_delay(train, test):
    """``train``/``test``: (t_enc, v_enc, t_sc, v_sc) - the two sensors' speeds (rad/s) on the bus clock, each
    in time order. The lag is the shift of the Sin-Cos speed that best matches the tone wheel's (positive:
    the Sin-Cos speed lags), fitted on ``train`` and judged on ``test``. Returns the effect entry (params,
    uncertainty, held-out gain and z, eligible) or None when the data cannot say (no acceleration)."""
    parts = []
    for te, ve, ts, vs in (train, test):
        te, ve, ts, vs = (np.asarray(x, float) for x in (te, ve, ts, vs))
        if len(ts) < 10:
            return None
        ok = _span_ok(te, ts, MAX_LAG + DERIVATIVE_HALF_WIDTH) & np.isfinite(ve)
        te, ve = te[ok], ve[ok]
        if len(te) < CHUNKS * 8:
            return None
        if float(np.nanstd(acceleration_at(te, ts, vs))) < 1.0:     # rad/s^2: the wheel hardly accelerated
            return None
        parts.append((te, ve, ts, vs))
    (te, ve, ts, vs), (tt, vt, tst, vst) = parts
    # sigma: jackknife over contiguous chunks (the residual is correlated in time, and a chunk where the
    # wheel hardly accelerates says nothing about the lag - leaving one out keeps every estimate informed);
    # every chunk's SSE curve over the lag grid is computed once and the subsets' curves combined from them
    lag, loo = _lags(te, ve, ts, vs, CHUNKS)
    loo = np.array(loo)
    sigma = float(math.sqrt((CHUNKS - 1) / CHUNKS * np.sum((loo - loo.mean()) ** 2) + LAG_FLOOR ** 2))
    # held-out: only the bias is re-estimated (a nuisance), the lag stays as fitted
    sse_b, before = _sse(tt, vt, tst, vst, 0.0)
    sse_a, after = _sse(tt, vt, tst, vst, lag)
    bias = float(np.mean(vt - np.interp(tt + lag, tst, vst)))
    gain = 1.0 - sse_a / sse_b if sse_b > 0 else 0.0
    ratios = [math.log(max(float(x @ x), 1e-300) / max(float(y @ y), 1e-300))
              for x, y in zip(np.array_split(before, CHUNKS), np.array_split(after, CHUNKS))]
    spread = float(np.std(ratios, ddof=1))
    z = float(np.mean(ratios) / (spread / math.sqrt(len(ratios)))) if spread > 0 else 0.0
    t_stat = abs(lag) / sigma if sigma > 0 else math.inf
    return {"name": "sensor_relative_delay", "params": {"sincos_lag_s": lag, "bias_rad_s": bias},
            "uncertainty": {"sincos_lag_s": sigma}, "heldout_gain": gain, "heldout_z": z,
            "heldout_rms_before": math.sqrt(sse_b / len(tt)), "heldout_rms_after": math.sqrt(sse_a / len(tt)),
            "eligible": bool(gain >= MIN_GAIN and z >= MIN_Z and t_stat >= MIN_T),
            "tied_to": "the ECUs' latencies (acquisition, filtering, buffering) relative to each other",
            "signature": "the tone-wheel speed matches the Sin-Cos speed shifted in time (visible while the "
                         "wheel accelerates)",
            "action": "cross-check aligned (calibration sensor_lag_s); outputs not shifted (which ECU is late "
                      "cannot be known from the log, only the difference)"}


def describe_delay(e) -> str:
    lag, s = e["params"]["sincos_lag_s"], e["uncertainty"]["sincos_lag_s"]
    who = "Sin-Cos speed lags the tone wheel's" if lag > 0 else "tone-wheel speed lags the Sin-Cos speed"
    return (f"the {who} by {abs(lag) * 1e3:.2f} +- {s * 1e3:.2f} ms (held-out disagreement "
            f"{e['heldout_rms_before']:.3g} -> {e['heldout_rms_after']:.3g} rad/s, gain {e['heldout_gain']:.0%}, "
            f"z {e['heldout_z']:.1f}): a latency one ECU has and the other has not")


# ==================================================================== pairing the two sensors of a wheel
CONFIG_RATIO = 0.015   # Sin-Cos / tone-wheel speed beyond 1 +- this: periods or ppr wrong (a tooth is 1/ppr)


@dataclass
class Applied:
    """The effects a sensor's speed is computed with and their training fit (a ``selection.Selection`` is one)."""
    active: list = field(default_factory=list)
    fit_train: object = None


NOMINAL = Applied()


def pair_speeds(sc, sc_sel, tw, tw_sel, calibrated_tonewheel=True):
    """Per part (``train``, ``test``): (t_tw, v_tw, t_sc, v_sc), the two sensors' gateway speeds in time
    order, for ``relative_delay``; None when either has too few."""
    parts = {}
    for part in ("train", "test"):
        ts, vs = sc.gateway_speed(sc_sel, True, part)
        te, ve = tw.gateway_speed(tw_sel, calibrated_tonewheel, part)
        if len(ts) < 10 or len(te) < 10:
            return None
        o, oe = np.argsort(ts), np.argsort(te)
        parts[part] = (te[oe], ve[oe], ts[o], vs[o])
    return parts


def sensor_lag(sc, sc_sel, tw, calibrated_tonewheel=False) -> float:
    """The Sin-Cos speed's delay behind the tone wheel's (s) from ``sc_sel``'s Sin-Cos and the nominal
    tone-wheel speeds - before either sensor is analysed against the other, which must not carry the
    latency; 0 unless found (``relative_delay`` eligible)."""
    parts = pair_speeds(sc, sc_sel, tw, NOMINAL, calibrated_tonewheel)
    d = relative_delay(parts["train"], parts["test"]) if parts else None
    return float(d["params"]["sincos_lag_s"]) if d is not None and d["eligible"] else 0.0


def follows_itself(tw) -> bool:
    """Whether the tone wheel's own reference (``reference_knots``) follows the wheel: its nominal residual on
    the training blocks is of a tooth error's size (within MOTION_PITCH_SHARE of a pitch). A Sin-Cos log
    judged motion-limited (ABS cycling, or one kink of the motion in a training block) makes the teeth be
    measured against the Sin-Cos motion only where the tone wheel cannot be measured against itself: that
    reference carries the Sin-Cos noise (a dependence on acceleration was reported from it on a random drive
    whose tone wheel was 0.05 % of a pitch from its own reference)."""
    r = tw.residual([], None, "signal", "train")
    return len(r) > 0 and rms(r) <= MOTION_PITCH_SHARE * 2 * np.pi / tw.ppr


def _lag_on_angles(tw, angle, lag0, half_width=5e-4, step=5e-5) -> float:
    """The shift of the Sin-Cos motion that best explains the tone wheel's edges (nominal model, training
    blocks): the raw angles' latency, without the two estimators' own timing that the speed-based lag
    carries (0.04-0.25 ms on clean data; at ABS speed changes 0.07 ms is 1 mrad of edge angle)."""
    grid = lag0 + np.arange(-half_width, half_width + step / 2, step)
    cost = np.array([EncoderAnalysis(tw.stream, tw.spec, tw.edges, angle.shifted(float(L)), follow_motion=False)
                     .fit_signal([], "train").nuisance["rms"] for L in grid])
    i = int(np.argmin(cost))
    best = float(grid[i])
    if 0 < i < len(grid) - 1 and cost[i - 1] - 2 * cost[i] + cost[i + 1] > 0:
        a, b, c = cost[i - 1], cost[i], cost[i + 1]
        best += 0.5 * step * (a - c) / (a - 2 * b + c)
    return best


def tonewheel_for(tw, sc, sc_sel, say=lambda *_: None):
    """The tone-wheel analysis to select effects on: ``tw`` itself, or, where the Sin-Cos log of its wheel is
    motion-limited and the tone wheel cannot follow itself, one built against the calibrated Sin-Cos motion
    (``sc_sel``), shifted by the two sensors' relative delay (from the speeds, refined on the angles)."""
    if sc is None or not sc.motion_limited or follows_itself(tw):
        return tw
    # ABS cycling swamps the one-revolution reference: the teeth measured against the Sin-Cos motion instead
    lag = sensor_lag(sc, sc_sel, tw)
    angle = sc.angle_on_bus(sc_sel.active, sc_sel.fit_train, lag)
    if angle is None:
        return EncoderAnalysis(tw.stream, tw.spec, tw.edges, follow_motion=False)
    if lag:          # a latency was found: refined on the angles
        lag = _lag_on_angles(tw, angle, lag)
    say(f"{tw.wheel} encoder: motion-limited log, teeth measured against the Sin-Cos motion"
        f" (shifted by the sensors' relative delay {lag * 1e3:+.2f} ms)")
    return EncoderAnalysis(tw.stream, tw.spec, tw.edges, angle.shifted(lag), follow_motion=False)


def _disagreement(sc, sc_sel, tw, tw_sel):
    ts, vs = sc.gateway_speed(sc_sel, True)
    te, ve = tw.gateway_speed(tw_sel, True)
    if len(ts) < 10 or len(te) < 10:
        return math.nan
    o = np.argsort(ts)
    return rms(ve - np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan))


def veto_true_motion(sc, sc_sel, tw, tw_sel, say):
    """Never correct true wheel motion: an angle-locked tone-wheel effect must make the wheel's two sensors
    agree better (held-out). If the calibrated Sin-Cos sensor sees the same once-per-revolution motion,
    removing it from the tone wheel makes them disagree more: then it is the wheel, and the effect is dropped
    from ``tw_sel`` (refitted without it). Returns the vetoed effects."""
    locked = [e for e in tw_sel.active if isinstance(e, ToneWheelEffect)]
    if not locked:
        return []
    rest = [e for e in tw_sel.active if not isinstance(e, ToneWheelEffect)]
    d_with = _disagreement(sc, sc_sel, tw, tw_sel)
    d_without = _disagreement(sc, sc_sel, tw, Applied(rest, tw_sel.fit_train))
    if not (math.isfinite(d_with) and math.isfinite(d_without)) or d_with <= 1.1 * d_without:
        return []
    say(f"  veto: {[e.name for e in locked]} would make the two sensors disagree more "
        f"({d_without:.4g} -> {d_with:.4g} rad/s): true wheel motion, not corrected")
    tw_sel.active = rest
    for e in locked:
        tw_sel.gains.pop(e.name, None)
    tw_sel.fit_train = tw.fit(rest, "train")
    tw_sel.fit_all = tw.fit(rest, "all")
    return [{"name": e.name, "reason": "the Sin-Cos sensor of the same wheel sees the same motion",
             "disagreement_with": d_with, "disagreement_without": d_without} for e in locked]


def between_sensors(sc, sc_sel, tw, tw_sel, edges):
    """The wheel's two calibrated sensors against each other: held-out speed difference before and after,
    their speed ratio (a configuration error beyond CONFIG_RATIO) and their relative delay."""
    out = {}
    for label, cal in (("error_before", False), ("error_after", True)):
        ts, vs = sc.gateway_speed(sc_sel, cal)
        te, ve = tw.gateway_speed(tw_sel, cal)
        if len(ts) < 10 or len(te) < 10:
            return None
        o = np.argsort(ts)
        vi = np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan)
        blk = np.clip(np.searchsorted(edges, te, side="right") - 1, 0, len(edges) - 2)
        held = blk % 2 == 1
        out[label] = {"speed_rms": rms((ve - vi)[held]), "speed_mean": float(np.nanmean((ve - vi)[held]))}
    # a speed ratio far from 1 is a configuration error (periods or ppr), not a sensor effect
    ts, vs = sc.gateway_speed(sc_sel, True, "all")
    te, ve = tw.gateway_speed(tw_sel, True, "all")
    if len(ts) > 10 and len(te) > 10:
        o = np.argsort(ts)
        vi = np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan)
        moving = np.isfinite(vi) & (ve > 2.0)
        if moving.sum() > 20:
            # ratio of the mean speeds = of the angles travelled (a median would miss a missing tooth, which
            # shortens one interval in a revolution); both sensors see one wheel: 1 within the clocks' ppm
            r = float(np.mean(vi[moving]) / np.mean(ve[moving]))
            out["speed_ratio"] = r
            if abs(r - 1.0) > CONFIG_RATIO:
                out["configuration"] = (
                    f"the Sin-Cos speed is {r:.3f} x the tone wheel's: a configuration error, not a sensor "
                    f"effect - periods = {sc.periods} and ppr = {tw.ppr} cannot both be right (periods = "
                    f"{sc.periods * r:.2f} or ppr = {tw.ppr / r:.1f} would agree; a missing or broken tooth "
                    f"counts one edge fewer per revolution; set them with --wheel)")
    parts = pair_speeds(sc, sc_sel, tw, tw_sel)
    if parts is None:
        return out
    delay = relative_delay(parts["train"], parts["test"])
    if delay is not None:
        out["relative_delay"] = delay
        out["effects"] = [delay] if delay["eligible"] else []
    return out
