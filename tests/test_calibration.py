"""``gateway.calibration``: the file, its validation, the real-time corrections, and replay with them."""
from __future__ import annotations

import math
import re
import time

import can
import numpy as np
import pytest
from click.testing import CliRunner

from gateway.analysis import analyze
from gateway.calibration import (CalibrationError, EncoderCorrection, SinCosCorrection, calibration_from_dict,
                                 dump_calibration, load_calibration)
from gateway.cli import main
from gateway.config import build_config
from gateway.estimators import MTMethod
from gateway.outputs import decode_outputs
from gateway.replay import replay_log
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for


def test_roundtrip_and_fields(tmp_path):
    d = {"version": 1, "wheels": {"FL": {"sincos": {"offset_sin": 0.1, "gain_ratio": 1.02, "quadrature": 0.01,
                                                     "channel_delay": 1e-4, "amplitude": 4.5,
                                                     "harmonic": [{"order": 3, "re": 0.01, "im": 0.0}]},
                                          "encoder": {"ppr": 4, "tooth_error": [0.001, -0.001, 0.0, 0.0],
                                                      "clock_ppm": 50.0},
                                          "radius_scale": 1.01, "sensor_lag_s": 0.004}},
         "vehicle": {"wheel_speed_track_front": 1.5}}
    p = tmp_path / "c.toml"
    p.write_text(dump_calibration(d, {"wheels.FL.sincos": "a comment"}))
    cal = load_calibration(p)
    fl = cal["FL"]
    assert fl.sincos.offset_sin == 0.1 and fl.sincos.harmonics == [(3, 0.01, 0.0)]
    assert fl.encoder.ppr == 4 and fl.encoder.clock_ppm == 50.0 and fl.radius_scale == 1.01
    assert fl.sensor_lag_s == 0.004


@pytest.mark.parametrize("data,key", [
    ({"wheels": {"FL": {"sincos": {"offset_sinn": 0.1}}}}, "offset_sinn"),
    ({"wheels": {"FL": {"sincos": {"gain_ratio": 7.0}}}}, "gain_ratio"),
    ({"wheels": {"FL": {"sincos": {"quadrature": "x"}}}}, "quadrature"),
    ({"wheels": {"XX": {}}}, "wheels.XX"),
    ({"wheels": {"FL": {"encoder": {"ppr": 48, "tooth_error": [0.0, 0.1]}}}}, "tooth_error"),
    ({"wheels": {"FL": {"sincos": {"harmonic": [{"order": 1, "re": 0.1}]}}}}, "harmonic[0] order"),
    ({"wheels": {"FL": {"bogus": 1}}}, "bogus"),
    ({"wheels": {"FL": {"sensor_lag_s": 0.5}}}, "sensor_lag_s"),
    ({"version": 2}, "version"),
])
def test_errors_name_the_key(data, key):
    with pytest.raises(CalibrationError, match=re.escape(key)):
        calibration_from_dict(data)


