"""Sin-Cos estimators (sg, sg-offline, pll, phase-fit, phase-kf): closed-form cases, streaming == batch,
the paper's Table 1, robustness (crawl, standstill, reversal, aliasing, loss of signal)."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.signal import savgol_coeffs

from gateway.estimators import (DEFAULT_SINCOS, ESTIMATORS, DualPLL, FixedLagKalman, SavitzkyGolayOffline,
                                SavitzkyGolaySinCos, UnwrappedPhaseFit, make_estimator, run_streaming)
from gateway.estimators.bounds import kalman_bcrb, phase_noise_sigma, polyfit_crb, polyfit_kernel
from gateway.estimators.phase import PhaseTracker, unwrap_phase
from gateway.estimators.pll import pll_delays
from gateway.sim import SinCosSensor, make_scenario

FS = 1000.0
A = 4.5
SINCOS = ("sg", "sg-offline", "pll", "phase-fit", "phase-kf")


def ideal(theta, amplitude=A):
    return amplitude * np.sin(theta), amplitude * np.cos(theta)


def motion(n, w0, alpha=0.0, theta0=0.3):
    """Noise-free constant-acceleration motion at 1 kHz: t, theta(t), omega(t), alpha."""
    t = np.arange(n) / FS
    return t, theta0 + w0 * t + 0.5 * alpha * t * t, lambda tt: w0 + alpha * np.asarray(tt)


def compare(a, b, rtol=1e-9, atol=1e-9):
    for k in ("t", "speed", "accel", "radius"):
        np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=atol, equal_nan=True, err_msg=k)


# ----------------------------------------------------------------------------- paper's Table 1
def test_table1_integers_from_savgol_coeffs():
    """Alcazar Vargas et al. 2021, Table 1 (5 side points, cubic), listed g_(k-10) .. g_k (oldest first).

    The 2nd-derivative column as printed is savgol_coeffs(deriv=2) * 858, i.e. the *whole* second-derivative
    kernel. savgol_coeffs(deriv=2) / 2! (the polynomial coefficient, MATLAB sgolay's column, which eq. 11
    multiplies by 2!) gives exactly half of the printed integers: eq. 11 applied to the printed column would
    double the acceleration. Both relations are asserted so the discrepancy stays documented."""
    g0 = [-36, 9, 44, 69, 84, 89, 84, 69, 44, 9, -36]
    g1 = [300, -294, -532, -503, -296, 0, 296, 503, 532, 294, -300]
    g2 = [30, 12, -2, -12, -18, -20, -18, -12, -2, 12, 30]
    c0 = savgol_coeffs(11, 3, deriv=0, use="dot") * 429
    c1 = savgol_coeffs(11, 3, deriv=1, use="dot") * 5148
    c2 = savgol_coeffs(11, 3, deriv=2, use="dot") * 858
    for c, g in ((c0, g0), (c1, g1), (c2, g2)):
        np.testing.assert_allclose(c, np.round(c), atol=1e-9)
        assert np.round(c).astype(int).tolist() == g
    half = savgol_coeffs(11, 3, deriv=2, use="dot") / math.factorial(2) * 858
    assert np.round(half).astype(int).tolist() == [v // 2 for v in g2]
    # The project's sg kernels are the physical derivatives: 1st row / dt, 2nd row / dt^2.
    k = SavitzkyGolaySinCos(side_points=5, order=3).kernels
    np.testing.assert_allclose(k[1] * 5148 / FS, g1, atol=1e-9)
    np.testing.assert_allclose(k[2] * 858 / FS ** 2, g2, atol=1e-9)


@pytest.mark.parametrize("window,order,lag,deriv", [(11, 2, 5, 1), (11, 3, 5, 2), (17, 3, 5, 2), (21, 2, 3, 1),
                                                    (9, 4, 0, 1), (41, 3, 20, 2)])
def test_polyfit_kernel_is_savgol_at_integer_lags(window, order, lag, deriv):
    ref = savgol_coeffs(window, order, deriv=deriv, delta=1e-3, pos=window - 1 - lag, use="dot")
    np.testing.assert_allclose(polyfit_kernel(window, order, lag, deriv, 1e-3), ref, rtol=1e-8, atol=1e-6)


def test_crb_values_and_the_hint():
    sigma = phase_noise_sigma()
    assert sigma == pytest.approx(math.sqrt(0.006 ** 2 + 0.0025 ** 2 / 12) / 4.5)
    # "a fit of the right order over 11 samples with 6 mV on 4.5 V has speed RMSE ~0.13 rad/s"
    assert polyfit_crb(11, 1, 5, 1, 1e-3, sigma) == pytest.approx(0.128, abs=0.002)
    # closed form of the centred linear fit: sigma / dt * sqrt(12 / (L (L^2 - 1)))
    assert polyfit_crb(11, 2, 5, 1, 1e-3, sigma) == pytest.approx(sigma * 1e3 * math.sqrt(12 / (11 * 120)))
    assert polyfit_crb(11, 1, 5, 1, 1e-3, sigma, periods=4) == pytest.approx(polyfit_crb(11, 1, 5, 1, 1e-3, sigma) / 4)
    sv, sa = kalman_bcrb(1e7, 5, 1e-3, sigma)
    sv0, sa0 = kalman_bcrb(1e7, 0, 1e-3, sigma)
    assert 0 < sv < sv0 and 0 < sa < sa0          # smoothing (lag) only helps


# ----------------------------------------------------------------------------- closed-form cases
@pytest.mark.parametrize("name", ["phase-fit", "phase-kf"])
@pytest.mark.parametrize("w0,alpha", [(0.0, 0.0), (0.1, 0.0), (60.0, 0.0), (400.0, 0.0), (100.0, -100.0),
                                      (5.0, -20.0), (-3.0, 40.0)])
def test_phase_estimators_exact_on_constant_acceleration(name, w0, alpha):
    """Speed and acceleration exact at Estimate.t for any constant acceleration, through zero included
    (5 - 20 t and -3 + 40 t reverse within the record)."""
    t, th, w = motion(600, w0, alpha)
    s, c = ideal(th)
    out = ESTIMATORS[name].batch(t, s, c)
    ok = np.isfinite(out["speed"])
    assert ok.sum() > 500
    np.testing.assert_allclose(out["speed"][ok], w(out["t"][ok]), atol=2e-6)
    oka = np.isfinite(out["accel"])          # phase-fit: from its own (longer) window on
    assert oka.sum() > 500 and not (oka & ~ok).any()
    np.testing.assert_allclose(out["accel"][oka], alpha, atol=2e-3)
    np.testing.assert_allclose(out["radius"][ok], A, rtol=1e-12)
    np.testing.assert_allclose(out["t"][ok], t[ok] - 0.005, atol=1e-15)


@pytest.mark.parametrize("delay", [0.0, 0.002, 0.0032, 0.0075, 0.020])
def test_phase_fit_any_delay_is_unbiased_for_constant_acceleration(delay):
    t, th, w = motion(400, 80.0, -150.0)
    s, c = ideal(th)
    for name in ("phase-fit", "phase-kf"):
        est = ESTIMATORS[name](delay=delay)
        assert est.delay_s == pytest.approx(delay)
        out = run_streaming(est, t, s, c)
        ok = np.isfinite(out["speed"])
        np.testing.assert_allclose(out["t"][ok], t[ok] - delay, atol=1e-12)
        np.testing.assert_allclose(out["speed"][ok], w(out["t"][ok]), atol=1e-5)
        oka = np.isfinite(out["accel"])      # phase-fit: from its own (longer) window on
        assert oka.sum() > 300
        np.testing.assert_allclose(out["accel"][oka], -150.0, atol=5e-3)


def test_phase_fit_high_electrical_speed_unwraps_where_plain_unwrap_cannot():
    """P = 16 at 300 rad/s: 4.8 rad of electrical angle per sample (> pi). Spin-up from rest at
    2000 rad/s^2, then constant; the speed-aided unwrapping keeps count, np.unwrap does not."""
    P = 16
    t = np.arange(400) / FS
    w = np.minimum(2000.0 * t, 300.0)
    theta = np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) / FS)))
    s, c = ideal(P * theta)
    out = UnwrappedPhaseFit.batch(t, s, c, periods=P)
    late = t > 0.25
    np.testing.assert_allclose(out["speed"][late], 300.0, atol=1e-6)
    naive = np.gradient(np.unwrap(np.arctan2(s, c)), 1 / FS) / P
    assert np.max(np.abs(naive[late] - 300.0)) > 50.0           # aliased: the unaided unwrap is wrong
    ph, _ = unwrap_phase(s, c)
    np.testing.assert_allclose(np.diff(ph[late]), P * 300.0 / FS, atol=1e-9)


@pytest.mark.parametrize("w0,alpha", [(30.0, 0.0), (10.0, -20.0)])
def test_sg_closed_form_constant_speed_and_reversal(w0, alpha):
    """Constant speed, and 10 - 20 t through zero at 0.5 s. A cubic on a slow sinusoid: exact to the
    (tiny) bending error at these speeds; eq. 8 gives the acceleration."""
    t, th, w = motion(1000, w0, alpha)
    s, c = ideal(th)
    for name in ("sg", "sg-offline"):
        out = ESTIMATORS[name].batch(t, s, c)
        ok = np.isfinite(out["speed"])
        np.testing.assert_allclose(out["speed"][ok], w(out["t"][ok]), atol=0.02 if w0 == 30 else 2e-3)
        np.testing.assert_allclose(out["accel"][ok], alpha, atol=0.5)


def test_sg_offline_zero_delay_alignment():
    t, th, w = motion(500, 10.0, -20.0)
    s, c = ideal(th)
    est = SavitzkyGolayOffline()
    assert est.delay_s == pytest.approx(0.015) and est.warmup_samples == 31
    st_ = SavitzkyGolayOffline.batch(t, s, c)
    off = SavitzkyGolayOffline.offline(t, s, c)
    np.testing.assert_array_equal(off["t"], t)                                  # zero delay: row i is t[i]
    assert np.isnan(off["speed"][:15]).all() and np.isnan(off["speed"][-15:]).all()
    # the streaming form emits the same value 15 samples later, stamped with the centre
    np.testing.assert_allclose(st_["speed"][30:], off["speed"][15:-15], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(st_["t"][30:], off["t"][15:-15], atol=1e-12)
    np.testing.assert_allclose(off["speed"][15:-15], w(t[15:-15]), atol=1e-2)


def test_pll_declared_delays_match_the_linearised_loop():
    p = DualPLL()
    # loop 1 is a first-order loop of gain Kp1 A (Ki1 negligible): w lags by 1/(Kp1 A) - dt/2
    assert p.delay_s == pytest.approx(1 / (60 * 4.5) - 0.0005, abs=2e-5)
    assert 0.004 < p.accel_delay_s < 0.006
    assert pll_delays(60, 0.1, 400, 0.1, 0.005, 1e-3, 1.0, freq=0.2)[0] == pytest.approx(1 / 60 - 0.0005, abs=2e-4)
    with pytest.raises(ValueError, match="unstable"):
        DualPLL(kp1=600.0)


@pytest.mark.parametrize("w0,alpha", [(50.0, 0.0), (60.0, -100.0), (5.0, -20.0)])
def test_pll_tracks_constant_speed_and_acceleration(w0, alpha):
    t, th, w = motion(1500, w0, alpha)
    s, c = ideal(th)
    out = DualPLL.batch(t, s, c)
    late = t > 0.3
    # the sin() phase detector lowers the loop gain as the tracking error grows: a residual lag
    # error of a few hundredths of a rad/s on ramps; at constant speed it converges
    tol = 1e-3 if alpha == 0 else 0.06
    np.testing.assert_allclose(out["speed"][late], w(out["t"][late]), atol=tol)
    np.testing.assert_allclose(out["accel"][late], alpha, atol=0.5 + 1e-3 * abs(alpha))


def test_pll_cannot_follow_faster_than_its_loop_gain():
    """Documented limitation of the published gains: the first loop is type 1 in practice (Ki1 tiny),
    so it can only track |w| < Kp1 A = 270 rad/s electrical; at 400 rad/s it slips cycles."""
    t, th, _ = motion(2000, 400.0)
    s, c = ideal(th)
    out = DualPLL.batch(t, s, c)
    assert abs(np.nanmean(out["speed"][t > 0.5]) - 400.0) > 50.0


# ----------------------------------------------------------------------------- noise, crawl, standstill
def noisy(name_or_speed, seed=1, duration=3.0, **sensor):
    if isinstance(name_or_speed, str):
        sc = make_scenario(name_or_speed, duration)
    else:
        sc = make_scenario("constant", duration, speed=name_or_speed)
    m = sc.wheels["FL"]
    t = np.arange(int(sc.duration * FS)) / FS
    rs, rc, _ = SinCosSensor(**sensor).sample(m, t, np.random.default_rng(seed))
    return m, t, rs * 0.0025, rc * 0.0025


def rmse(m, out, skip=0.1):
    ok = np.isfinite(out["speed"]) & (out["t"] > skip)
    return float(np.sqrt(np.mean((out["speed"][ok] - m.at(out["t"][ok])[1]) ** 2)))


@pytest.mark.parametrize("speed", [0.0, 0.1, 230.0])
def test_default_noise_floor_at_standstill_crawl_and_speed(speed):
    m, t, s, c = noisy(speed)
    out = ESTIMATORS[DEFAULT_SINCOS].batch(t, s, c)
    bound = polyfit_crb(11, 2, 5, 1, 1e-3, phase_noise_sigma())
    assert rmse(m, out) < 1.15 * bound
    assert abs(np.nanmean(out["speed"][t > 0.1] - m.at(out["t"][t > 0.1])[1])) < 0.02


def test_default_handles_the_crawl_and_reverse_scenarios():
    for scen in ("crawl", "reverse"):
        m, t, s, c = noisy(scen, duration=5.0)
        out = ESTIMATORS[DEFAULT_SINCOS].batch(t, s, c)
        assert rmse(m, out) < 0.15, scen


# ----------------------------------------------------------------------------- loss of signal
@pytest.mark.parametrize("name", SINCOS)
def test_loss_of_signal_keeps_running(name):
    """Radius collapses to ~0 for 300 ms (connector off: noise only), then returns. Nothing raises;
    the phase estimators stay finite and report the collapsed radius; all recover."""
    m, t, s, c = noisy(40.0, duration=2.0)
    rng = np.random.default_rng(9)
    gap = (t >= 0.8) & (t < 1.1)
    s, c = s.copy(), c.copy()
    s[gap] = rng.normal(0, 0.006, gap.sum())
    c[gap] = rng.normal(0, 0.006, gap.sum())
    s[(t >= 0.9) & (t < 0.95)] = 0.0
    c[(t >= 0.9) & (t < 0.95)] = 0.0            # exactly zero too: atan2(0, 0), division by r
    est = make_estimator(name, sample_rate=FS, periods=1)
    out = run_streaming(est, t, s, c)
    inside = (out["t"] > 0.85) & (out["t"] < 1.05)
    assert np.nanmax(out["radius"][inside]) < 1.0
    if name in ("phase-fit", "phase-kf"):
        assert np.isfinite(out["speed"][t > 0.1]).all() and np.isfinite(out["accel"][t > 0.1]).all()
        assert np.max(np.abs(out["speed"][inside])) < 500.0
    after = out["t"] > 1.3
    assert rmse(m, {k: v[after] for k, v in out.items()}, skip=1.3) < 1.0


def test_phase_tracker_coasts_on_low_radius():
    tr = PhaseTracker(min_radius=0.2)
    for k in range(20):
        tr.push(A * math.sin(0.1 * k), A * math.cos(0.1 * k))
    before, step = tr.phase, tr.step
    assert step == pytest.approx(0.1, abs=1e-3)
    ph, r = tr.push(0.0, 0.0)
    assert r == 0.0 and ph == pytest.approx(before + step)


# ----------------------------------------------------------------------------- streaming == batch
def random_signal(data, n):
    """A short random walk of the phase (random speed and acceleration changes), random amplitude, noise."""
    w0 = data.draw(st.floats(-300, 300))
    jerk = data.draw(st.floats(0, 5e5))
    amp = data.draw(st.floats(0.05, 5.0))
    noise = data.draw(st.floats(0, 0.05))
    seed = data.draw(st.integers(0, 2 ** 31))
    rng = np.random.default_rng(seed)
    a = np.cumsum(rng.normal(0, jerk * 1e-3, n))
    w = w0 + np.cumsum(a) * 1e-3
    th = np.cumsum(w) * 1e-3 + rng.uniform(-np.pi, np.pi)
    s = amp * np.sin(th) + rng.normal(0, noise, n)
    c = amp * np.cos(th) + rng.normal(0, noise, n)
    if data.draw(st.booleans()):
        k = data.draw(st.integers(0, n - 1))
        s[k:k + 7] = 0.0
        c[k:k + 7] = 0.0
    return np.arange(n) / FS + data.draw(st.floats(0, 100)), s, c


SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(st.data())
def test_phase_fit_streaming_equals_batch(data):
    params = dict(delay=data.draw(st.floats(0.0, 0.02)), periods=data.draw(st.integers(1, 4)),
                  speed_order=data.draw(st.integers(1, 3)), accel_order=data.draw(st.integers(2, 4)))
    if data.draw(st.booleans()):
        params["speed_window"] = data.draw(st.floats(0.004, 0.04))
    t, s, c = random_signal(data, data.draw(st.integers(1, 120)))
    compare(UnwrappedPhaseFit.batch(t, s, c, **params), run_streaming(UnwrappedPhaseFit(**params), t, s, c))


@SETTINGS
@given(st.data())
def test_phase_kf_streaming_equals_batch(data):
    params = dict(delay=data.draw(st.floats(0.0, 0.02)), periods=data.draw(st.integers(1, 4)),
                  q=data.draw(st.floats(1e4, 1e9)))
    t, s, c = random_signal(data, data.draw(st.integers(1, 120)))
    compare(FixedLagKalman.batch(t, s, c, **params), run_streaming(FixedLagKalman(**params), t, s, c))


@settings(max_examples=10, deadline=None)
@given(st.data())
def test_pll_and_sg_offline_streaming_equal_batch(data):
    t, s, c = random_signal(data, data.draw(st.integers(1, 120)))
    kp1 = data.draw(st.floats(10, 150))
    compare(DualPLL.batch(t, s, c, kp1=kp1), run_streaming(DualPLL(kp1=kp1), t, s, c))
    sp = data.draw(st.integers(3, 15))
    compare(SavitzkyGolayOffline.batch(t, s, c, side_points=sp),
            run_streaming(SavitzkyGolayOffline(side_points=sp), t, s, c))


@pytest.mark.parametrize("name", SINCOS)
def test_streaming_equals_batch_on_the_abs_manoeuvre(name):
    m, t, s, c = noisy("abs", seed=4, duration=1.6, periods=2)
    cls = ESTIMATORS[name]
    compare(cls.batch(t, s, c, periods=2), run_streaming(cls(periods=2), t, s, c))


# ----------------------------------------------------------------------------- registry
def test_registry_and_default():
    assert DEFAULT_SINCOS == "phase-fit"
    for name in SINCOS:
        est = make_estimator(name, sample_rate=FS, periods=2, ppr=48)   # what the pipeline passes
        assert est.sensor == "sincos" and est.periods == 2 and est.warmup_samples >= 1
        assert est.delay_s >= 0
    assert ESTIMATORS["fused"].sensor == "both"
    with pytest.raises(ValueError):
        UnwrappedPhaseFit(delay=-0.001)
    with pytest.raises(ValueError):
        UnwrappedPhaseFit(accel_order=1)
