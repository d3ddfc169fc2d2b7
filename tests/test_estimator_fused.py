"""Fused Sin-Cos + tone-wheel estimator: policy, clocks, batch == streaming, and the pipeline interface."""
import math

import numpy as np
import pytest

from gateway.estimators import ESTIMATORS, FusedSinCosEncoder, make_estimator
from gateway.estimators.fused import run_fused
from gateway.sim import SinCosSensor, ToneWheel, make_scenario

FS = 1000.0


def streams(name="linear", duration=None, seed=0, enc_offset=1234.5678, sc_offset=0.0, los=None, speed=None):
    """Sin-Cos samples (own clock: index / 1 kHz + sc_offset) and ENC columns (own 1 MHz clock, offset
    ``enc_offset``) of the FL wheel, plus a common arrival clock for both (true time)."""
    sc = make_scenario(name, duration, speed=speed)
    m = sc.wheels["FL"]
    t_true = np.arange(int(sc.duration * FS)) / FS
    rs, rc, _ = SinCosSensor().sample(m, t_true, np.random.default_rng(seed))
    s, c = rs * 0.0025, rc * 0.0025
    if los is not None:
        gap = (t_true >= los[0]) & (t_true < los[1])
        s, c = s.copy(), c.copy()
        s[gap] = c[gap] = 0.003
    edges = ToneWheel(ppr=48).edge_times(m)
    ft_true = np.arange(0.0017, sc.duration, 0.005)
    n = np.searchsorted(edges, ft_true, side="right")
    last = np.where(n > 0, edges[np.maximum(n - 1, 0)], 0.0)
    tick = lambda x: np.floor((enc_offset + x) * 1e6) * 1e-6
    enc = (n + 1000, tick(last), tick(ft_true))
    return m, t_true + sc_offset, s, c, enc, t_true, ft_true


def test_healthy_sincos_is_the_output_and_encoder_only_cross_checks():
    m, t, s, c, enc, ta, fa = streams("linear")
    f = FusedSinCosEncoder()
    out = run_fused(f, t, s, c, *enc, sincos_arrival=ta, encoder_arrival=fa)
    src = out["sincos"]["source"]
    assert set(src[f.warmup_samples:]) == {"sincos"}
    assert (out["encoder"]["source"][fa > 0.05] == "").all()     # update_encoder returned None
    assert f.counters["cross_checks"] > 50
    assert not f.disagreement                                     # braking at 100 rad/s^2 is not a disagreement
    ok = np.isfinite(out["sincos"]["speed"]) & (out["sincos"]["t"] > 0.1)
    err = out["sincos"]["speed"][ok] - m.at(out["sincos"]["t"][ok])[1]
    assert np.sqrt(np.mean(err ** 2)) < 0.2


def test_loss_of_sincos_falls_back_to_the_encoder_and_returns():
    m, t, s, c, enc, ta, fa = streams("constant", 1.5, speed=50.0, los=(0.6, 0.9))
    f = FusedSinCosEncoder()
    out = run_fused(f, t, s, c, *enc, sincos_arrival=ta, encoder_arrival=fa)
    sc_src, en_src = out["sincos"]["source"], out["encoder"]["source"]
    during = (ta > 0.62) & (ta < 0.9)
    assert (sc_src[during] == "encoder").all()                   # update_sincos hands out the encoder value
    en_during = en_src[(fa > 0.62) & (fa < 0.9)]                 # at each MT calculation; None in between
    assert np.isin(en_during, ("encoder", "")).all() and (en_during == "encoder").sum() >= len(en_during) // 2
    # the fallback values are the encoder's, on its own clock: not comparable with Sin-Cos time
    fb = out["sincos"]["t"][during]
    assert np.all(fb > 1000.0)
    assert np.allclose(out["sincos"]["speed"][during], 50.0, atol=1.0)
    assert (sc_src[ta > 1.0] == "sincos").all()
    assert f.counters["fallback"] > 0


def test_reset_sincos_uses_the_encoder_until_the_window_refills():
    m, t, s, c, enc, ta, fa = streams("constant", 0.5, speed=30.0)
    f = FusedSinCosEncoder()
    run_fused(f, t[:300], s[:300], c[:300], *(x[fa < 0.3] for x in enc),
              sincos_arrival=ta[:300], encoder_arrival=fa[fa < 0.3])
    f.reset_sincos()
    e = f.update_sincos(float(t[300]), float(s[300]), float(c[300]))
    assert e is not None and e.source == "encoder"
    for i in range(301, 301 + f.warmup_samples):
        e = f.update_sincos(float(t[i]), float(s[i]), float(c[i]))
    assert e.source == "sincos" and e.speed == pytest.approx(30.0, abs=0.6)


