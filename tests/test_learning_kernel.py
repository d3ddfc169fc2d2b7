"""The learning kernel alone (gateway.engine.learn.learn_sincos) on synthetic samples: properties over random
sensors and motions (hypothesis)."""
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
import pytest

from gateway.engine import learn as L

A = 4.5


def feed(offset_sin, offset_cos, gain_sin, gain_cos, quadrature, speed, wobble, revolutions, seed,
         amplitude_revolution=0.0, tone_wheel=False, margin=None):
    """Samples of the sensor model (as gateway.sim.sensors, P = 1), 1 kHz, for ``revolutions`` revolutions at
    ``speed`` rad/s with a 14 Hz speed oscillation of ``wobble`` x speed; with ``tone_wheel`` the true speed
    as the tone wheel's estimate, a new one every 5 ms. Returns the kernel state and the samples it gave back
    for the last revolution."""
    lf, li = np.zeros(L.LF_SIZE), np.zeros(L.LI_SIZE, np.int64)
    L.learn_init(lf, li)
    li[L.LI_ENABLED] = 1
    if margin is not None:
        lf[L.LF_WORSE_MARGIN] = margin
    rng = np.random.default_rng(seed)
    n = int(revolutions * 2 * math.pi / speed * 1000) // 2 * 2
    t = np.arange(n) / 1000.0
    th = speed * t - wobble * speed / (2 * math.pi * 14) * np.cos(2 * math.pi * 14 * t)
    omega = speed * (1 + wobble * np.sin(2 * math.pi * 14 * t))
    amp = A * (1 + amplitude_revolution * np.cos(th))
    s = amp * gain_sin * np.sin(th) + offset_sin + rng.normal(0, 0.006, n)
    c = amp * gain_cos * np.cos(th + quadrature) + offset_cos + rng.normal(0, 0.006, n)
    out = np.empty((n, 2))
    for k in range(0, n, 2):
        j = k // 5 * 5      # the tone wheel's newest estimate, of the speed 5 ms before
        en = (abs(omega[max(j - 5, 0)]), float(j)) if tone_wheel else (math.nan, 0.0)
        s0, c0, s1, c1, alarm = L.learn_sincos(lf, li, t[k], s[k], c[k], s[k + 1], c[k + 1], False, *en)
        out[k], out[k + 1] = (s0, c0), (s1, c1)
        assert not alarm
    last = int(2 * math.pi / speed * 1000)
    return lf, li, out[-last:]


@settings(max_examples=25)
@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.92, 1.08), st.floats(0.92, 1.08),
       st.floats(-0.08, 0.08), st.floats(8.0, 250.0), st.floats(0.0, 0.3), st.booleans(), st.integers(0, 2 ** 31))
def test_learns_any_sensor_under_any_motion(o_s, o_c, g_s, g_c, q, speed, wobble, tone_wheel, seed):
    """Learned within 6 sigma whatever the motion. The verdict may hold back under strong motion without a
    tone wheel (a 14 Hz wobble of 30 % can look like the ripple a correction removes or adds: it then
    withdraws, and the output is what it is without learning), never with one."""
    lf, li, corrected = feed(o_s, o_c, g_s, g_c, q, speed, wobble, 12, seed, tone_wheel=tone_wheel)
    mean = 0.5 * (g_s + g_c)
    truth = (o_s, o_c, g_s / mean - 1, g_c / mean - 1, q)
    p, sigma = lf[L.LF_P:L.LF_P + 5], lf[L.LF_PS:L.LF_PS + 5]
    withdrawn = li[L.LI_CNT + L.C_WITHDRAWN]
    assert li[L.LI_CNT + L.C_RESTARTS] == 0
    if tone_wheel or wobble < 0.05:
        assert withdrawn == 0 and li[L.LI_REVS] >= 9
    if li[L.LI_REVS] < 3:           # just withdrawn: held back, the samples go out without learning
        assert withdrawn >= 1 and li[L.LI_PROVEN] == 0
        return
    for j in range(5):
        assert 0 < sigma[j] < 0.004, (L.PARAM_NAMES[j], sigma[j])
        assert abs(p[j] - truth[j]) < 6 * sigma[j] + 1e-5, (L.PARAM_NAMES[j], p[j], truth[j], sigma[j])
    if li[L.LI_PROVEN] and li[L.LI_CNT + L.C_WITHDRAWN] == 0:
        # corrected, the samples lie on a circle (to the noise)
        r = np.hypot(corrected[:, 0], corrected[:, 1])
        assert np.std(r) < 0.012, np.std(r)
    if tone_wheel:
        assert li[L.LI_PROVEN] or max(abs(o_s), abs(o_c), abs(g_s - g_c), abs(q)) < 0.002


