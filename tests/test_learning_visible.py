"""Issue 13, the visible part: WHEEL_DIAG carries what the online calibration learned and its LearnState,
`analyze` compares it with its own fit, and `simulate` drifts the sensor so the tracker can be seen to follow.

Frames are decoded with cantools (the DBC), not with the engine's own tables."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gateway.codec import default_dbc_path, load_dbc
from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.engine import encode as enc
from gateway.engine import learn as L
from gateway.learning_state import LearningStore, wheel_arrays, wheel_report
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for
from gateway.sim.sensors import SinCosSensor
from gateway.sincos_model import ellipse_fit_kernel

from .test_learning_safety import REV, STEP_AT, wrong_learned_state

DB = load_dbc()
CLI = str(Path(sys.executable).with_name("can-gateway"))
DIAG = DB.get_message_by_name("WHEEL_DIAG_FL")
SINCOS = DB.get_message_by_name("SINCOS_FL")
EFFECTS = {"sincos.offset_sin": 0.08, "sincos.gain_sin": 1.03, "sincos.quadrature": math.radians(2.0)}
# the sensor of EFFECTS as WHEEL_DIAG states it: gains relative to the mean amplitude (1.03 / 1.015 - 1)
TRUTH = {"OffsetSin": 0.08, "OffsetCos": 0.0, "GainSin": 1.478, "GainCos": -1.478, "QuadratureError": 2.0}
LSB = {"OffsetSin": 0.002, "OffsetCos": 0.002, "GainSin": 0.1, "GainCos": 0.1, "QuadratureError": 0.1}
MODEL = tuple(TRUTH)


def engine(learning=True, sensors="sincos+encoder"):
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors=sensors)})
    core = GatewayCore(cfg)
    LearningStore(core, "/nonexistent-learning-dir", enabled=learning)
    return cfg, core


def frames_for(cfg, duration, effects=None, speed=30.0, seed=3):
    return generate_frames(make_scenario("constant", duration, speed=speed), sensors_for(cfg, effects or {}),
                           seed=seed)


def diag_frames(outs, t0):
    """[(time since t0, decoded WHEEL_DIAG_FL without choices)] in order."""
    return [(o.timestamp - t0, DIAG.decode(o.data, decode_choices=False)) for o in outs
            if o.arbitration_id == DIAG.frame_id]


def learned_as_diag(core):
    r = wheel_report(core, "FL")["learned"]
    return {"OffsetSin": r["offset_sin"], "OffsetCos": r["offset_cos"], "GainSin": r["gain_sin"],
            "GainCos": r["gain_cos"], "QuadratureError": r["quadrature"]}


# ---------------------------------------------------------------- WHEEL_DIAG follows the learned model
def test_diag_carries_the_learned_model_and_learning_goes_from_learning_to_applied():
    cfg, core = engine()
    f = frames_for(cfg, 3.0, EFFECTS)
    d = diag_frames(core.on_frames(f), f[0].timestamp)
    states = [x["LearnState"] for _, x in d]
    first_applied = states.index(2)
    assert set(states[:first_applied]) == {1} and set(states[first_applied:]) == {2}, states
    assert first_applied * 0.1 < 10 * REV          # applied within 10 revolutions of a cold start
    learned = learned_as_diag(core)
    last = d[-1][1]
    for p in MODEL:
        assert abs(last[p] - learned[p]) <= LSB[p] / 2 + 1e-9, (p, last[p], learned[p])   # the learned model...
        assert abs(last[p] - TRUTH[p]) <= 2 * LSB[p] + 1e-9, (p, last[p])                # ...is the sensor
    for _, x in d[first_applied:]:
        assert all(abs(x[p] - TRUTH[p]) <= 3 * LSB[p] + 1e-9 for p in MODEL), x
    # Amplitude and ResidualRms stay the window fit of the corrected samples: the residual the correction leaves
    # falls to the noise once it is applied (6 mV of ADC noise), from the uncorrected ellipse's tens of mV
    before = [x["ResidualRms"] for _, x in d[:first_applied]]
    after = [x["ResidualRms"] for _, x in d[first_applied + 5:]]   # faded in, window refilled
    assert max(before) > 40.0 and max(after) < 10.0, (before, after)
    assert all(abs(x["Amplitude"] - 4.5 * 1.015) < 0.15 for _, x in d)


def test_with_a_calibration_file_the_diag_is_the_sensor_as_corrected():
    """A --calibration that corrects part of the sensor (offset 0.05 of 0.08 V, gain ratio 1.01 of 1.03, 1 of 2
    deg): the learned model is composed with it, so the DIAG states the whole sensor (not the 0.03 V left)."""
    from gateway.calibration import SinCosCorrection, WheelCalibration
    cal = {"FL": WheelCalibration("FL", sincos=SinCosCorrection(offset_sin=0.05, gain_ratio=1.01,
                                                                quadrature=math.radians(1.0)))}
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL")})
    core = GatewayCore(cfg, calibration=cal)
    LearningStore(core, "/nonexistent-learning-dir", enabled=True)
    f = frames_for(cfg, 3.0, EFFECTS)
    d = diag_frames(core.on_frames(f), f[0].timestamp)
    assert abs(wheel_report(core, "FL")["learned"]["offset_sin"] - 0.03) < 0.003     # what learning corrects
    late = [x for t, x in d if t > 2.0]
    assert late and all(x["LearnState"] == 2 for x in late)
    for x in late:
        for p in MODEL:
            assert abs(x[p] - TRUTH[p]) <= 2 * LSB[p] + 1e-9, (p, x[p])


def test_before_two_revolutions_the_diag_is_the_window_fit():
    """The first frame (one revolution learned, at 100 rad/s): no learned model yet, so the window fit, as
    without learning, bit for bit but for LearnState."""
    cfg, on = engine()
    _, off = engine(learning=False)
    f = frames_for(cfg, 0.12, EFFECTS, speed=100.0)
    oon, ooff = on.on_frames(f), off.on_frames(f)
    assert wheel_arrays(on, "FL")[1][L.LI_REVS] == 1
    don, doff = diag_frames(oon, 0.0), diag_frames(ooff, 0.0)
    assert len(don) == 1 and don[0][1]["LearnState"] == 1 and doff[0][1]["LearnState"] == 0
    assert math.isfinite(don[0][1]["OffsetSin"]) and abs(don[0][1]["OffsetSin"] - 0.08) < 0.01
    assert {k: v for k, v in don[0][1].items() if k != "LearnState"} == \
        {k: v for k, v in doff[0][1].items() if k != "LearnState"}


def test_a_sensor_step_shows_withdrawn_then_applied_again():
    """The safety test's step (offset +0.05 V at 2 s): LearnState 3 while SENSOR_CHANGED re-learns, then 2
    with the new offset."""
    cfg, core = engine()
    f = frames_for(cfg, 4.0, {**EFFECTS, "sincos.step_at": STEP_AT, "sincos.step_offset_sin": 0.05}, seed=4)
    d = diag_frames(core.on_frames(f), f[0].timestamp)
    before = [x for t, x in d if STEP_AT - 0.5 < t < STEP_AT]
    assert before and all(x["LearnState"] == 2 and abs(x["OffsetSin"] - 0.08) <= 0.004 for x in before)
    withdrawn = [(t, x) for t, x in d if x["LearnState"] == 3]
    assert withdrawn and all(t > STEP_AT for t, _ in withdrawn)
    assert any(x["FaultCode"] == 10 for _, x in withdrawn)            # SENSOR_CHANGED meanwhile
    assert d[-1][1]["LearnState"] == 2 and abs(d[-1][1]["OffsetSin"] - 0.13) <= 0.004


def test_a_withdrawal_shows_withdrawn_through_the_hold_off():
    """The safety test's forced withdrawal (a wrong state file on a repaired sensor): 2 while applied, 3
    after the withdrawal, for its hold-off (10 revolutions), and the offsets then are the new sensor's (0)."""
    saved_f, saved_i = wrong_learned_state("sincos+encoder")
    cfg, core = engine()
    lf, li = wheel_arrays(core, "FL")
    lf[:L.LF_SAVED_END], li[:L.LI_SAVED_END] = saved_f, saved_i
    lf[L.LF_APPLIED:L.LF_APPLIED + 6] = lf[L.LF_TARGET:L.LF_TARGET + 6]
    li[L.LI_APPLYING] = 1
    lf[L.LF_K_JUMP] = math.inf
    f = frames_for(cfg, 4.0, seed=4)                    # the sensor is clean now
    d = diag_frames(core.on_frames(f), f[0].timestamp)
    states = [x["LearnState"] for _, x in d]
    assert states[0] == 2 and 3 in states, states
    first3 = states.index(3)
    assert set(states[:first3]) == {2}
    assert wheel_report(core, "FL")["counters"]["withdrawn"] == 1
    n3 = sum(s == 3 for s in states)
    assert n3 * 0.1 >= 0.8 * 10 * REV, n3            # the hold-off: 10 revolutions without a correction
    relearned = [x for _, x in d[first3 + 6:] if x["LearnState"] == 3]       # 2 revolutions learned again
    assert relearned and all(abs(x["OffsetSin"]) <= 0.004 for x in relearned)
    assert states[-1] == 1                              # the hold-off over: learning, nothing to apply


