"""Online Sin-Cos calibration (gateway/engine/learn.py): what it learns, when it may learn, and its state files.

The safety rules (withdrawal, sensor change, motion not learned) are in tests/test_learning_safety.py."""
import json
import math

import numpy as np
import pytest

from gateway.codec import default_dbc_path, load_dbc
from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.engine import learn as L
from gateway.faults import Fault
from gateway.learning_state import LearningStore, wheel_arrays, wheel_report
from gateway.outputs import decode_outputs
from gateway.sim import faults as inject
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for
from gateway.sim.scenarios import WheelMotion

EFFECTS = {"sincos.offset_sin": 0.08, "sincos.gain_sin": 1.03, "sincos.quadrature": math.radians(2.0)}
HARMONIC = {**EFFECTS, "sincos.harmonic3": 0.01}


def engine(sensors="sincos+encoder", periods=1, learning=True, tmp=None, calibration=None):
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors=sensors, periods=periods)})
    core = GatewayCore(cfg, calibration=calibration)
    store = LearningStore(core, tmp or "/nonexistent-learning-dir", enabled=learning)
    return cfg, core, store


def frames_for(cfg, scenario="constant", duration=2.0, speed=30.0, effects=None, seed=2):
    sc = make_scenario(scenario, duration, speed=speed)
    return generate_frames(sc, sensors_for(cfg, effects or {}), seed=seed)


def test_learns_offset_gain_and_quadrature_with_their_uncertainty():
    cfg, core, _ = engine()
    core.on_frames(frames_for(cfg, effects=EFFECTS))
    r = wheel_report(core, "FL")
    got, sig = r["learned"], r["sigma"]
    # gains are relative to the mean amplitude: 1.03 / 1.015 - 1 = 1.478 %, and -1.478 % for the cosine
    want = {"offset_sin": 0.08, "offset_cos": 0.0, "gain_sin": 1.478, "gain_cos": -1.478, "quadrature": 2.0}
    for k, v in want.items():
        assert abs(got[k] - v) < max(6 * sig[k], 1e-3), (k, got[k], sig[k])
        assert 0 < sig[k] < {"offset_sin": 0.002, "offset_cos": 0.002}.get(k, 0.1), (k, sig[k])
    assert r["state"] == "converged"
    assert set(r["applied"]) == {"offset_sin", "gain_sin", "gain_cos", "quadrature"}   # offset_cos is 0: not
    assert r["counters"]["revolutions_learned"] >= 8 and r["counters"]["withdrawn"] == 0


def test_learns_the_3rd_harmonic_beside_the_other_effects_and_reports_it():
    """The issue's Sin-Cos effects with a 1 % 3rd harmonic: the harmonic is learned as one (the gains as the
    sensor's 1.48 %, not the ellipse's 0.48 %), applied, and the speed error is that of the clean sensor."""
    cfg, core, _ = engine()
    f = frames_for(cfg, duration=3.0, effects=HARMONIC)
    outs = core.on_frames(f)
    r = wheel_report(core, "FL")
    # + 0.06 %: second order, the harmonic times the 2 deg quadrature (0.035 %) and the 1.5 % gain
    assert abs(r["learned"]["harmonic3_re"] - 1.0) < 3 * r["sigma"]["harmonic3_re"] + 0.06, r
    assert abs(r["learned"]["harmonic3_im"]) < 3 * r["sigma"]["harmonic3_im"] + 0.06, r
    assert set(r["applied"]) == {"offset_sin", "gain_sin", "gain_cos", "quadrature", "harmonic3"}
    lf, _ = wheel_arrays(core, "FL")
    assert abs(1 / lf[L.LF_TARGET + 2] - 1 - 0.01478) < 0.001       # the sensor's gain, harmonic apart
    clean = GatewayCore(cfg)
    LearningStore(clean, "/nonexistent-learning-dir")
    t0 = f[0].timestamp
    rmse = {}
    for name, o in (("learned", outs), ("clean", clean.on_frames(frames_for(cfg, duration=3.0)))):
        c = decode_outputs(o)["FL"]
        m = (c["t"] - t0 > 2.0) & np.isfinite(c["speed"])
        rmse[name] = math.sqrt(float(np.mean((c["speed"][m] - 30.0) ** 2)))
    assert rmse["learned"] < 1.10 * rmse["clean"], rmse


def test_learns_a_channel_delay_on_a_speed_ramp():
    """50 us channel delay, the wheel accelerating 10 -> 150 rad/s: learned as a delay (not a quadrature that
    lags the speed), within 3 sigma, and applied."""
    cfg, core, _ = engine()
    t = np.linspace(0.0, 6.0, 6001)
    omega = 10.0 + 140.0 * t / 6.0
    sc = make_scenario("constant", 6.0, speed=10.0)
    for pos in sc.wheels:
        sc.wheels[pos] = WheelMotion(t, omega, np.full_like(t, 140.0 / 6.0))
    core.on_frames(generate_frames(sc, sensors_for(cfg, {"sincos.channel_delay": 50e-6}), seed=3))
    r = wheel_report(core, "FL")
    assert abs(r["learned"]["channel_delay"] - 50.0) < 3 * r["sigma"]["channel_delay"], r
    assert r["sigma"]["channel_delay"] < 10.0 and "channel_delay" in r["applied"], r


