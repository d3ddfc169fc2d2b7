"""Calibration entries that are functions of time or of the wheel's angle, applied by the engine (issue 11
points 9 and 10), and the braking benchmark's truth metric (issue 14, case latency8ms).

* ``[wheels.W.sincos.offset_drift]``: offsets drifting linearly in time (a thermal drift), subtracted by the
  Sin-Cos correction kernel as ``offset + rate (t - t_ref_s)``, t since the first sample;
* ``[wheels.W.sincos.radius_revolution]``: an amplitude varying once per mechanical revolution (eccentric
  magnet); the kernel divides both channels by ``g``, so the health checks judge r / g.
"""
from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gateway.analysis import analyze
from gateway.calibration import (CalibrationError, SinCosCorrection, WheelCalibration, calibration_from_dict,
                                 load_calibration)
from gateway.codec import load_dbc
from gateway.config import build_config
from gateway.outputs import decode_outputs
from gateway.replay import replay_log
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

ROOT = Path(__file__).resolve().parent.parent
SPEED = 80.0            # rad/s, constant: the truth of every output


# ---------------------------------------------------------------- the file
def _cal(sincos: dict) -> dict:
    return calibration_from_dict({"version": 1, "wheels": {"FL": {"sincos": sincos}}})


def test_tables_load_into_the_correction():
    c = _cal({"gain_ratio": 1.01,
              "offset_drift": {"t_ref_s": 6.0, "offset_sin_v": 0.12, "offset_cos_v": -0.01,
                               "rate_sin_v_per_s": 0.02, "rate_cos_v_per_s": -0.001},
              "radius_revolution": {"amplitude": 3.3, "periods": 4, "cos": 0.1, "sin": -0.02}})["FL"].sincos
    assert (c.offset_sin, c.offset_cos, c.rate_sin, c.rate_cos, c.t_ref) == (0.12, -0.01, 0.02, -0.001, 6.0)
    assert (c.revolution_cos, c.revolution_sin, c.revolution_periods, c.revolution_amplitude) == (0.1, -0.02, 4, 3.3)
    assert not c.identity and c.gain_ratio == 1.01
    assert _cal({"offset_sin": 0.1})["FL"].sincos.rate_sin == 0.0          # an old file: no drift, loads as before


@pytest.mark.parametrize("sincos, named", [
    ({"offset_drift": {"rate_sin": 0.02}}, "unknown key 'rate_sin'"),                  # the unit is in the name
    ({"offset_drift": {"rate_sin_v_per_s": 0.5}}, "rate_sin_v_per_s = 0.5"),           # no thermal drift
    ({"offset_drift": {"t_ref_s": -1.0}}, "t_ref_s = -1.0"),
    ({"offset_drift": 0.02}, "[wheels.FL.sincos.offset_drift] must be a table"),
    ({"offset_sin": 0.1, "offset_drift": {"offset_sin_v": 0.1}}, "offset_sin is given twice"),
    ({"radius_revolution": {"cos": 0.4, "sin": 0.4}}, "depth hypot(cos, sin) = 0.566"),
    ({"radius_revolution": {"periods": 1.5}}, "periods = 1.5"),
    ({"radius_revolution": {"amplitude": "4.5"}}, "amplitude = '4.5'"),
    ({"radius_revolution": {"depth": 0.1}}, "unknown key 'depth'"),
])
def test_a_bad_entry_is_one_line_naming_it(sincos, named):
    with pytest.raises(CalibrationError) as exc:
        _cal(sincos)
    assert named in str(exc.value) and "\n" not in str(exc.value), exc.value