def test_a_clean_sensor_diag_stays_as_it_was():
    """Nothing is applied on a clean sensor (LearnState stays 1); its DIAG values are within one resolution step
    of those without learning (the learned model instead of the 100 ms fit: both about 0), Amplitude,
    ResidualRms and FaultCode identical, and the other outputs byte for byte the same."""
    cfg, on = engine()
    _, off = engine(learning=False)
    f = frames_for(cfg, 3.0, speed=100.0)
    oon, ooff = on.on_frames(f), off.on_frames(f)
    assert [bytes(m.data) for m in oon if m.arbitration_id != DIAG.frame_id] == \
        [bytes(m.data) for m in ooff if m.arbitration_id != DIAG.frame_id]
    don, doff = diag_frames(oon, 0.0), diag_frames(ooff, 0.0)
    assert len(don) == len(doff) > 20
    for (_, a), (_, b) in zip(don, doff):
        assert a["LearnState"] == 1 and b["LearnState"] == 0
        for k in ("Amplitude", "ResidualRms", "FaultCode"):
            assert a[k] == b[k]
        for p in MODEL:
            assert abs(a[p] - b[p]) <= LSB[p] + 1e-9, (p, a[p], b[p])


def test_learning_off_gives_learn_state_0_and_the_window_fit_exactly():
    """Learning off: every WHEEL_DIAG is the ellipse fit of the last 100 received samples (the calibrated ones,
    here raw), with FaultCode 0 and LearnState 0 - the payload as before learning existed."""
    cfg, core = engine(learning=False)
    f = frames_for(cfg, 1.5, EFFECTS, speed=100.0)
    outs = core.on_frames(f)
    sc = [(m.timestamp, SINCOS.decode(m.data)) for m in f if m.arbitration_id == SINCOS.frame_id]
    ts = np.array([t for t, _ in sc])
    sin = np.array([[d["Sin0"], d["Sin1"]] for _, d in sc]).ravel()
    cos = np.array([[d["Cos0"], d["Cos1"]] for _, d in sc]).ravel()
    reference = enc.Encoder()
    n = 0
    for m in outs:
        if m.arbitration_id != DIAG.frame_id:
            continue
        k = 2 * int(np.searchsorted(ts, m.timestamp, side="right"))   # samples received up to this frame
        model = np.empty(7)
        ellipse_fit_kernel(sin[max(0, k - 100):k], cos[max(0, k - 100):k], model)
        want = reference.diag("FL", m.timestamp, dict(zip(enc.DIAG_FIELDS, model)), 0, 0)
        assert bytes(m.data) == bytes(want.data), m.timestamp
        assert DIAG.decode(m.data, decode_choices=False)["LearnState"] == 0
        n += 1
    assert n >= 14