def test_the_uncertainty_is_honest_over_seeds():
    """The learned offset scatters over noise seeds about as its sigma says (not 3x more, not 3x less)."""
    vals, sigs = [], []
    for seed in range(6):
        cfg, core, _ = engine()
        core.on_frames(frames_for(cfg, duration=1.0, effects=EFFECTS, seed=seed))
        r = wheel_report(core, "FL")
        vals.append(r["learned"]["offset_cos"])
        sigs.append(r["sigma"]["offset_cos"])
    spread, sigma = float(np.std(vals, ddof=1)), float(np.mean(sigs))
    assert sigma / 3 < spread < 3 * sigma, (spread, sigma)


def test_nothing_is_learned_while_a_fault_is_active():
    cfg, core, _ = engine()
    f = frames_for(cfg, duration=1.5, effects=EFFECTS)
    core.on_frames(inject.set_status(f, "FL", 0.0, 9.0, 2))   # SUPPLY_FAULT the whole run
    faulted = wheel_report(core, "FL")["counters"]
    cfg, core, _ = engine()
    core.on_frames(f)
    assert faulted["revolutions_learned"] == 0 and faulted["revolutions_rejected"] >= 5
    assert wheel_report(core, "FL")["counters"]["revolutions_learned"] >= 5   # the same data without the fault


def test_no_learning_without_a_full_revolution():
    """A wheel rocking back and forth (+-4 rad/s, 4 s period: +-2.5 rad, 5.1 rad end to end) sweeps the same
    arcs again and again: a per-sample fit would learn from an arc; here no revolution ever completes. With
    +-5 rad/s (6.4 rad end to end) the swing covers the circle and is learned from."""
    learned = {}
    for amplitude in (4.0, 5.0):
        cfg, core, _ = engine()
        sc = make_scenario("reverse", 8.0)
        for pos, m in sc.wheels.items():
            sc.wheels[pos] = WheelMotion(m.t, m.omega * amplitude / 5.0, m.alpha * amplitude / 5.0)
        core.on_frames(generate_frames(sc, sensors_for(cfg, EFFECTS), seed=2))
        learned[amplitude] = wheel_report(core, "FL")
    assert learned[4.0]["counters"]["revolutions_learned"] == 0 and learned[4.0]["applied"] == []
    assert learned[5.0]["counters"]["revolutions_learned"] >= 1


def test_no_learning_above_the_speed_range():
    cfg, core, _ = engine()
    core.on_frames(frames_for(cfg, "constant", 0.6, speed=400.0, effects=EFFECTS))
    r = wheel_report(core, "FL")["counters"]
    assert r["revolutions_learned"] == 0 and r["revolutions_rejected"] >= 20


def test_learning_off_changes_nothing():
    cfg, on, _ = engine()
    _, off, _ = engine(learning=False)
    f = frames_for(cfg, duration=1.0, effects=EFFECTS)
    out_off = off.on_frames(f)
    assert wheel_report(off, "FL")["counters"]["revolutions_learned"] == 0
    cfg2 = GatewayConfig(wheels={"FL": WheelSpec("FL")})
    plain = GatewayCore(cfg2)
    lf, li = wheel_arrays(plain, "FL")
    li[L.LI_ENABLED] = 0
    assert [bytes(m.data) for m in plain.on_frames(f)] == [bytes(m.data) for m in out_off]
    out_on = on.on_frames(f)
    assert [bytes(m.data) for m in out_on] != [bytes(m.data) for m in out_off]


def test_a_clean_sensor_is_left_alone():
    """Four clean wheels: whatever noise makes of the learned values stays below what is applied, so the
    outputs are those of a gateway without learning, byte for byte (a replay from a cold start reproduces them)
    - all but WHEEL_DIAG, which says that learning is on and carries the learned model
    (tests/test_learning_visible.py: within a resolution step of the window fit)."""
    cfg = GatewayConfig()
    f = generate_frames(make_scenario("constant", 4.0, speed=60.0), sensors_for(cfg), seed=8)
    diag = {load_dbc(default_dbc_path()).get_message_by_name(f"WHEEL_DIAG_{pos}").frame_id for pos in cfg.wheels}
    outs = {}
    for learning in (True, False):
        core = GatewayCore(cfg)
        LearningStore(core, "/nonexistent-learning-dir", enabled=learning)
        outs[learning] = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in core.on_frames(f)
                          if m.arbitration_id not in diag]
        if learning:
            for pos in cfg.wheels:
                r = wheel_report(core, pos)
                assert r["applied"] == [] and r["counters"]["revolutions_learned"] >= 30, (pos, r)
    assert outs[True] == outs[False]


def test_periods_two_learns_per_electrical_revolution():
    cfg, core, _ = engine(periods=2)
    core.on_frames(frames_for(cfg, duration=1.0, effects=EFFECTS))
    r = wheel_report(core, "FL")
    assert r["counters"]["revolutions_learned"] >= 8 and abs(r["learned"]["offset_sin"] - 0.08) < 0.002


