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
         amplitude_revolution=0.0, tone_wheel=False, margin=None, harmonic3=0.0, channel_delay=0.0, ramp_to=None,
         ripple2=0.0, harmonic3_im=0.0):
    """Samples of the sensor model (as gateway.sim.sensors, P = 1), 1 kHz, for ``revolutions`` revolutions at
    ``speed`` rad/s with a 14 Hz speed oscillation of ``wobble`` x speed; with ``tone_wheel`` the true speed
    as the tone wheel's estimate, a new one every 5 ms. ``harmonic3`` (+ j ``harmonic3_im``): the 3rd
    harmonic H of ``z = c + j s += A H exp(3 j th)`` (gateway.calibration's form). ``ramp_to``: the speed rises linearly to it instead
    (over as long as ``revolutions`` take at ``speed``); ``ripple2``: a true angle ripple of that many rad at
    twice the angle (motion, not the sensor). Returns the kernel state and the samples it gave back for the
    last revolution."""
    lf, li = np.zeros(L.LF_SIZE), np.zeros(L.LI_SIZE, np.int64)
    L.learn_init(lf, li)
    li[L.LI_ENABLED] = 1
    if margin is not None:
        lf[L.LF_WORSE_MARGIN] = margin
    rng = np.random.default_rng(seed)
    n = int(revolutions * 2 * math.pi / speed * 1000) // 2 * 2
    t = np.arange(n) / 1000.0
    accel = 0.0 if ramp_to is None else (ramp_to - speed) / t[-1]

    def angle(tt):
        base = speed * tt + 0.5 * accel * tt ** 2
        return base - wobble * speed / (2 * math.pi * 14) * np.cos(2 * math.pi * 14 * tt) + ripple2 * np.sin(2 * base)

    th = angle(t)
    base_omega = speed + accel * t
    omega = base_omega * (1 + wobble * np.sin(2 * math.pi * 14 * t)
                          + 2 * ripple2 * np.cos(2 * (speed * t + 0.5 * accel * t ** 2)))
    th_c = angle(t + channel_delay) if channel_delay else th
    amp = A * (1 + amplitude_revolution * np.cos(th))
    s = amp * gain_sin * (np.sin(th) + harmonic3 * np.sin(3 * th) + harmonic3_im * np.cos(3 * th)) + offset_sin \
        + rng.normal(0, 0.006, n)
    c = amp * gain_cos * (np.cos(th_c + quadrature) + harmonic3 * np.cos(3 * th_c) - harmonic3_im * np.sin(3 * th_c)) \
        + offset_cos + rng.normal(0, 0.006, n)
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
    withdraws, and the output is what it is without learning), and with one above a 10 % wobble (this feed's
    tone wheel is up to 4 ms off the compared instant: rad/s of disagreement that is motion; a 1.6 % gain
    mismatch at 25 % withdraws for every seed, and a 16 mV offset at 123 rad/s and 12.5 % for seed 0, before the
    harmonic model too). Strong motion nearly locked to the angle (14 Hz = 11 x the revolution at 8 rad/s)
    leaks into the harmonic's angle regression: such a candidate is never proven better, so not applied."""
    lf, li, corrected = feed(o_s, o_c, g_s, g_c, q, speed, wobble, 12, seed, tone_wheel=tone_wheel)
    mean = 0.5 * (g_s + g_c)
    truth = (o_s, o_c, g_s / mean - 1, g_c / mean - 1, q)
    p, sigma = lf[L.LF_P:L.LF_P + 5], lf[L.LF_PS:L.LF_PS + 5]
    withdrawn = li[L.LI_CNT + L.C_WITHDRAWN]
    assert li[L.LI_CNT + L.C_RESTARTS] == 0
    if (tone_wheel and wobble < 0.1) or wobble < 0.05:
        assert withdrawn == 0 and li[L.LI_REVS] >= 9
    if li[L.LI_REVS] < 3:           # just withdrawn: held back, the samples go out without learning
        assert withdrawn >= 1 and li[L.LI_PROVEN] == 0
        return
    for j in range(5):
        assert 0 < sigma[j] < 0.004, (L.PARAM_NAMES[j], sigma[j])
        assert abs(p[j] - truth[j]) < 6 * sigma[j] + 1e-5, (L.PARAM_NAMES[j], p[j], truth[j], sigma[j])
    faded_in = np.array_equal(lf[L.LF_APPLIED:L.LF_APPLIED + L.NCORR], lf[L.LF_TARGET:L.LF_TARGET + L.NCORR])
    if li[L.LI_PROVEN] and li[L.LI_CNT + L.C_WITHDRAWN] == 0 and faded_in:
        # corrected, the samples lie on a circle (to the noise)
        r = np.hypot(corrected[:, 0], corrected[:, 1])
        assert np.std(r) < 0.012, np.std(r)
    if tone_wheel and wobble < 0.1:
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
    assert np.array_equal(lf[L.LF_APPLIED:L.LF_APPLIED + L.NCORR], L.IDENTITY)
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