@settings(max_examples=10)
@given(st.floats(-0.1, 0.1), st.floats(0.0, 0.3), st.integers(0, 2 ** 31))
def test_a_clean_sensor_gets_no_correction(o, wobble, seed):
    """Noise alone never passes the significance rule; a true offset of the same run does, above 1 mV."""
    lf, li, corrected = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, wobble, 12, seed)
    assert np.array_equal(lf[L.LF_TARGET:L.LF_TARGET + 6], [0, 0, 1, 1, 0, 1])
    lf, li, _ = feed(0.0, o, 1.0, 1.0, 0.0, 40.0, wobble, 12, seed)
    applied = lf[L.LF_TARGET + 1] != 0.0
    assert applied if abs(o) > 0.0015 else (not applied if abs(o) < 0.0008 else True)   # 1 mV +- noise


@pytest.mark.parametrize("tone_wheel", [False, True])
def test_a_sensor_that_is_no_ellipse_is_not_corrected(tone_wheel):
    """An eccentric magnet (amplitude 1 + 2 % cos theta, P = 1) looks like a 90 mV cosine offset to the
    ellipse fit (to first order the very curve), but its angle is exact: that correction would be wrong.
    The tone wheel, or without one the speed's smoothness, shows the candidate worse than none: withdrawn,
    never applied. With the rule off (inf), it is applied."""
    kw = dict(amplitude_revolution=0.02, tone_wheel=tone_wheel)
    lf, li, out = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, 0.0, 30, 1, **kw)
    assert abs(lf[L.LF_P + 1] - 0.09) < 0.005                      # the candidate: the fit sees an offset
    assert li[L.LI_CNT + L.C_WITHDRAWN] >= 1 and li[L.LI_CNT + L.C_COMPARED_EN] >= (2 if tone_wheel else 0)
    assert li[L.LI_PROVEN] == 0 and li[L.LI_APPLYING] == 0
    assert np.array_equal(lf[L.LF_APPLIED:L.LF_APPLIED + 6], L.IDENTITY)
    lf, li, _ = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, 0.0, 30, 1, **kw, margin=math.inf)
    assert li[L.LI_CNT + L.C_WITHDRAWN] == 0


def test_a_candidate_is_applied_only_once_proven():
    """The first revolutions learn a candidate; the output is unchanged until it has been better than none
    for PROVE_REVS revolutions, then it fades in."""
    lf, li = np.zeros(L.LF_SIZE), np.zeros(L.LI_SIZE, np.int64)
    L.learn_init(lf, li)
    li[L.LI_ENABLED] = 1
    speed, n = 40.0, 2000
    t = np.arange(n) / 1000.0
    th = speed * t
    s, c = A * np.sin(th) + 0.08, A * np.cos(th)
    first_changed = None
    proven_at = None
    for k in range(0, n, 2):
        s0, c0, s1, c1, _ = L.learn_sincos(lf, li, t[k], s[k], c[k], s[k + 1], c[k + 1], False, math.nan, 0.0)
        if first_changed is None and (s0 != s[k] or s1 != s[k + 1]):
            first_changed = t[k]
        if proven_at is None and li[L.LI_PROVEN]:
            proven_at = t[k]
    rev = 2 * math.pi / speed
    assert proven_at is not None and first_changed is not None
    assert first_changed >= proven_at >= (L.MIN_REVS + L.PROVE_REVS) * rev - 0.01
