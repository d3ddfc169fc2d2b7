"""The first slice's estimators against the simulator's ground truth (issue: end to end)."""
import numpy as np
import pytest

from gateway.estimators import MTMethod, SavitzkyGolaySinCos, run_streaming
from gateway.sim import SinCosSensor, ToneWheel, make_scenario


def sincos_samples(sc, wheel="FL", seed=0, **sensor):
    m = sc.wheels[wheel]
    t = np.arange(0, sc.duration, 1e-3)
    s, c, _ = SinCosSensor(**sensor).sample(m, t, np.random.default_rng(seed))
    return t, s * 0.0025, c * 0.0025


def enc_frames(sc, wheel="FL", ppr=48):
    """ENC frame columns exactly as the ECU latches them (1 us resolution)."""
    m = sc.wheels[wheel]
    edges = ToneWheel(ppr=ppr).edge_times(m)
    ft = np.arange(0.0013, sc.duration, 0.005)
    n = np.searchsorted(edges, ft, side="right")
    last = np.where(n > 0, np.floor(edges[np.maximum(n - 1, 0)] * 1e6) * 1e-6, 0.0)
    return n, last, np.floor(ft * 1e6) * 1e-6


def rmse_vs_truth(sc, out, wheel="FL", key="speed", skip=0.02):
    ok = np.isfinite(out[key]) & (out["t"] > skip)
    true = sc.wheels[wheel].at(out["t"][ok])[1 if key == "speed" else 2]
    return float(np.sqrt(np.mean((out[key][ok] - true) ** 2)))


def test_sg_constant_60_rad_s_below_half_a_rad_s():
    sc = make_scenario("constant", 2.0, speed=60.0)
    t, s, c = sincos_samples(sc)
    out = SavitzkyGolaySinCos.batch(t, s, c)
    assert out["t"][20] == pytest.approx(t[20] - 0.005)  # declared delay: 5 side points at 1 kHz
    assert rmse_vs_truth(sc, out) < 0.5


def test_sg_tracks_the_papers_linear_deceleration():
    sc = make_scenario("linear")
    t, s, c = sincos_samples(sc, seed=2)
    out = SavitzkyGolaySinCos.batch(t, s, c)
    assert rmse_vs_truth(sc, out) < 1.0


def test_sg_streaming_equals_batch():
    sc = make_scenario("abs", 1.5)
    t, s, c = sincos_samples(sc, seed=3, periods=2)
    a = SavitzkyGolaySinCos.batch(t, s, c, periods=2, side_points=6, order=4)
    b = run_streaming(SavitzkyGolaySinCos(periods=2, side_points=6, order=4), t, s, c)
    for k in ("t", "speed", "accel", "radius"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-10, atol=1e-9, equal_nan=True)


def test_mt_streaming_equals_batch():
    sc = make_scenario("abs")
    cols = enc_frames(sc)
    a = MTMethod.batch(*cols)
    b = run_streaming(MTMethod(), *cols)
    for k in ("t", "speed", "accel"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, equal_nan=True)
    np.testing.assert_array_equal(a["stale"], b["stale"])


def test_mt_is_accurate_at_speed():
    sc = make_scenario("constant", 2.0, speed=60.0)
    out = MTMethod.batch(*enc_frames(sc))
    assert rmse_vs_truth(sc, out) < 0.5


def test_mt_stalls_near_standstill_while_sincos_does_not():
    """The first paper's Fig. 17 failure: in the crawl (0.1-1 rad/s) MT has nothing new for long spells."""
    sc = make_scenario("crawl", 10.0)
    mt = MTMethod.batch(*enc_frames(sc))
    t, s, c = sincos_samples(sc)
    sg = SavitzkyGolaySinCos.batch(t, s, c)
    # at 0.1 rad/s one 48-ppr tooth takes 1.3 s: nearly every MT output is a held value (or none at all)
    frame_t = enc_frames(sc)[2]
    slow = sc.wheels["FL"].at(frame_t)[1] < 0.3
    nothing_new = mt["stale"] | np.isnan(mt["speed"])
    assert nothing_new[slow].mean() > 0.9
    # the Sin-Cos method gives a fresh value every millisecond; averaged over 100 ms it follows the truth
    fresh = np.isfinite(sg["speed"])
    assert fresh[20:].all()
    k = 100
    n = (len(t) - 20) // k * k
    mean_est = sg["speed"][20:20 + n].reshape(-1, k).mean(axis=1)
    mean_true = sc.wheels["FL"].at(sg["t"][20:20 + n])[1].reshape(-1, k).mean(axis=1)
    assert np.max(np.abs(mean_est - mean_true)) < 0.15


def test_mt_does_not_see_a_locked_wheel():
    sc = make_scenario("lock")
    mt = MTMethod.batch(*enc_frames(sc))
    t_lock = sc.lock_time["FL"]
    after = np.arange(len(mt["speed"])) * 0.005 > t_lock + 0.2
    # the wheel is at 0 but MT keeps its last non-zero value, flagged stale, at every calculation
    held = after & np.isfinite(mt["speed"])          # (every 2nd frame: nothing new in between)
    assert held.sum() >= after.sum() // 2
    assert np.all(mt["speed"][held] > 1.0) and np.all(mt["stale"][held])