def test_an_encoder_only_wheel_has_no_learn_state():
    cfg, core = engine(sensors="encoder")
    d = diag_frames(core.on_frames(frames_for(cfg, 1.0)), 0.0)
    assert d and all(x["LearnState"] == 0 for _, x in d)


def test_a_dbc_without_learn_state_still_sends_diag():
    """A DBC from before LearnState (FaultCode 6 bits): the compiled encoder sends without it."""
    import cantools
    text = Path(default_dbc_path()).read_text()
    text = "\n".join(line for line in text.splitlines() if " LearnState " not in line)
    text = text.replace("FaultCode : 58|4@1+ (1,0) [0|15]", "FaultCode : 58|6@1+ (1,0) [0|63]")
    old = cantools.database.load_string(text, database_format="dbc")
    e = enc.Encoder(old)
    msg = e.diag("FL", 0.0, {"Amplitude": 4.5}, 12, 3)
    d = old.get_message_by_name("WHEEL_DIAG_FL").decode(msg.data, decode_choices=False)
    assert d["FaultCode"] == 12 and d["Amplitude"] == pytest.approx(4.5)
    assert DIAG.decode(enc.Encoder().diag("FL", 0.0, {}, 7, 3).data, decode_choices=False)["LearnState"] == 3


# ---------------------------------------------------------------- simulate: a slow drift
def test_the_simulated_drift_starts_at_drift_from_and_is_linear():
    class Spin:                      # 2 electrical revolutions per 0.2 s, exactly
        @staticmethod
        def at(t):
            return (2 * math.pi * np.asarray(t) / 0.1,)
    t = np.arange(0.0, 4.0, 1e-3)
    s = SinCosSensor(noise=0.0, drift_from=1.0, drift_offset_sin=0.01, drift_gain_cos=0.02)
    rs, rc, _ = s.sample(Spin, t, np.random.default_rng(0))
    sin, cos = rs * 0.0025, rc * 0.0025
    per = 100                        # one revolution of samples: its mean is the offset, its peak the gain
    for k0 in range(0, len(t), per):
        tm = t[k0 + per // 2]
        dt = max(tm - 1.0, 0.0)
        assert np.mean(sin[k0:k0 + per]) == pytest.approx(0.01 * dt, abs=0.004 if 0.9 < tm < 1.1 else 0.002)
        assert np.max(np.abs(cos[k0:k0 + per])) == pytest.approx(4.5 * (1 + 0.02 * max(t[k0] - 1.0, 0.0)),
                                                                 abs=0.01)


def test_the_learned_offsets_and_gains_follow_a_slow_drift():
    """Offset drifting 2 mV/s and the cosine gain 0.1 %/s from 2 s on, 30 rad/s: the DIAG (applied) follows the
    truth within the forgetting's lag (about 10 revolutions of drift) plus a resolution step; a model frozen
    at the drift's start would be 16 mV off at the end."""
    rate, gain_rate, start = 0.002, 0.001, 2.0
    cfg, core = engine()
    f = frames_for(cfg, 10.0, {**EFFECTS, "sincos.drift_from": start, "sincos.drift_offset_sin": rate,
                               "sincos.drift_gain_cos": gain_rate})
    d = diag_frames(core.on_frames(f), f[0].timestamp)
    lag_s = 10 * REV
    applied = [(t, x) for t, x in d if x["LearnState"] == 2]
    assert applied and applied[0][0] < start and all(x["LearnState"] == 2 for t, x in d if t > start)
    assert wheel_report(core, "FL")["counters"]["restarts"] == 0
    for t, x in applied:
        since = max(t - start, 0.0)
        assert abs(x["OffsetSin"] - (0.08 + rate * since)) <= rate * lag_s + LSB["OffsetSin"], (t, x["OffsetSin"])
        g_s, g_c = 1.03, 1.0 + gain_rate * since
        want = 100 * (g_c / (0.5 * (g_s + g_c)) - 1)
        assert abs(x["GainCos"] - want) <= 100 * gain_rate * lag_s / 2 + 2 * LSB["GainCos"], (t, x["GainCos"])
    end_t, end = applied[-1]
    assert end["OffsetSin"] - 0.08 > 0.5 * rate * (end_t - start)        # it moved with the sensor


@pytest.mark.parametrize("effect,named", [("sincos.drift_offset_sin=2", "-0.5 .. 0.5 V/s"),
                                          ("sincos.drift_from=-1", "drift_from"),
                                          ("sincos.drift_gain_sin=0.5", "drift_gain_sin"),
                                          ("sincos.drift_offst_cos=0.01", "drift_offst_cos"),
                                          ("sincos.drift_offset_cos=nan", "finite")])
def test_bad_drift_keys_are_one_line_and_exit_2(tmp_path, effect, named):
    p = subprocess.run([CLI, "simulate", "--scenario", "constant", "--duration",
                        "0.5", "--out", str(tmp_path / "x.log"), "--effect", effect],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1 and named in errors[0], p.stderr
    assert not (tmp_path / "x.log").exists()


# ---------------------------------------------------------------- analyze: learned vs offline
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A replay with learning on, merged with its input (what `run --record` writes): FL with the effects."""
    d = tmp_path_factory.mktemp("learned")
    cfg, core = engine()
    f = frames_for(cfg, 6.0, {f"FL.{k}": v for k, v in EFFECTS.items()})
    outs = core.on_frames(f)
    write_log(str(d / "with.log"), sorted(list(f) + list(outs), key=lambda m: m.timestamp))
    write_log(str(d / "inputs.log"), f)
    return d


def test_analyze_reports_learned_against_offline(recorded):
    from gateway.analysis.learned import TOLERANCE
    from gateway.analysis.run import analyze
    r = analyze(str(recorded / "with.log"), str(recorded / "rep"), plots=False)
    sec = r["learned_vs_offline"]
    e = sec["wheels"]["FL"]
    assert sec["summary"].startswith("1 wheel")
    assert e["verdict"].startswith("agree"), e
    for p in MODEL:
        assert abs(e["learned"][p] - TRUTH[p]) <= 2 * LSB[p] + 1e-9
        assert abs(e["offline"][p] - TRUTH[p]) <= TOLERANCE[p] / 2, (p, e["offline"][p])
        assert abs(e["difference"][p]) <= TOLERANCE[p] / 2, (p, e["difference"][p])
    assert 0.2 < e["converged_t"] < 2.0 and e["last_t"] > 5.5
    saved = json.loads((recorded / "rep" / "report.json").read_text())["learned_vs_offline"]
    assert saved["wheels"]["FL"]["verdict"] == e["verdict"]
    md = (recorded / "rep" / "report.md").read_text()
    assert "learned by the gateway vs found offline" in md and "Verdict: agree" in md


def test_analyze_says_when_there_is_no_learned_state(recorded):
    from gateway.analysis.run import analyze
    r = analyze(str(recorded / "inputs.log"), str(recorded / "rep_inputs"), plots=False)
    assert r["learned_vs_offline"] == {"summary": "no learned state in this log", "wheels": {}}
    assert "No learned state in this log" in (recorded / "rep_inputs" / "report.md").read_text()


def test_a_wrong_learned_model_is_reported_as_differing(recorded):
    """The verdict can fail: the same log with the gateway's OffsetSin shifted by 10 mV in every DIAG frame."""
    from gateway.analysis.learned import compare, gateway_learned
    from gateway.analysis.io import read_frames
    frames = read_frames(str(recorded / "with.log"))
    fr = frames[DIAG.frame_id]
    for k in range(len(fr)):
        d = DIAG.decode(bytes(fr.data[k]), decode_choices=False)
        d["OffsetSin"] += 0.010
        fr.data[k] = np.frombuffer(DIAG.encode(d), np.uint8)
    learned = gateway_learned(frames, DB, 0.0)
    cal = {"wheels": {"FL": {"sincos": {"offset_sin": 0.08, "gain_ratio": 1.03, "quadrature": math.radians(2)}}}}
    v = compare(learned, cal)["wheels"]["FL"]
    assert v["verdict"].startswith("differ: OffsetSin by +0.01"), v["verdict"]
    v = compare(learned, cal, analysed=set())
    assert v["wheels"]["FL"]["verdict"] == "no offline Sin-Cos fit of this wheel to compare with"
    assert "offline" not in v["wheels"]["FL"]