def test_disagreement_is_flagged_after_consecutive_frames():
    m, t, s, c, enc, ta, fa = streams("constant", 1.0, speed=60.0)
    f = FusedSinCosEncoder(agree_frames=5)
    # the tone wheel claims 20 % faster (wrong ppr configured, say)
    n, last, ft = enc
    out = run_fused(f, t, s, c, (n * 1.2).astype(np.int64), last, ft, sincos_arrival=ta, encoder_arrival=fa)
    assert f.disagreement
    assert f.counters["disagreeing_checks"] >= 5
    assert (out["sincos"]["source"][f.warmup_samples:] == "sincos").all()   # reported, not acted upon


@pytest.mark.parametrize("scen", ["abs", "lock"])
def test_batch_equals_streaming(scen):
    m, t, s, c, enc, ta, fa = streams(scen, 1.6, los=(1.0, 1.1))
    a = FusedSinCosEncoder.batch(t, s, c, *enc, sincos_arrival=ta, encoder_arrival=fa, periods=1, ppr=48)
    b = run_fused(FusedSinCosEncoder(periods=1, ppr=48), t, s, c, *enc, sincos_arrival=ta, encoder_arrival=fa)
    for stream in ("sincos", "encoder"):
        for k in ("t", "speed", "accel", "radius"):
            np.testing.assert_allclose(a[stream][k], b[stream][k], rtol=1e-9, atol=1e-9, equal_nan=True,
                                       err_msg=f"{stream}.{k}")
        assert (a[stream]["source"] == b[stream]["source"]).all()
        assert (a[stream]["stale"] == b[stream]["stale"]).all()


def test_constructor_matches_the_pipeline_and_validates():
    f = make_estimator("fused", sample_rate=FS, periods=2, ppr=96)
    assert f.sc.periods == 2 and f.enc.ppr == 96 and f.sensor == "both"
    assert f.delay_s == ESTIMATORS["phase-fit"]().delay_s
    with pytest.raises(ValueError):
        FusedSinCosEncoder(sincos="mt")
    with pytest.raises(ValueError):
        FusedSinCosEncoder(encoder="phase-fit")
    g = FusedSinCosEncoder(sincos="sg", sincos_params={"side_points": 6})
    assert g.sc.side_points == 6


def test_fused_wheel_through_the_gateway_pipeline():
    from gateway.config import GatewayConfig, WheelSpec
    from gateway.core import GatewayCore
    from gateway.outputs import decode_outputs
    from gateway.replay import replay_frames
    from gateway.sim import generate_frames
    from gateway.sim.ecu import sensors_for

    sc = make_scenario("linear", 0.6)
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors="sincos+encoder", estimator="fused")})
    core = GatewayCore(cfg)
    outs = []
    replay_frames(core, generate_frames(sc, sensors_for(cfg), seed=2), outs.append)
    d = decode_outputs(outs)["FL"]
    ok = (d["quality"] == 0) & (d["t"] > 0.1)
    assert ok.sum() > 30
    true = sc.wheels["FL"].at(d["t"][ok] - ESTIMATORS["phase-fit"]().delay_s)[1]
    # output at the tick vs truth at (tick - delay): within a few LSB plus bus/tick latency
    assert np.max(np.abs(d["speed"][ok] - true)) < 1.5
    assert core.wheels["FL"].fused_est is not None and core.wheels["FL"].fused_est.source == "sincos"
    assert math.isfinite(core.wheels["FL"].fused_est.speed)


def test_sincos_stream_stopping_falls_back_without_comparing_clocks():
    """Sin-Cos frames stop arriving (not a radius collapse: no samples at all). The fused object counts
    ENC frames since the last Sin-Cos sample instead of comparing times, and hands out the encoder."""
    m, t, s, c, enc, ta, fa = streams("constant", 1.0, speed=40.0)
    f = FusedSinCosEncoder(stale_frames=2)
    keep = ta < 0.5
    out = run_fused(f, t[keep], s[keep], c[keep], *enc, sincos_arrival=ta[keep], encoder_arrival=fa)
    src = out["encoder"]["source"]
    assert (src[fa < 0.49] == "").all()
    after = src[fa > 0.52]                            # from the 3rd ENC frame without a Sin-Cos sample:
    assert (after[1::2] == "encoder").all() or (after[0::2] == "encoder").all()   # each MT calculation
    sp = out["encoder"]["speed"][fa > 0.52]
    assert np.allclose(sp[np.isfinite(sp)], 40.0, atol=1.0)
