"""The learning kernel alone (gateway.engine.learn.learn_sincos) on synthetic samples: properties over random
sensors and motions (hypothesis)."""
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.engine import learn as L

A = 4.5


def feed(offset_sin, offset_cos, gain_sin, gain_cos, quadrature, speed, wobble, revolutions, seed):
    """Samples of the sensor model (as gateway.sim.sensors), 1 kHz, for ``revolutions`` electrical
    revolutions at ``speed`` rad/s with a 14 Hz speed oscillation of ``wobble`` x speed; returns the
    kernel state and the corrected samples of the last revolution."""
    lf, li = np.zeros(L.LF_SIZE), np.zeros(L.LI_SIZE, np.int64)
    L.learn_init(lf, li)
    rng = np.random.default_rng(seed)
    n = int(revolutions * 2 * math.pi / speed * 1000) // 2 * 2
    t = np.arange(n) / 1000.0
    th = speed * t - wobble * speed / (2 * math.pi * 14) * np.cos(2 * math.pi * 14 * t)
    s = A * gain_sin * np.sin(th) + offset_sin + rng.normal(0, 0.006, n)
    c = A * gain_cos * np.cos(th + quadrature) + offset_cos + rng.normal(0, 0.006, n)
    out = np.empty((n, 2))
    for k in range(0, n, 2):
        s0, c0, s1, c1, alarm = L.learn_sincos(lf, li, t[k], s[k], c[k], s[k + 1], c[k + 1], False, math.nan, 0.0)
        out[k], out[k + 1] = (s0, c0), (s1, c1)
        assert not alarm
    last = int(2 * math.pi / speed * 1000)
    return lf, li, out[-last:]


@settings(max_examples=25)
@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.92, 1.08), st.floats(0.92, 1.08),
       st.floats(-0.08, 0.08), st.floats(8.0, 250.0), st.floats(0.0, 0.3), st.integers(0, 2 ** 31))
def test_learns_any_sensor_under_any_motion(o_s, o_c, g_s, g_c, q, speed, wobble, seed):
    lf, li, corrected = feed(o_s, o_c, g_s, g_c, q, speed, wobble, 12, seed)
    mean = 0.5 * (g_s + g_c)
    truth = (o_s, o_c, g_s / mean - 1, g_c / mean - 1, q)
    p, sigma = lf[L.LF_P:L.LF_P + 5], lf[L.LF_PS:L.LF_PS + 5]
    assert li[L.LI_REVS] >= 9 and li[L.LI_CNT + L.C_RESTARTS] == 0
    for j in range(5):
        assert 0 < sigma[j] < 0.002, (L.PARAM_NAMES[j], sigma[j])
        assert abs(p[j] - truth[j]) < 6 * sigma[j] + 1e-5, (L.PARAM_NAMES[j], p[j], truth[j], sigma[j])
    # corrected, the samples lie on a circle (to the noise): the radius spreads no more than noise would
    r = np.hypot(corrected[:, 0], corrected[:, 1])
    assert np.std(r) < 0.012, np.std(r)


@settings(max_examples=10)
@given(st.floats(-0.1, 0.1), st.floats(0.0, 0.3), st.integers(0, 2 ** 31))
def test_a_clean_sensor_gets_no_correction(o, wobble, seed):
    """Noise alone never passes the significance rule; a true offset of the same run does, above 1 mV."""
    lf, li, corrected = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, wobble, 12, seed)
    assert np.array_equal(lf[L.LF_TARGET:L.LF_TARGET + 6], [0, 0, 1, 1, 0, 1])
    lf, li, _ = feed(0.0, o, 1.0, 1.0, 0.0, 40.0, wobble, 12, seed)
    applied = lf[L.LF_TARGET + 1] != 0.0
    assert applied if abs(o) > 0.0015 else (not applied if abs(o) < 0.0008 else True)   # 1 mV +- noise
