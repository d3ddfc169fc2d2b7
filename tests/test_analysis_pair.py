"""The sensor-pair fit on its own: acceleration from a sampled speed, and the relative delay on synthetic
differences (the end-to-end case through simulated ECUs is in test_analysis_report.py)."""
import numpy as np
from hypothesis import given, settings, strategies as st

from gateway.analysis.pair import acceleration_at, relative_delay


def test_acceleration_is_exact_on_a_ramp_and_undefined_across_a_gap():
    t = np.concatenate([np.arange(0, 1, 0.001), np.arange(1.1, 2, 0.001)])
    v = 50 - 30 * t
    q = np.array([0.5, 0.996, 1.0, 1.05, 1.102, 1.2, 1.9999])
    a = acceleration_at(q, t, v)
    assert np.allclose(a[[0, 5]], -30.0)
    assert np.all(np.isnan(a[[1, 2, 3, 4, 6]]))   # span touching the gap or the end


@settings(max_examples=20, deadline=None)
@given(lag=st.floats(-0.01, 0.01), bias=st.floats(-0.5, 0.5), seed=st.integers(0, 1000))
def test_the_lag_is_recovered_within_its_sigma(lag, bias, seed):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 4, 0.01)
    a = 600 * np.sin(2 * np.pi * 3 * t) + 100 * rng.standard_normal(len(t))
    d = bias + lag * a + 0.2 * rng.standard_normal(len(t))
    half = len(t) // 2
    e = relative_delay((d[:half], a[:half]), (d[half:], a[half:]))
    got, sigma = e["params"]["sincos_lag_s"], e["uncertainty"]["sincos_lag_s"]
    assert abs(got - lag) < 5 * sigma + 1e-6
    if abs(lag) > 0.001:
        assert e["eligible"] and e["heldout_rms_after"] < e["heldout_rms_before"]
    if abs(lag) < 1e-5:
        assert not e["eligible"]


def test_no_acceleration_no_verdict():
    d = np.random.default_rng(0).standard_normal(400)
    assert relative_delay((d[:200], np.zeros(200)), (d[200:], np.zeros(200))) is None
