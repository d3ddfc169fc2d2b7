"""The sensor-pair fit on its own: acceleration from a sampled speed, and the relative delay on synthetic
speeds (the end-to-end case through simulated ECUs, analyze and replay is in test_analysis_report.py)."""
import numpy as np
from hypothesis import given, settings, strategies as st

from gateway.analysis.pair import LAG_FLOOR, acceleration_at, relative_delay


def test_acceleration_is_exact_on_a_ramp_and_undefined_across_a_gap():
    t = np.concatenate([np.arange(0, 1, 0.001), np.arange(1.1, 2, 0.001)])
    v = 50 - 30 * t
    q = np.array([0.5, 0.996, 1.0, 1.05, 1.102, 1.2, 1.9999])
    a = acceleration_at(q, t, v)
    assert np.allclose(a[[0, 5]], -30.0)
    assert np.all(np.isnan(a[[1, 2, 3, 4, 6]]))   # span touching the gap or the end


def abs_like(t):
    """Speed cycling like ABS: sawtooth-ish decelerations and recoveries, several hundred rad/s^2."""
    return 60 - 20 * t + 8 * np.sin(2 * np.pi * 6 * t) + 3 * np.sin(2 * np.pi * 17 * t + 1)


@settings(max_examples=15, deadline=None)
@given(lag=st.floats(-0.015, 0.015), bias=st.floats(-0.5, 0.5), seed=st.integers(0, 1000))
def test_the_lag_is_recovered_within_its_sigma(lag, bias, seed):
    rng = np.random.default_rng(seed)
    parts = []
    for t0 in (0.0, 1.0):
        ts = np.arange(t0, t0 + 1, 0.001)
        vs = abs_like(ts - lag) + 0.13 * rng.standard_normal(len(ts))     # Sin-Cos: lags by ``lag``
        te = np.arange(t0 + 0.003, t0 + 1, 0.01)
        ve = abs_like(te) + bias + 0.05 * rng.standard_normal(len(te))
        parts.append((te, ve, ts, vs))
    e = relative_delay(*parts)
    got, sigma = e["params"]["sincos_lag_s"], e["uncertainty"]["sincos_lag_s"]
    assert sigma >= LAG_FLOOR and abs(got - lag) < 3 * sigma
    assert abs(e["params"]["bias_rad_s"] - bias) < 0.1
    if abs(lag) > 0.001:
        assert e["eligible"] and e["heldout_rms_after"] < e["heldout_rms_before"] / 2
    if abs(lag) < 1e-4:
        assert not e["eligible"]


def test_no_acceleration_no_verdict():
    ts = np.arange(0, 2, 0.001)
    te = np.arange(0.003, 2, 0.01)
    half = (te[te < 1], np.full((te < 1).sum(), 30.0), ts[ts < 1], np.full((ts < 1).sum(), 30.0))
    rest = (te[te >= 1], np.full((te >= 1).sum(), 30.0), ts[ts >= 1], np.full((ts >= 1).sum(), 30.0))
    assert relative_delay(half, rest) is None
