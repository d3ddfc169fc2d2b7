"""Sin-Cos kernels (docs/engine.md): the njit kernels are the estimators, the WHEEL_DIAG ellipse fit and
the Sin-Cos calibration. Streaming through the class == the njit batch driver == the engine's dispatchers,
with resets and radius dropouts; the compiled code == the same source interpreted (NUMBA_DISABLE_JIT=1);
the exact IEEE remainder numba lacks."""
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.calibration import SinCosCorrection, build_sincos_correction, correct_sincos, scale_sincos_estimate
from gateway.estimators import ESTIMATORS
from gateway.estimators.dispatch_sincos import (sincos_estimate, sincos_kernel_state, sincos_push,
                                                sincos_reset)
from gateway.estimators.kinds import EST_SIZE
from gateway.estimators.kalman import build_phase_kf
from gateway.estimators.phase import build_phase_fit, remainder_2pi
from gateway.estimators.pll import build_pll
from gateway.estimators.savgol import build_sg
from gateway.sim import SinCosSensor, make_scenario
from gateway.sincos_model import (MODEL_FIELDS, MODEL_SIZE, WORK_SIZE, ellipse_fit_kernel, ellipse_fit_ring,
                                  fit_sincos_ellipse)

FS = 1000.0
ROOT = Path(__file__).resolve().parents[1]
# (registry name, parameters): every Sin-Cos kernel, and a non-default configuration of each
KERNELS = [("phase-fit", {}), ("phase-fit", {"delay": 0.0032, "periods": 3, "speed_order": 1}),
           ("phase-fit", {"delay": 0.0, "accel_window": 0.02, "min_radius": 0.5}),
           ("sg", {}), ("sg", {"side_points": 7, "order": 4, "periods": 2}), ("sg-offline", {}),
           ("pll", {}), ("pll", {"kp1": 100.0, "normalize": True, "periods": 2}),
           ("phase-kf", {}), ("phase-kf", {"delay": 0.0075, "q": 1e9, "periods": 2}),
           ("phase-kf", {"delay": 0.0, "init_samples": 5, "min_radius": 0.5})]
SETTINGS = settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def random_signal(data, n):
    """Random-walk phase (speed, jerk), random amplitude and noise, optional radius dropouts."""
    w0 = data.draw(st.floats(-400, 400))
    jerk = data.draw(st.floats(0, 5e5))
    amp = data.draw(st.floats(0.05, 5.0))
    noise = data.draw(st.floats(0, 0.05))
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 31)))
    a = np.cumsum(rng.normal(0, jerk * 1e-3, n))
    th = np.cumsum(w0 + np.cumsum(a) * 1e-3) * 1e-3 + rng.uniform(-np.pi, np.pi)
    s = amp * np.sin(th) + rng.normal(0, noise, n)
    c = amp * np.cos(th) + rng.normal(0, noise, n)
    for _ in range(data.draw(st.integers(0, 2))):     # dropouts: exact zeros or noise only
        k = data.draw(st.integers(0, max(n - 1, 0)))
        m = data.draw(st.integers(1, 30))
        z = data.draw(st.booleans())
        s[k:k + m] = 0.0 if z else rng.normal(0, 0.01, len(s[k:k + m]))
        c[k:k + m] = 0.0 if z else rng.normal(0, 0.01, len(c[k:k + m]))
    return np.arange(n) / FS + data.draw(st.floats(0, 100)), s, c


def rows_of(est_out: dict) -> np.ndarray:
    return np.column_stack([est_out[k] for k in ("t", "speed", "accel", "radius")])


def stream(est, t, s, c, resets=()):
    """The class streaming, alternating push+estimate and update, with resets before given samples."""
    out = np.full((len(t), 4), np.nan)
    for k in range(len(t)):
        if k in resets:
            est.reset()
        if k % 3 == 0:
            est.push(t[k], s[k], c[k])
            e = est.estimate()
        else:
            e = est.update(t[k], s[k], c[k])
        if e is not None:
            assert e.source == "sincos" and e.stale is False
            out[k] = (e.t, e.speed, e.accel, e.radius)
    return out