# ---------------------------------------------------------------- 3rd harmonic and channel delay
def test_a_3rd_harmonic_is_learned_as_a_harmonic_not_as_a_gain():
    """1 % 3rd harmonic, no gain error: the ellipse sees a gain mismatch of -1 % (to first order the same
    curve); the angle regression learns the harmonic within its sigma and the correction applies it, with no
    gain correction. Without the harmonic model the gain correction would double the angle error."""
    lf, li, out = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, 0.0, 15, 1, harmonic3=0.01, tone_wheel=True)
    assert abs(lf[L.LF_P + 2] + 0.01) < 0.001                   # what the ellipse alone makes of it
    h, sigma = lf[L.LF_HP:L.LF_HP + 2], lf[L.LF_HPS:L.LF_HPS + 2]
    assert 0 < sigma[0] < 0.0005 and 0 < sigma[1] < 0.0005, sigma
    assert abs(h[0] - 0.01) < 3 * sigma[0] + 1e-4 and abs(h[1]) < 3 * sigma[1] + 1e-4, (h, sigma)
    tgt = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
    assert tgt[2] == 1.0 and tgt[3] == 1.0 and tgt[4] == 0.0         # no gain, no quadrature correction
    assert abs(tgt[L.CR_HRE] - 0.01 * A) < 0.002 and tgt[L.CR_HIM] == 0.0
    assert li[L.LI_PROVEN] == 1 and li[L.LI_CNT + L.C_WITHDRAWN] == 0
    r = np.hypot(out[:, 0], out[:, 1])
    assert np.std(r) < 0.012, np.std(r)          # corrected onto the circle (uncorrected: 0.032)


@settings(max_examples=10, deadline=None)
@given(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02), st.floats(0.97, 1.03), st.floats(-0.04, 0.04),
       st.floats(0.0, 0.1), st.floats(15.0, 200.0), st.integers(0, 2 ** 31))
def test_the_harmonic_is_told_apart_from_gain_and_quadrature(h_re, h_im, gain, q, offset, speed, seed):
    """Any complex 3rd harmonic beside any gain mismatch, quadrature and offset, at a steady speed: the
    harmonic within 5 sigma (plus the model's second-order error), and the gains and quadrature the
    correction uses are the sensor's, not the ellipse's. (Motion locked to the angle is not a sensor effect
    the angle can tell apart: test_a_harmonic_candidate_that_worsens_the_verdict_is_withdrawn.)"""
    lf, li, _ = feed(offset, 0.0, gain, 1.0, q, speed, 0.0, 14, seed, harmonic3=h_re, harmonic3_im=h_im,
                     tone_wheel=True)
    h, sigma = lf[L.LF_HP:L.LF_HP + 2], lf[L.LF_HPS:L.LF_HPS + 2]
    g_s = (gain - 1.0) / (0.5 * (gain + 1.0))     # gain_sin relative to the mean, minus gain_cos
    if li[L.LI_CNT + L.C_WITHDRAWN]:
        # only where the correction hardly matters: the sensor's angle errors cancel (gain against harmonic,
        # quadrature against its imaginary part) and the offset is small; the verdict is then a coin
        assert max(abs(0.5 * g_s + h_re), abs(h_im - 0.5 * q), offset / 4.5) < 0.005
        return
    # second order: the simulator's harmonic rides on the cosine's own angle, the kernel's after the
    # quadrature correction (an h q term), and the ellipse's gains and quadrature are first order in h
    model = 3e-4 + 2.0 * (abs(q) + abs(g_s)) * math.hypot(h_re, h_im)
    assert abs(h[0] - h_re) < 5 * sigma[0] + model and abs(h[1] - h_im) < 5 * sigma[1] + model, (h, sigma)
    tgt = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
    if li[L.LI_PROVEN] and abs(g_s) > 0.003:
        assert abs((1 / tgt[2] - 1 / tgt[3]) - g_s) < 0.0015 + 2 * model, (tgt, g_s)
    if li[L.LI_PROVEN] and abs(q) > 0.003:
        assert abs(math.asin(tgt[4]) - q) < 0.0015 + 2 * model, (tgt, q)


