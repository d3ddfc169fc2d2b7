"""The two sensors of one wheel against each other: a relative delay between their speeds.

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

import numpy as np

from .selection import MIN_GAIN, MIN_Z    # held-out relative reduction and consistency, as for the catalogue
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
    grid = np.arange(-MAX_LAG, MAX_LAG + LAG_STEP / 2, LAG_STEP)
    sse = np.array([_sse(te, ve, ts, vs, L)[0] for L in grid])
    i = int(np.argmin(sse))
    if 0 < i < len(grid) - 1:
        a, b, c = sse[i - 1], sse[i], sse[i + 1]
        den = a - 2 * b + c
        if den > 0:
            return float(grid[i] + 0.5 * LAG_STEP * (a - c) / den)
    return float(grid[i])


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
    lag = _best_lag(te, ve, ts, vs)
    # sigma: jackknife over contiguous chunks (the residual is correlated in time, and a chunk where the
    # wheel hardly accelerates says nothing about the lag - leaving one out keeps every estimate informed)
    idx = np.array_split(np.arange(len(te)), CHUNKS)
    loo = np.array([_best_lag(np.delete(te, k), np.delete(ve, k), ts, vs) for k in idx])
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