@pytest.mark.parametrize("name,params", KERNELS)
@SETTINGS
@given(data=st.data())
def test_streaming_equals_batch_with_resets_and_dropouts(name, params, data):
    cls = ESTIMATORS[name]
    n = data.draw(st.integers(1, 160))
    t, s, c = random_signal(data, n)
    resets = sorted(set(data.draw(st.lists(st.integers(1, max(n - 1, 1)), max_size=2))))
    got = stream(cls(**params), t, s, c, resets)
    # after a reset the estimator is a fresh one: batch each segment separately
    want = np.full((n, 4), np.nan)
    for a, b in zip([0, *resets], [*resets, n]):
        want[a:b] = rows_of(cls.batch(t[a:b], s[a:b], c[a:b], **params))
    np.testing.assert_array_equal(got, want)
    if name.startswith("phase"):      # the phase methods coast through dropouts: never NaN once warm
        est = cls(**params)
        accel_from = max(getattr(est, "accel_len", 0), est.warmup_samples)   # phase-fit: its own, longer window
        for a, b in zip([0, *resets], [*resets, n]):
            seg = want[a:b]
            assert np.isfinite(seg[~np.isnan(seg[:, 0])][:, [0, 1, 3]]).all()
            assert np.isfinite(seg[accel_from:, 2]).all()


@pytest.mark.parametrize("name,params", KERNELS)
def test_engine_dispatchers_step_the_same_state(name, params):
    """What the wheel step does - sincos_push/sincos_estimate/sincos_reset on (kind, f, i) - gives the
    class's numbers, and the arrays are the class's own state (stepped in place)."""
    rng = np.random.default_rng(1)
    n = 300
    th = np.cumsum(np.linspace(50.0, -30.0, n)) / FS
    s, c = 4.5 * np.sin(th) + rng.normal(0, 0.006, n), 4.5 * np.cos(th) + rng.normal(0, 0.006, n)
    t = np.arange(n) / FS
    ref = ESTIMATORS[name](**params)
    est = ESTIMATORS[name](**params)
    kind, f, i = sincos_kernel_state(est)
    out = np.empty(EST_SIZE)
    for k in range(n):
        if k == 170:
            sincos_reset(kind, f, i)
            ref.reset()
        sincos_push(kind, f, i, t[k], s[k], c[k])
        e = ref.update(t[k], s[k], c[k])
        ok = sincos_estimate(kind, f, i, out)
        assert ok == (e is not None)
        if ok:
            np.testing.assert_array_equal(out[:4], (e.t, e.speed, e.accel, e.radius))   # NaN accel while it warms
    assert str(est.estimate()) == str(ref.estimate())      # the class sees what the dispatchers did
    with pytest.raises(TypeError):
        sincos_kernel_state(object())


_INTERPRETED = """
import sys, numpy as np
from gateway.calibration import SinCosCorrection, build_sincos_correction, correct_sincos, scale_sincos_estimate
from gateway.estimators import ESTIMATORS
from gateway.estimators.phase import remainder_2pi
spec = eval(sys.argv[1]); d = np.load(sys.argv[2])
res = {f"{k}": np.column_stack([ESTIMATORS[n].batch(d["t"], d["s"], d["c"], **p)[x]
                                for x in ("t", "speed", "accel", "radius")]) for k, (n, p) in enumerate(spec)}
res["rem"] = np.array([remainder_2pi(x) for x in d["x"]])
from gateway.sincos_model import fit_sincos_ellipse
from gateway.calibration import SinCosCorrection
res["corr"] = np.column_stack(SinCosCorrection(**eval(sys.argv[4])).apply_arrays(d["s"], d["c"]))
res["ellipse"] = np.array([list(fit_sincos_ellipse(d["s"][k:k + 100], d["c"][k:k + 100]).values())
                           for k in range(0, len(d["s"]) - 100, 50)])
np.savez(sys.argv[3], **res)
"""