def test_replay_with_a_bad_drift_value_exits_2_with_one_line(tmp_path):
    bad = tmp_path / "cal.toml"
    bad.write_text("version = 1\n[wheels.FL.sincos.offset_drift]\nrate_sin_v_per_s = 3.0\n")
    log = tmp_path / "in.log"
    log.write_text("(1.000000) can0 080#0000000000000000\n")
    r = subprocess.run([str(Path(sys.executable).parent / "can-gateway"), "replay", str(log), "--out",
                        str(tmp_path / "o.log"), "--calibration", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "rate_sin_v_per_s = 3.0" in lines[0] and "cal.toml" in lines[0], r.stderr


# ---------------------------------------------------------------- the kernel
def test_drift_is_subtracted_as_a_function_of_the_sample_time():
    """Consecutive samples, a gap (the time passed counts) and an ECU restart (its time running back: the
    elapsed time goes on from the previous sample) - against offset + rate (t - t_ref) computed here."""
    n = 3000
    t = np.arange(n) * 1e-3 + 17.0                            # any ECU epoch: the time since the first sample counts
    t[1000:] += 2.0                                           # 2 s of samples lost
    t[2000:] -= 40.0                                          # the ECU restarted: a new time base
    elapsed = np.concatenate([t[:2000] - t[0], t[1999] - t[0] + 1e-3 * np.arange(1, n - 1999)])
    th = SPEED * np.arange(n) * 1e-3
    corr = SinCosCorrection(offset_sin=0.1, offset_cos=-0.05, rate_sin=0.02, rate_cos=-0.01, t_ref=1.5)
    s = 4.5 * np.sin(th) + 0.1 + 0.02 * (elapsed - 1.5)
    c = 4.5 * np.cos(th) - 0.05 - 0.01 * (elapsed - 1.5)
    cs, cc = corr.apply_arrays(s, c, t=t)
    np.testing.assert_allclose(cs, 4.5 * np.sin(th), atol=1e-12)
    np.testing.assert_allclose(cc, 4.5 * np.cos(th), atol=1e-12)
    # without times: consecutive samples, the same kernel
    cs2, _ = corr.apply_arrays(s[:1000], c[:1000])
    np.testing.assert_allclose(cs2, cs[:1000], atol=1e-12)


@pytest.mark.parametrize("periods", [1, 4])
def test_expected_radius_divides_the_radius_and_leaves_the_angle(periods):
    n = 4000
    th_m = 30.0 * np.arange(n) * 1e-3 + 0.4                   # mechanical angle, rad
    a = 3.3 * (1 + 0.1 * np.cos(th_m - 0.3))
    s, c = a * np.sin(periods * th_m), a * np.cos(periods * th_m)
    # the analysis' convention: the electrical angle unwrapped from the first sample, / P
    phi0 = math.atan2(math.sin(periods * 0.4), math.cos(periods * 0.4))
    shift = (periods * 0.4 - phi0) / periods                  # th_m minus the kernel's phi / P
    corr = SinCosCorrection(revolution_cos=0.1 * math.cos(0.3 - shift), revolution_sin=0.1 * math.sin(0.3 - shift),
                            revolution_periods=periods)
    t = np.arange(n) * 1e-3
    t[2500:] += 0.3                                           # a gap
    cs, cc = corr.apply_arrays(s, c, t=t)
    r = np.hypot(cs, cc)
    dphi = np.angle(np.exp(1j * (np.arctan2(cs, cc) - np.arctan2(s, c))))
    assert np.abs(dphi).max() < 1e-12                         # the angle is untouched
    np.testing.assert_allclose(r[:2500], 3.3, rtol=1e-12)     # r / g: the magnet's own radius
    if periods == 1:
        np.testing.assert_allclose(r[2500:], 3.3, rtol=1e-12)  # the electrical angle is the mechanical one
    else:
        np.testing.assert_allclose(r[2500:], np.hypot(s, c)[2500:], rtol=1e-12)   # phase lost: g = 1


# ---------------------------------------------------------------- end to end: analyze -> replay --calibration
def _outputs(out_log, db):
    return decode_outputs(can.LogReader(str(out_log)), db)["FL"]


def _truth_rms(out_log, db, skip=1.5):
    """Speed RMSE against the truth over every output with a usable speed (Quality 0 or 1: counting Quality 0
    only would drop exactly the outputs a fault flags, the worst ones)."""
    o = _outputs(out_log, db)
    v = (o["quality"] <= 1) & np.isfinite(o["speed"]) & (o["t"] > o["t"][0] + skip)
    assert v.sum() > 0.9 * (o["t"] > o["t"][0] + skip).sum()
    return float(np.sqrt(np.mean((o["speed"][v] - SPEED) ** 2)))


def _log(tmp_path, name, seconds, **sincos):
    cfg = build_config(None, ("FL",))
    log = tmp_path / f"{name}.log"
    write_log(log, generate_frames(make_scenario("constant", seconds, speed=SPEED),
                                   sensors_for(cfg, {f"FL.sincos.{k}": v for k, v in sincos.items()}), seed=3))
    return cfg, log


def test_offset_drift_found_by_analyze_is_undone_live_to_the_clean_error(tmp_path):
    """0.02 V/s on the sine (simulator: ``offset_rate_sin``): with the constant offset alone (the mean, what
    --calibration could apply before) the replay's speed error against the truth is far above the clean
    log's; with ``offset_drift`` applied as a function of the time since the first sample it is the clean
    error (measured: constant 0.334, drift 0.130, clean 0.130 rad/s; no calibration 0.721)."""
    db = load_dbc()
    cfg, log = _log(tmp_path, "drift", 12.0, offset_rate_sin=0.02)
    _, clean = _log(tmp_path, "clean", 12.0)
    analyze(log, tmp_path / "rep", plots=False)
    text = (tmp_path / "rep" / "calibration.toml").read_text()
    assert "[wheels.FL.sincos.offset_drift]" in text and "this run only" in text, text
    cal = load_calibration(tmp_path / "rep" / "calibration.toml")
    sc = cal["FL"].sincos
    assert abs(sc.rate_sin - 0.02) < 1e-3 and abs(sc.rate_cos) < 1e-3, sc
    constant = {"FL": WheelCalibration("FL", sincos=dataclasses.replace(sc, rate_sin=0.0, rate_cos=0.0))}
    rms = {}
    for label, c, src in (("drift", cal, log), ("constant", constant, log), ("clean", None, clean)):
        replay_log(src, tmp_path / f"{label}_out.log", cfg, calibration=c)
        rms[label] = _truth_rms(tmp_path / f"{label}_out.log", db)
    assert rms["drift"] < 1.15 * rms["clean"], rms
    assert rms["constant"] > 1.3 * rms["drift"], rms


def _faults(out_log, db, code):
    diag = db.get_message_by_name("WHEEL_DIAG_FL")
    codes = [diag.decode(m.data, decode_choices=False)["FaultCode"] for m in can.LogReader(str(out_log))
             if m.arbitration_id == diag.frame_id]
    assert codes
    return sum(x == code for x in codes)


def test_eccentric_magnet_is_no_degraded_signal_with_the_expected_radius(tmp_path):
    """A 10 % once-per-revolution amplitude at 3.2 V dips below the 3.0 V of the DEGRADED_SIGNAL band every
    revolution: a false fault without the calibration, none with the ``radius_revolution`` analyze found -
    and a real loss of amplitude (2.5 V, the same magnet) is still a DEGRADED_SIGNAL with it."""
    db = load_dbc()
    cfg, log = _log(tmp_path, "ecc", 6.0, amplitude=3.2, amplitude_revolution=0.1)
    analyze(log, tmp_path / "rep", plots=False)
    assert "[wheels.FL.sincos.radius_revolution]" in (tmp_path / "rep" / "calibration.toml").read_text()
    cal = load_calibration(tmp_path / "rep" / "calibration.toml")
    sc = cal["FL"].sincos
    assert abs(math.hypot(sc.revolution_cos, sc.revolution_sin) - 0.1) < 0.005, sc
    replay_log(log, tmp_path / "without.log", cfg)
    replay_log(log, tmp_path / "with.log", cfg, calibration=cal)
    degraded = 2    # gateway.faults.Fault.DEGRADED_SIGNAL
    assert _faults(tmp_path / "without.log", db, degraded) > 10
    assert _faults(tmp_path / "with.log", db, degraded) == 0
    _, weak = _log(tmp_path, "weak", 3.0, amplitude=2.5, amplitude_revolution=0.1)
    replay_log(weak, tmp_path / "weak_out.log", cfg, calibration=cal)
    assert _faults(tmp_path / "weak_out.log", db, degraded) > 10


# ---------------------------------------------------------------- the braking benchmark's truth metric
def test_a_calibration_that_clears_a_false_disagreement_does_not_worsen_the_truth_error(tmp_path):
    """benchmarks/analysis_braking.py, case latency8ms: the calibration (sensor_lag_s = 8 ms) changes no speed;
    it clears the false SENSOR_DISAGREEMENT, so more outputs are Quality 0 - those of the hardest ABS phases.
    Counted only over Quality-0 outputs the truth error grew 4.02 -> 4.77 rad/s; over the same outputs it is
    unchanged."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from analysis_braking import CASES, truth_error, truth_rmse_common
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    db = load_dbc()
    cfg = build_config(None, ("FL",))
    sc = make_scenario("abs")
    log = tmp_path / "lat.log"
    write_log(log, generate_frames(sc, sensors_for(cfg, CASES["latency8ms"]), seed=5))
    cal = calibration_from_dict({"version": 1, "wheels": {"FL": {"sensor_lag_s": 0.008}}})
    runs = []
    for label, c in (("without", None), ("with", cal)):
        replay_log(log, tmp_path / f"{label}.log", cfg, calibration=c)
        runs.append(truth_error(tmp_path / f"{label}.log", sc, db))
    (t0, e0, q0), (t1, e1, q1) = runs
    np.testing.assert_array_equal(t0, t1)
    np.testing.assert_array_equal(e0, e1)                      # the calibration changes no speed here
    assert (q1 == 0).sum() > (q0 == 0).sum() + 20              # but makes many more outputs valid
    (without, with_), n = truth_rmse_common(runs)
    assert n > 0.9 * len(t0) and with_ <= without, (without, with_, n)


def test_the_benchmark_figures_quoted_in_the_docs_are_what_it_prints(capsys):
    """docs/analysis.md quotes benchmarks/analysis_braking.py as ``row `NAME`: `FRAGMENT``` (issue 14: the doc
    once quoted figures no command printed); each fragment must be in the line the benchmark prints for NAME."""
    import re
    doc = (ROOT / "docs" / "analysis.md").read_text()
    quotes = re.findall(r"row `([\w+-]+)`: (`[^`]+`(?:, `[^`]+`)*)", doc)
    assert len(quotes) >= 3, quotes
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import analysis_braking
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))
    names = sorted({n for n, _ in quotes})
    assert analysis_braking.main([arg for n in names for arg in ("--case", n)]) == 0   # never worse with it
    printed = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.strip()}
    for name, frags in quotes:
        for frag in re.findall(r"`([^`]+)`", frags):
            assert frag in printed[name], (name, frag, printed[name])


# ---------------------------------------------------------------- properties of the kernel
@settings(max_examples=60, deadline=None)
@given(m_cos=st.floats(-0.35, 0.35), m_sin=st.floats(-0.35, 0.35), periods=st.integers(1, 8),
       speed=st.floats(-300.0, 300.0), th0=st.floats(-10.0, 10.0), amp=st.floats(2.5, 5.0))
def test_property_the_expected_radius_never_moves_the_angle(m_cos, m_sin, periods, speed, th0, amp):
    """Any modulation, P, speed (either direction, up to 2400 rad/s electrical) and starting angle: the angle
    is untouched and the radius is the magnet's own, r / g = amplitude (above the loss-of-signal 1 V)."""
    th_m = th0 + speed * np.arange(400) * 1e-3
    phi0 = math.atan2(math.sin(periods * th0), math.cos(periods * th0))
    th_k = th_m - (periods * th0 - phi0) / periods           # the kernel's mechanical angle (from phi0)
    a = amp * (1 + m_cos * np.cos(th_k) + m_sin * np.sin(th_k))
    s, c = a * np.sin(periods * th_m), a * np.cos(periods * th_m)
    cs, cc = SinCosCorrection(revolution_cos=m_cos, revolution_sin=m_sin, revolution_periods=periods) \
        .apply_arrays(s, c)
    assert np.abs(np.angle(np.exp(1j * (np.arctan2(cs, cc) - np.arctan2(s, c))))).max() < 1e-12
    np.testing.assert_allclose(np.hypot(cs, cc), amp, rtol=1e-9)


@settings(max_examples=60, deadline=None)
@given(o=st.tuples(st.floats(-1, 1), st.floats(-1, 1)), rate=st.tuples(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2)),
       t_ref=st.floats(0, 100), t0=st.floats(0, 1e4), gaps=st.lists(st.integers(1, 5000), min_size=0, max_size=5))
def test_property_the_drift_is_offset_plus_rate_times_the_elapsed_time(o, rate, t_ref, t0, gaps):
    t = t0 + np.arange(300) * 1e-3
    for k, g in enumerate(gaps):                            # counter gaps of g samples: the time passes
        t[(k + 1) * 50:] += g * 1e-3
    e = t - t[0]
    s = 4.5 * np.sin(3 * e) + o[0] + rate[0] * (e - t_ref)
    c = 4.5 * np.cos(3 * e) + o[1] + rate[1] * (e - t_ref)
    cs, cc = SinCosCorrection(offset_sin=o[0], offset_cos=o[1], rate_sin=rate[0], rate_cos=rate[1],
                              t_ref=t_ref).apply_arrays(s, c, t=t)
    np.testing.assert_allclose(cs, 4.5 * np.sin(3 * e), atol=1e-9)
    np.testing.assert_allclose(cc, 4.5 * np.cos(3 * e), atol=1e-9)


def test_time_dependent_tables_keep_the_outputs_independent_of_the_chunking(tmp_path):
    """The elapsed time and the mechanical phase live in the correction's state arrays: frame by frame and in
    one chunk give the same bytes (the engine's chunk invariance, with both tables applied)."""
    cfg, log = _log(tmp_path, "both", 2.0, amplitude=3.2, amplitude_revolution=0.1, offset_rate_sin=0.05)
    cal = _cal({"offset_drift": {"t_ref_s": 1.0, "offset_sin_v": 0.05, "rate_sin_v_per_s": 0.05},
                "radius_revolution": {"amplitude": 3.2, "periods": 1, "cos": 0.1, "sin": 0.0}})
    replay_log(log, tmp_path / "one.log", cfg, calibration=cal, chunk=1)
    replay_log(log, tmp_path / "all.log", cfg, calibration=cal)
    assert (tmp_path / "one.log").read_bytes() == (tmp_path / "all.log").read_bytes()
