"""The two sensors of one wheel against each other: a relative delay between their speeds.

Both sensors see the same wheel, so their speeds differ only by their errors. A constant difference in
latency (acquisition, a filter, buffering or transport in one ECU that the gateway's clock mapping cannot
see, since it maps each ECU's clock to the arrival of its frames) makes the difference proportional to the
wheel's acceleration: ``v_enc(t) - v_sc(t) = v(t) - v(t - lag) ~ lag * dv/dt`` when the Sin-Cos speed lags.
Neither sensor alone can show it (it is indistinguishable from motion); only the pair can, and only while
the wheel accelerates. The effect is fitted on the training blocks and judged on the held-out ones, like
every catalogued effect, and reported; the gateway does not shift a sensor by it (which one is late is not
knowable from the log: only the difference is).
"""
from __future__ import annotations

import math

import numpy as np

MIN_GAIN = 0.02        # held-out relative reduction of the squared disagreement, as for the catalogue
MIN_Z = 3.0            # consistency over held-out chunks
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


def _fit(d, a):
    """d = b + lag * a by least squares; returns (b, lag)."""
    A = np.column_stack([np.ones_like(a), a])
    sol, *_ = np.linalg.lstsq(A, d, rcond=None)
    return float(sol[0]), float(sol[1])


def relative_delay(train, test):
    """``train``/``test``: (d, a) arrays - speed difference (tone wheel minus Sin-Cos, rad/s) and the
    wheel's acceleration (rad/s^2) at the same instants, in time order. Returns the effect entry (params,
    uncertainty, held-out gain and z, eligible) or None when the data cannot say (no acceleration)."""
    (d, a), (dt, at) = train, test
    if len(d) < CHUNKS * 8 or len(dt) < CHUNKS * 8:
        return None
    if float(np.std(a)) < 1.0 or float(np.std(at)) < 1.0:      # rad/s^2: the wheel hardly accelerated
        return None
    b, lag = _fit(d, a)
    # sigma of the lag from the spread over contiguous chunks (the residual is correlated in time)
    per = [_fit(dc, ac)[1] for dc, ac in zip(np.array_split(d, CHUNKS), np.array_split(a, CHUNKS))
           if np.std(ac) > 0]
    sigma = float(np.std(per, ddof=1) / math.sqrt(len(per))) if len(per) > 2 else math.inf
    # held-out: only the bias is re-estimated (a nuisance), the lag stays as fitted
    before = dt - dt.mean()
    after = dt - lag * at
    after = after - after.mean()
    sse_b, sse_a = float(before @ before), float(after @ after)
    gain = 1.0 - sse_a / sse_b if sse_b > 0 else 0.0
    ratios = [math.log(max(float(x @ x), 1e-300) / max(float(y @ y), 1e-300))
              for x, y in zip(np.array_split(before, CHUNKS), np.array_split(after, CHUNKS))]
    z = float(np.mean(ratios) / (np.std(ratios, ddof=1) / math.sqrt(len(ratios)))) if np.std(ratios) > 0 \
        else (math.inf if np.mean(ratios) > 0 else 0.0)
    t_stat = abs(lag) / sigma if sigma > 0 else math.inf
    return {"name": "sensor_relative_delay", "params": {"sincos_lag_s": lag, "bias_rad_s": b},
            "uncertainty": {"sincos_lag_s": sigma}, "heldout_gain": gain, "heldout_z": z,
            "heldout_rms_before": math.sqrt(sse_b / len(dt)), "heldout_rms_after": math.sqrt(sse_a / len(dt)),
            "eligible": bool(gain >= MIN_GAIN and z >= MIN_Z and t_stat >= MIN_T),
            "tied_to": "the ECUs' latencies (acquisition, filtering, buffering) relative to each other",
            "signature": "tone-wheel minus Sin-Cos speed proportional to the wheel's acceleration",
            "action": "reported (which sensor is late cannot be known from the log, only the difference)"}


def describe_delay(e) -> str:
    lag, s = e["params"]["sincos_lag_s"], e["uncertainty"]["sincos_lag_s"]
    who = "Sin-Cos speed lags the tone wheel's" if lag > 0 else "tone-wheel speed lags the Sin-Cos speed"
    return (f"the {who} by {abs(lag) * 1e3:.2f} +- {s * 1e3:.2f} ms (held-out disagreement "
            f"{e['heldout_rms_before']:.3g} -> {e['heldout_rms_after']:.3g} rad/s, gain {e['heldout_gain']:.0%}, "
            f"z {e['heldout_z']:.1f}): a latency one ECU has and the other has not")