def test_compiled_equals_interpreted(tmp_path):
    """NUMBA_DISABLE_JIT=1 runs the very same source as Python: identical numbers on an ABS-like record."""
    rng = np.random.default_rng(3)
    n = 1500
    w = 60.0 + 40.0 * np.sign(np.sin(2 * np.pi * 4 * np.arange(n) / FS))
    th = np.cumsum(w) / FS
    s, c = 4.5 * np.sin(th) + rng.normal(0, 0.006, n), 4.5 * np.cos(th) + rng.normal(0, 0.006, n)
    s[600:640] = c[600:640] = 0.0
    x = np.concatenate([rng.normal(0, 1e3, 200), np.arange(-7, 8) * math.pi, [1e17, -3e-300, 0.0]])
    np.savez(tmp_path / "in.npz", t=np.arange(n) / FS, s=s, c=c, x=x)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    subprocess.run([sys.executable, "-c", _INTERPRETED, repr(KERNELS), str(tmp_path / "in.npz"),
                    str(tmp_path / "out.npz"), repr(CORRECTIONS[3])], check=True, env=env, cwd=ROOT)
    got = np.load(tmp_path / "out.npz")
    for k, (name, params) in enumerate(KERNELS):
        jit = rows_of(ESTIMATORS[name].batch(np.arange(n) / FS, s, c, **params))
        np.testing.assert_array_equal(got[str(k)], jit, err_msg=name)
    np.testing.assert_array_equal(got["rem"], [remainder_2pi(v) for v in x])
    ell = [list(fit_sincos_ellipse(s[k:k + 100], c[k:k + 100]).values()) for k in range(0, n - 100, 50)]
    np.testing.assert_array_equal(got["ellipse"], ell)
    assert np.isfinite(got["ellipse"]).all(axis=1).sum() > 10     # the full fit was exercised
    np.testing.assert_array_equal(got["corr"], np.column_stack(SinCosCorrection(**CORRECTIONS[3]).apply_arrays(s, c)))


@given(st.floats(-1e12, 1e12) | st.integers(-10 ** 6, 10 ** 6).map(lambda k: k * math.pi))
@settings(max_examples=300, deadline=None)
def test_remainder_2pi_is_ieee_remainder(x):
    """The kernel's remainder equals math.remainder(x, 2 pi) bit for bit, ties (odd multiples of pi) included."""
    assert remainder_2pi(x) == math.remainder(x, 2 * math.pi)


@pytest.mark.parametrize("build,kw,word", [
    (build_phase_fit, {"delay": -1e-3}, "delay"), (build_phase_fit, {"periods": 0}, "periods"),
    (build_phase_fit, {"unwrap_gain": 0.0}, "unwrap_gain"), (build_phase_fit, {"min_radius": -1.0}, "min_radius"),
    (build_phase_fit, {"sample_rate": 0.0}, "sample_rate"), (build_phase_fit, {"accel_order": 1}, "accel_order"),
    (build_sg, {"order": 11}, "order"), (build_sg, {"side_points": 0}, "side_points"),
    (build_sg, {"periods": 1.5}, "periods"), (build_pll, {"kp1": 600.0}, "unstable"), (build_pll, {"tau": 0.0}, "tau"),
    (build_phase_kf, {"delay": -1.0}, "delay"), (build_phase_kf, {"init_samples": 2}, "init_samples"),
    (build_phase_kf, {"q": 0.0}, "q"), (build_phase_kf, {"min_radius": -0.1}, "min_radius")])
def test_build_validates_parameters_by_name(build, kw, word):
    with pytest.raises(ValueError, match=word):
        build(**kw)


@pytest.mark.parametrize("name,params", KERNELS)
def test_build_gives_the_state_after_reset(name, params):
    """build_<kind> returns the arrays as after reset: a used and reset estimator has the same state."""
    est = ESTIMATORS[name](**params)
    kind, f0, i0 = sincos_kernel_state(est)
    f0, i0 = f0.copy(), i0.copy()
    for k in range(80):
        est.update(k / FS, 4.5 * math.sin(0.3 * k), 4.5 * math.cos(0.3 * k))
    assert not (np.array_equal(est._f, f0) and np.array_equal(est._i, i0))
    est.reset()
    np.testing.assert_array_equal(est._f, f0)
    np.testing.assert_array_equal(est._i, i0)
    assert kind == type(est).kind and est.estimate() is None


# ----------------------------------------------------------------------------- the online ellipse fit
def imperfect(q=0.02, speed=100.0, n=1000, seed=1, **kw):
    m = make_scenario("constant", n / FS, speed=speed).wheels["FL"]
    sensor = dict(offset_sin=0.05, offset_cos=-0.03, gain_sin=1.02, gain_cos=0.99, quadrature=q)
    rs, rc, _ = SinCosSensor(**dict(sensor, **kw)).sample(m, np.arange(n) / FS, np.random.default_rng(seed))
    return rs * 0.0025, rc * 0.0025