def test_bad_toml_is_a_calibration_error(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[wheels.FL\n")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_calibration(p)


def _signals(n=400, w=0.3, seed=0):
    rng = np.random.default_rng(seed)
    th = w * np.arange(n)
    return 4.5 * np.sin(th) + rng.normal(0, 0.006, n), 4.5 * np.cos(th + 0.02) + rng.normal(0, 0.006, n)


@pytest.mark.parametrize("kw", [dict(offset_sin=0.05, offset_cos=-0.02), dict(gain_ratio=1.03),
                                dict(quadrature=0.02), dict(harmonics=[(3, 0.01, 0.002)], amplitude=4.5),
                                dict(channel_delay=1e-4, quadrature=0.01)])
def test_streaming_apply_equals_whole_record_form(kw):
    s, c = _signals()
    a = SinCosCorrection(**kw)
    b = SinCosCorrection(**kw)
    out = [a.apply(s[i], c[i], s[i + 1], c[i + 1]) for i in range(0, len(s) - 1, 2)]
    ss = np.array([v for o in out for v in (o[0], o[2])])
    cc = np.array([v for o in out for v in (o[1], o[3])])
    vs, vc = b.apply_arrays(s, c)
    # the delay's speed tracker sees slightly different angles in the two forms (first order only)
    tol = 1e-4 if "channel_delay" in kw else 1e-12
    assert np.max(np.abs(ss - vs)) < tol and np.max(np.abs(cc - vc)) < tol


def test_corrections_undo_the_sensor_model():
    th = np.linspace(0, 20, 2000)
    A, q, r, os_, oc = 4.5, 0.03, 1.04, 0.07, -0.03
    s = A * math.sqrt(r) * np.sin(th) + os_
    c = A / math.sqrt(r) * np.cos(th + q) + oc
    cs, cc = SinCosCorrection(os_, oc, r, q).apply_arrays(s, c)
    assert np.max(np.abs(np.hypot(cs, cc) - A)) < 1e-9
    assert np.max(np.abs(np.unwrap(np.arctan2(cs, cc)) - th)) < 1e-9


def test_apply_is_fast_enough_for_the_real_time_path():
    cal = SinCosCorrection(0.05, -0.02, 1.03, 0.02, 1e-4, 4.5, [(3, 0.01, 0.0)])
    s, c = _signals(2000)
    t0 = time.perf_counter()
    for i in range(0, 2000, 2):
        cal.apply(s[i], c[i], s[i + 1], c[i + 1])
    per_frame = (time.perf_counter() - t0) / 1000
    assert per_frame < 200e-6     # generous for a loaded CI machine; typically ~10 us


def test_encoder_wrapper_matches_vectorised_correction():
    corr = EncoderCorrection(48, list(np.random.default_rng(1).normal(0, 0.003, 48)), 100.0)
    sc = make_scenario("constant", 1.0, speed=80.0)
    from gateway.sim import ToneWheel
    edges = ToneWheel(ppr=48).edge_times(sc.wheels["FL"])
    ft = np.arange(0.0013, 1.0, 0.005)
    n = np.searchsorted(edges, ft, side="right")
    le = edges[np.maximum(n - 1, 0)]
    est = corr.wrap(MTMethod(ppr=48))
    out = [est.update(int(n[i]), float(le[i]), float(ft[i])) for i in range(len(ft))]
    sp = np.array([o.speed if o is not None else np.nan for o in out])
    raw = MTMethod.batch(n, le, ft, ppr=48)
    omega = np.concatenate(([np.nan], sp[:-1]))
    le2, ft2 = corr.correct_times(n, le, ft, omega)
    vec = MTMethod.batch(n, np.minimum(le2, ft2), ft2, ppr=48)
    ok = np.isfinite(sp) & np.isfinite(vec["speed"]) & np.isfinite(raw["speed"])
    ok[:10] = False
    assert np.max(np.abs(sp[ok] - vec["speed"][ok])) < 1e-6 * 80 + 1e-3


def _truth_rms(out_log, sc, wheel="FL"):
    o = decode_outputs(can.LogReader(str(out_log)))[wheel]
    ok = (o["quality"] <= 1) & (o["t"] > o["t"][0] + 0.3) & np.isfinite(o["speed"])
    truth = sc.wheels[wheel].at(o["t"][ok])[1]
    return float(np.sqrt(np.mean((o["speed"][ok] - truth) ** 2)))


@pytest.mark.parametrize("wheel,effects", [
    ("FL", {"sincos.offset_sin": 0.1, "sincos.gain_sin": 1.03}),
    ("FL:sensors=encoder", {"encoder.eccentricity": 0.004}),
    ("FL", {"sincos_drift_ppm": 6000.0}),      # applied live through the pipeline's wrap_sincos hook
])
def test_replay_with_calibration_reduces_the_speed_error(tmp_path, wheel, effects):
    cfg = build_config(None, (wheel,))
    sc = make_scenario("constant", 3.0, speed=100.0)
    log = tmp_path / "in.log"
    write_log(log, generate_frames(sc, sensors_for(cfg, effects), seed=7))
    analyze(log, tmp_path / "rep", wheel_specs=(wheel,), plots=False)
    cal_file = tmp_path / "rep" / "calibration.toml"
    # the offline calibration's own effect: both without the online one (which learns the Sin-Cos effects too)
    replay_log(log, tmp_path / "nominal.log", cfg, learning=False)
    r = CliRunner().invoke(main, ["replay", str(log), "--out", str(tmp_path / "cal.log"), "--wheel", wheel,
                                  "--calibration", str(cal_file), "--no-learning"])
    assert r.exit_code == 0, r.output
    before, after = _truth_rms(tmp_path / "nominal.log", sc), _truth_rms(tmp_path / "cal.log", sc)
    assert after * 3 < before, (before, after)


@pytest.mark.parametrize("effects,table", [
    ({"sincos.offset_sin": 0.15}, {"sincos": {"offset_sin": 0.15}}),
    ({"encoder.eccentricity": 0.004}, None),   # tone wheel: its pitch table comes from analyze
])
def test_a_calibration_reaches_the_fused_output(tmp_path, effects, table):
    """``estimator=fused`` is a policy over the wheel's two calibrated estimators: a calibration changes
    what it sends (it once ran private, uncalibrated estimators)."""
    from gateway.calibration import calibration_from_dict
    from gateway.core import GatewayCore
    from gateway.offline.frames import FrameTable
    wheel = "FL:estimator=fused,sensors=sincos+encoder"
    cfg = build_config(None, (wheel,))
    sc = make_scenario("constant", 2.0, speed=100.0)
    frames = generate_frames(sc, sensors_for(cfg, effects), seed=5)
    if table is None:
        log = tmp_path / "in.log"
        write_log(log, frames)
        analyze(log, tmp_path / "rep", wheel_specs=(wheel,), plots=False)
        from gateway.calibration import load_calibration
        cal = load_calibration(tmp_path / "rep" / "calibration.toml")
        # make the Sin-Cos signal unusable so the fused output is the (calibrated) tone wheel
        from gateway.sim import faults as F
        frames = F.scale_sincos(frames, "FL", 0.0, 2.0, 0.1)
    else:
        cal = calibration_from_dict({"wheels": {"FL": table}})
    tab = FrameTable.from_messages(frames)
    plain, fixed = GatewayCore(cfg), GatewayCore(cfg, calibration=cal)
    for core in (plain, fixed):        # the offline calibration alone (the online one would learn the offset too)
        core.set_learning(False)
    plain, fixed = plain.on_table(tab), fixed.on_table(tab)
    o0, o1 = decode_outputs(plain)["FL"], decode_outputs(fixed)["FL"]
    ok = np.isfinite(o0["speed"]) & np.isfinite(o1["speed"]) & (o0["t"] > 0.3)
    assert ok.sum() > 100
    truth = sc.wheels["FL"].at(o0["t"][ok])[1]
    e0 = np.sqrt(np.mean((o0["speed"][ok] - truth) ** 2))
    e1 = np.sqrt(np.mean((o1["speed"][ok] - truth) ** 2))
    assert e1 < 0.8 * e0, (e0, e1)