# ---------------------------------------------------------------- state files
def test_state_is_saved_atomically_and_loaded_into_a_new_engine(tmp_path):
    """With the 3rd harmonic too: its sums and the delay regression's are saved slots (the delay regression has
    its revolutions but no spread of speed at 30 rad/s: no delay)."""
    cfg, core, store = engine(tmp=tmp_path)
    f = frames_for(cfg, duration=2.0, effects=HARMONIC)
    core.on_frames(f)
    store.save()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learning-FL.json"]   # no temporary file left
    doc = json.loads((tmp_path / "learning-FL.json").read_text())
    assert doc["report"]["state"] == "converged"
    _, core2, store2 = engine(tmp=tmp_path)
    assert store2.load() == ["FL"]
    lf1, li1 = wheel_arrays(core, "FL")
    lf2, li2 = wheel_arrays(core2, "FL")
    np.testing.assert_array_equal(lf1[:L.LF_SAVED_END], lf2[:L.LF_SAVED_END])
    np.testing.assert_array_equal(lf2[L.LF_APPLIED:L.LF_APPLIED + L.NCORR], lf1[L.LF_TARGET:L.LF_TARGET + L.NCORR])
    loaded = wheel_report(core2, "FL")
    assert loaded["applied"] == wheel_report(core, "FL")["applied"] and "harmonic3" in loaded["applied"]
    assert abs(loaded["learned"]["harmonic3_re"] - 1.0) < 0.1 and lf2[L.LF_D + L.D_N] > 5
    # the restarted gateway goes on from what it knew (the same sensor: no restart, no fault)
    core2.on_frames(frames_for(cfg, duration=0.5, effects=HARMONIC, seed=9))
    r = wheel_report(core2, "FL")
    assert r["counters"]["restarts"] == 0 and r["state"] == "converged"
    assert r["revolutions"] == wheel_report(core, "FL")["revolutions"] + r["counters"]["revolutions_learned"]
    assert core2.wheels["FL"].faults.raised[Fault.SENSOR_CHANGED] == 0


def test_state_of_another_configuration_is_not_loaded(tmp_path, caplog):
    cfg, core, store = engine(tmp=tmp_path)
    core.on_frames(frames_for(cfg, duration=1.0, effects=EFFECTS))
    store.save()
    _, core2, store2 = engine(tmp=tmp_path, periods=2)
    assert store2.load() == []
    assert "periods differs" in caplog.text
    from gateway.calibration import SinCosCorrection, WheelCalibration
    cal = {"FL": WheelCalibration("FL", sincos=SinCosCorrection(offset_sin=0.05))}
    _, core3, store3 = engine(tmp=tmp_path, calibration=cal)
    assert store3.load() == [] and "calibration differs" in caplog.text
    assert wheel_report(core3, "FL")["revolutions"] == 0


def test_a_damaged_state_file_is_named_and_ignored(tmp_path, caplog):
    (tmp_path / "learning-FL.json").write_text('{"format": 1, "lf": [1, 2')
    _, core, store = engine(tmp=tmp_path)
    assert store.load() == []
    assert "learning-FL.json" in caplog.text and "learning from nothing" in caplog.text


def test_reset_forgets_and_deletes(tmp_path):
    cfg, core, store = engine(tmp=tmp_path)
    core.on_frames(frames_for(cfg, duration=1.0, effects=EFFECTS))
    store.save()
    store.reset()
    assert not (tmp_path / "learning-FL.json").exists()
    r = wheel_report(core, "FL")
    assert r["revolutions"] == 0 and r["applied"] == [] and r["enabled"]


def test_saves_every_minute(tmp_path):
    _, core, store = engine(tmp=tmp_path)
    assert not store.maybe_save(100.0) and not store.maybe_save(159.0)
    assert not (tmp_path / "learning-FL.json").exists()
    assert store.maybe_save(160.5) and (tmp_path / "learning-FL.json").exists()
    assert not store.maybe_save(170.0)


@pytest.mark.parametrize("sensors", ["sincos", "encoder"])
def test_one_sensor_wheels(sensors, tmp_path):
    cfg, core, store = engine(sensors=sensors, tmp=tmp_path)
    core.on_frames(frames_for(cfg, duration=1.0, effects=EFFECTS if sensors == "sincos" else {}))
    store.save()
    assert store.positions == ["FL"]      # the tone wheel's tooth table is learned and saved too
    doc = json.loads((tmp_path / "learning-FL.json").read_text())
    assert (doc["report"] is None) == (sensors == "encoder") and (doc["tone_wheel"] is None) == (sensors == "sincos")


def test_withdrawals_are_logged_once_each(tmp_path, caplog):
    _, core, store = engine(tmp=tmp_path)
    lf, li = wheel_arrays(core, "FL")
    li[L.LI_CNT + L.C_WITHDRAWN] = 2
    assert store.log_withdrawals() == 2 and store.log_withdrawals() == 0
    assert caplog.text.count("FL learned Sin-Cos correction withdrawn") == 1