@pytest.mark.parametrize("q", [0.02, -0.02, 0.0])
def test_ellipse_fit_recovers_the_sensor_imperfections(q):
    """Offsets, the gain imbalance and the quadrature error of a simulated sensor, from 100 samples
    (6 mV noise): GainSin - GainCos = 100 (1.02 - 0.99) / 1.005 %, quadrature = q."""
    s, c = imperfect(q)
    d = fit_sincos_ellipse(s[300:400], c[300:400])
    assert d["OffsetSin"] == pytest.approx(0.05, abs=2e-3) and d["OffsetCos"] == pytest.approx(-0.03, abs=2e-3)
    assert d["GainSin"] - d["GainCos"] == pytest.approx(100 * 0.03 / 1.005, abs=0.05)
    assert d["Amplitude"] == pytest.approx(4.5 * 1.005, rel=2e-3)
    assert d["QuadratureError"] == pytest.approx(math.degrees(q), abs=0.06)
    assert 4.0 < d["ResidualRms"] < 8.0           # mV: the 6 mV noise (and the 2.5 mV ADC step), not the ellipse


def test_ellipse_fit_equals_a_least_squares_conic():
    """The kernel's normal equations and elimination give numpy's least-squares conic: its centre."""
    s, c = imperfect(0.03, noise=0.02)
    x, y = c[100:200], s[100:200]
    sc = np.hypot(x, y).mean()
    m = np.column_stack([(x / sc) ** 2, x * y / sc ** 2, (y / sc) ** 2, x / sc, y / sc])
    a, b, cc, d, e = np.linalg.lstsq(m, np.ones(len(x)), rcond=None)[0]
    det = 4 * a * cc - b * b
    got = fit_sincos_ellipse(y, x)
    assert got["OffsetCos"] == pytest.approx((b * e - 2 * cc * d) / det * sc, abs=1e-10)
    assert got["OffsetSin"] == pytest.approx((b * d - 2 * a * e) / det * sc, abs=1e-10)
    assert got["QuadratureError"] == pytest.approx(math.degrees(math.asin(b / (2 * math.sqrt(a * cc)))), abs=1e-9)


def test_ellipse_fit_over_a_ring_is_the_fit_in_time_order():
    s, c = imperfect()
    ring_s, ring_c = np.roll(s[:100], 37), np.roll(c[:100], 37)   # oldest sample at index 37
    a, b = np.empty(MODEL_SIZE), np.empty(MODEL_SIZE)
    work = np.full(WORK_SIZE, np.nan)           # the caller's storage, whatever it held before
    ellipse_fit_ring(ring_s, ring_c, 37, 100, a, work)
    ellipse_fit_kernel(s[:100], c[:100], b)
    np.testing.assert_array_equal(a, b)
    ellipse_fit_ring(ring_s, ring_c, 37 + 95, 5, a, work)         # a partly filled ring: too few samples
    assert np.isnan(a).all()


def test_ellipse_fit_reports_only_the_radius_when_it_cannot_fit():
    s, c = imperfect(speed=5.0)                   # 100 samples sweep 0.5 rad: no ellipse
    d = fit_sincos_ellipse(s[:100], c[:100])
    assert d["Amplitude"] == pytest.approx(np.hypot(s[:100], c[:100]).mean())
    assert math.isfinite(d["ResidualRms"])
    assert all(math.isnan(d[k]) for k in MODEL_FIELDS[1:6])
    z = fit_sincos_ellipse(np.zeros(100), np.zeros(100))          # a lost signal: radius 0, nothing raised
    assert z["Amplitude"] == 0.0 and math.isnan(z["OffsetSin"])
    assert all(math.isnan(v) for v in fit_sincos_ellipse(s[:7], c[:7]).values())
    rng = np.random.default_rng(0)                # noise only: covers the circle, mean radius < 0.1 V
    assert math.isnan(fit_sincos_ellipse(rng.normal(0, 0.01, 100), rng.normal(0, 0.01, 100))["OffsetSin"])
    with pytest.raises(ValueError, match="same length"):
        fit_sincos_ellipse(s[:10], c[:9])