def test_a_channel_delay_is_learned_as_a_delay_when_the_speed_ramps():
    """50 us between the channels, the speed ramping 20 -> 250 rad/s: the quadrature follows the speed; the
    regression over revolutions gives the delay within its sigma and the correction applies it (and the
    quadrature at standstill, 0, is not). At a constant speed the delay is not observable: its sigma says so
    and the quadrature alone is corrected, as without the delay model."""
    lf, li, _ = feed(0.0, 0.0, 1.0, 1.0, 0.0, 20.0, 0.0, 30, 2, channel_delay=50e-6, ramp_to=250.0,
                     tone_wheel=True)
    q0, tau = lf[L.LF_DP:L.LF_DP + 2]
    s_q0, s_tau = lf[L.LF_DPS:L.LF_DPS + 2]
    assert 0 < s_tau < 10e-6 and abs(tau - 50e-6) < 3 * s_tau, (tau, s_tau)
    assert abs(q0) < 3 * s_q0 + 1e-4, (q0, s_q0)
    tgt = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
    assert tgt[L.CR_TAU] == tau and li[L.LI_PROVEN] == 1
    lf, li, _ = feed(0.0, 0.0, 1.0, 1.0, 0.0, 150.0, 0.0, 30, 2, channel_delay=50e-6, tone_wheel=True)
    tgt = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
    assert not abs(lf[L.LF_DP + 1]) > 3 * lf[L.LF_DPS + 1]       # NaN or not significant
    assert tgt[L.CR_TAU] == 0.0 and abs(math.asin(tgt[4]) - 150.0 * 50e-6) < 0.001


@pytest.mark.parametrize("rule", [True, False])
def test_a_harmonic_candidate_that_worsens_the_verdict_is_withdrawn(rule):
    """A clean sensor on a shaft whose true angle ripples twice per revolution (a cardan joint): the angle
    regression cannot tell that motion from a 3rd harmonic, and learns it as one. The tone wheel sees the
    true motion: the candidate makes the Sin-Cos speed disagree more, and it is withdrawn, never applied.
    With the rule off (inf) the harmonic candidate stays (never proven better, so not applied either)."""
    lf, li, _ = feed(0.0, 0.0, 1.0, 1.0, 0.0, 40.0, 0.0, 20, 1, ripple2=0.005, tone_wheel=True,
                     margin=None if rule else math.inf)
    if rule:
        assert li[L.LI_CNT + L.C_WITHDRAWN] >= 1 and li[L.LI_PROVEN] == 0
        assert np.array_equal(lf[L.LF_APPLIED:L.LF_APPLIED + L.NCORR], L.IDENTITY)
    else:
        assert li[L.LI_CNT + L.C_WITHDRAWN] == 0 and li[L.LI_CANDIDATE] == 1 and li[L.LI_PROVEN] == 0
        assert abs(lf[L.LF_HP] - 0.0025) < 0.001          # S2 = 0.005 (motion), g_e = 0: h_re = 0.0025
        assert abs(lf[L.LF_TARGET + L.CR_HRE] - 0.0025 * A) < 0.005