# ----------------------------------------------------------------------------- the Sin-Cos calibration kernel
CORRECTIONS = [dict(offset_sin=0.05, offset_cos=-0.02, gain_ratio=1.03, quadrature=0.02),
               dict(channel_delay=2e-4, quadrature=-0.01, gain_ratio=0.98),
               dict(offset_cos=0.01, harmonics=[(3, 0.01, -0.004), (-1, 0.002, 0.001), (2, 0.0, 0.0)]),
               dict(offset_sin=0.02, channel_delay=-3e-4, harmonics=[(3, 0.01, 0.002)], clock_ppm=120.0)]


@pytest.mark.parametrize("kw", CORRECTIONS)
@SETTINGS
@given(data=st.data())
def test_correction_streaming_equals_arrays_with_segments(kw, data):
    """apply (per frame, the streaming form) and apply_arrays (one njit loop) are one kernel: equal to the
    bit, the delay's speed tracker restarting at each new segment as a reset does in the streaming form."""
    n = 2 * data.draw(st.integers(1, 150))
    t, s, c = random_signal(data, n)
    cuts = sorted(set(2 * k for k in data.draw(st.lists(st.integers(1, n // 2 - 1), max_size=2)))) if n > 2 else []
    seg = np.zeros(n, np.int64)
    for k in cuts:
        seg[k:] += 1
    corr = SinCosCorrection(**kw)
    got = np.empty((n, 2))
    for k in range(0, n, 2):
        if k in cuts:
            corr.reset()
        got[k, 0], got[k, 1], got[k + 1, 0], got[k + 1, 1] = corr.apply(s[k], c[k], s[k + 1], c[k + 1])
    want = np.column_stack(SinCosCorrection(**kw).apply_arrays(s, c, seg))
    np.testing.assert_array_equal(got, want)


def test_correction_kernel_state_identity_and_engine_use():
    """build_sincos_correction(None) and an identity correction change nothing; correct_sincos on the built
    state is what apply does; the clock factor scales speed by k and acceleration by k^2."""
    rng = np.random.default_rng(5)
    s, c = rng.normal(0, 3, 50), rng.normal(0, 3, 50)
    for corr in (None, SinCosCorrection()):
        f, i = build_sincos_correction(corr)
        assert all(correct_sincos(f, i, a, b) == (a, b) for a, b in zip(s, c))
    kw = CORRECTIONS[3]
    f, i = build_sincos_correction(SinCosCorrection(**kw))
    ref = SinCosCorrection(**kw)
    for k in range(0, 50, 2):
        mine = correct_sincos(f, i, s[k], c[k]) + correct_sincos(f, i, s[k + 1], c[k + 1])
        assert mine == ref.apply(s[k], c[k], s[k + 1], c[k + 1])
    out = np.array([1.0, 100.0, -50.0, 4.5, 0.0])
    scale_sincos_estimate(f, i, out)
    k = 1 + 120e-6
    assert out.tolist() == [1.0, 100.0 * k, -50.0 * k * k, 4.5, 0.0]


def test_correction_undoes_a_delayed_cosine_channel():
    """The delay correction (tracked speed x channel_delay added to the quadrature) takes the angle error
    of a cosine sampled 300 us late at 200 rad/s electrical (0.06 rad) down by more than 10x."""
    m = make_scenario("constant", 1.0, speed=200.0).wheels["FL"]
    t = np.arange(1000) / FS
    rs, rc, _ = SinCosSensor(noise=0.0, channel_delay=3e-4).sample(m, t, np.random.default_rng(0))
    s, c = rs * 0.0025, rc * 0.0025
    th = m.at(t)[0]
    raw = np.abs(np.angle(np.exp(1j * (np.arctan2(s, c) - th))))
    cs, cc = SinCosCorrection(channel_delay=3e-4).apply_arrays(s, c)
    err = np.abs(np.angle(np.exp(1j * (np.arctan2(cs, cc) - th))))
    assert raw[50:].max() > 0.05 and err[50:].max() < 0.1 * raw[50:].max()   # the rest: the ADC step, 2nd order
    cs, cc = SinCosCorrection(channel_delay=-3e-4).apply_arrays(s, c)       # the wrong sign doubles it
    assert np.abs(np.angle(np.exp(1j * (np.arctan2(cs, cc) - th))))[50:].max() > 1.5 * raw[50:].max()
