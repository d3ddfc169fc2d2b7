"""The online calibration's safety rules (gateway/engine/learn.py), each shown failing with the rule off.

- a correction that is worse than none (against the tone wheel, or the radius without one) is withdrawn;
- a sudden change of the learned parameters restarts learning and raises SENSOR_CHANGED;
- real wheel motion (a 14 Hz torsional oscillation, ABS cycling) is not learned, and raises nothing."""
import math

import numpy as np
import pytest

from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.engine import learn as L
from gateway.faults import Fault
from gateway.learning_state import LearningStore, wheel_arrays, wheel_report
from gateway.outputs import decode_outputs
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for

EFFECTS = {"sincos.offset_sin": 0.08, "sincos.gain_sin": 1.03, "sincos.quadrature": math.radians(2.0)}
SPEED = 30.0
REV = 2 * math.pi / SPEED   # s per revolution


def engine(sensors="sincos+encoder"):
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors=sensors)})
    core = GatewayCore(cfg)
    LearningStore(core, "/nonexistent-learning-dir")
    return cfg, core


def frames_for(cfg, duration, effects=None, seed=4, scenario="constant"):
    return generate_frames(make_scenario(scenario, duration, speed=SPEED), sensors_for(cfg, effects or {}), seed=seed)


def speed_rmse(outs, t0, t1, start):
    c = decode_outputs(outs)["FL"]
    t = c["t"] - start
    m = (t >= t0) & (t < t1) & np.isfinite(c["speed"])
    return math.sqrt(float(np.mean((c["speed"][m] - SPEED) ** 2)))


# ---------------------------------------------------------------- withdrawal
def wrong_learned_state(sensors):
    """A learned state for a sensor with a 0.08 V offset, 1000 times as heavy as a real one (slow to forget):
    a state file from before the sensor was repaired, say."""
    cfg, core = engine(sensors)
    core.on_frames(frames_for(cfg, 2.0, EFFECTS))
    lf, li = wheel_arrays(core, "FL")
    assert "offset_sin" in wheel_report(core, "FL")["applied"]
    return lf[:L.LF_SAVED_END].copy() * np.where(np.arange(L.LF_SAVED_END) <= L.LF_W, 1000.0, 1.0), \
        li[:L.LI_SAVED_END].copy()


@pytest.mark.parametrize("sensors,verdict", [("sincos+encoder", "compared_tone_wheel"), ("sincos", "compared")])
def test_a_correction_worse_than_none_is_withdrawn(sensors, verdict):
    saved_f, saved_i = wrong_learned_state(sensors)
    results = {}
    for rule in (True, False):
        cfg, core = engine(sensors)
        lf, li = wheel_arrays(core, "FL")
        lf[:L.LF_SAVED_END], li[:L.LI_SAVED_END] = saved_f, saved_i
        lf[L.LF_APPLIED:L.LF_APPLIED + L.NCORR] = lf[L.LF_TARGET:L.LF_TARGET + L.NCORR]
        li[L.LI_APPLYING] = 1
        lf[L.LF_K_JUMP] = math.inf            # this test is about the other rule
        if not rule:
            lf[L.LF_WORSE_MARGIN] = math.inf
        f = frames_for(cfg, 2.0)              # the sensor is clean now
        outs = core.on_frames(f)
        results[rule] = (wheel_report(core, "FL"), speed_rmse(outs, 6 * REV, 2.0, f[0].timestamp))
    (with_rule, rmse_with), (without, rmse_without) = results[True], results[False]
    assert with_rule["counters"]["withdrawn"] == 1 and with_rule["counters"][verdict] >= 2
    assert with_rule["applied"] == [] and with_rule["state"] == "withdrawn"
    assert without["counters"]["withdrawn"] == 0 and "offset_sin" in without["applied"]
    assert rmse_without > 2 * rmse_with, (rmse_with, rmse_without)


def test_a_good_correction_is_kept():
    cfg, core = engine()
    core.on_frames(frames_for(cfg, 4.0, EFFECTS))
    r = wheel_report(core, "FL")["counters"]
    assert r["compared_tone_wheel"] >= 10 and r["withdrawn"] == 0


# ---------------------------------------------------------------- sudden change
STEP_AT = 2.0


@pytest.mark.parametrize("rule", [True, False])
def test_a_sensor_change_restarts_learning_and_raises_a_fault(rule):
    cfg, core = engine()
    if not rule:
        wheel_arrays(core, "FL")[0][L.LF_K_JUMP] = math.inf
    f = frames_for(cfg, 4.0, {**EFFECTS, "sincos.step_at": STEP_AT, "sincos.step_offset_sin": 0.05})
    outs = core.on_frames(f)
    r = wheel_report(core, "FL")
    raised = core.wheels["FL"].faults.raised[Fault.SENSOR_CHANGED]
    c = decode_outputs(outs)["FL"]
    after = c["diag_t"] - f[0].timestamp > STEP_AT
    if rule:
        assert r["counters"]["restarts"] == 1 and raised == 1
        assert Fault.SENSOR_CHANGED in set(c["fault"][after].astype(int))
        assert np.all(c["fault"][c["diag_t"] - f[0].timestamp < STEP_AT] == 0)
        assert abs(r["learned"]["offset_sin"] - 0.13) < 0.002    # re-learned from the new sensor alone
    else:
        assert r["counters"]["restarts"] == 0 and raised == 0 and np.all(c["fault"] == 0)


def test_no_false_sensor_change_on_a_long_steady_run():
    cfg, core = engine()
    core.on_frames(frames_for(cfg, 6.0, EFFECTS, seed=11))
    r = wheel_report(core, "FL")["counters"]
    assert r["restarts"] == 0 and r["revolutions_learned"] >= 25
    assert core.wheels["FL"].faults.raised[Fault.SENSOR_CHANGED] == 0


# ---------------------------------------------------------------- motion is not learned
def test_a_torsional_oscillation_is_not_learned():
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL")})
    sc = make_scenario("torsional", 3.0)
    rmse = {}
    for learning in (True, False):
        for name, eff in (("clean", {}), ("effects", EFFECTS)):
            core = GatewayCore(cfg)
            LearningStore(core, "/nonexistent-learning-dir", enabled=learning)
            f = generate_frames(sc, sensors_for(cfg, eff), seed=6)
            outs = core.on_frames(f)
            c = decode_outputs(outs)["FL"]
            t = c["t"]                    # frames stamped at true time (generate_frames' t0 = 0)
            m = (t > 0.5) & np.isfinite(c["speed"])
            # the value describes about 5.2 ms before its frame (estimator delay + transport)
            err = c["speed"][m] - sc.wheels["FL"].at(t[m] - 0.0052)[1]
            rmse[learning, name] = math.sqrt(float(np.mean(err ** 2)))
            r = wheel_report(core, "FL")
            if learning and name == "clean":
                assert r["applied"] == [] and r["counters"]["restarts"] == 0
            if learning and name == "effects":
                assert abs(r["learned"]["offset_sin"] - 0.08) < 0.002 and abs(r["learned"]["quadrature"] - 2.0) < 0.1
    assert abs(rmse[True, "clean"] / rmse[False, "clean"] - 1) < 0.02, rmse
    assert rmse[True, "effects"] < 0.5 * rmse[False, "effects"], rmse


def test_abs_cycling_raises_nothing_on_clean_sensors():
    cfg = GatewayConfig()
    core = GatewayCore(cfg)
    LearningStore(core, "/nonexistent-learning-dir")
    f = generate_frames(make_scenario("abs"), sensors_for(cfg), seed=1)
    core.on_frames(f)
    for pos in ("FL", "FR", "RL", "RR"):
        r = wheel_report(core, pos)["counters"]
        assert r["restarts"] == 0 and r["withdrawn"] == 0 and wheel_report(core, pos)["applied"] == [], (pos, r)
        assert core.wheels[pos].faults.raised[Fault.SENSOR_CHANGED] == 0


# ---------------------------------------------------------------- never worse, whatever the sensor has
NOT_AN_ELLIPSE = {"eccentric_magnet": {"FL.sincos.amplitude_revolution": 0.02}}
AFFINE = {"offset_gain_quadrature": EFFECTS, "channel_delay": {"FL.sincos.channel_delay": 2e-4}}
HARMONIC = {"harmonic3": {"FL.sincos.harmonic3": 0.01}}


@pytest.mark.parametrize("sensors", ["sincos+encoder", "sincos"])
@pytest.mark.parametrize("name", sorted({**NOT_AN_ELLIPSE, **AFFINE, **HARMONIC}))
def test_never_worse_than_without_learning_on_an_abs_stop(sensors, name):
    """The ABS stop (slip cycling, 500-1500 rad/s^2) with each effect: learning never makes the speed error
    against the truth worse; what the model describes it reduces, what it does not (an eccentric magnet looks
    like an offset) it withdraws without applying it. A 3rd harmonic (to the ellipse a gain mismatch) is
    learned from the angle, which the slip cycling disturbs: never worse, better where it is applied."""
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors=sensors)})
    sc = make_scenario("abs")
    eff = {**NOT_AN_ELLIPSE, **AFFINE, **HARMONIC}[name]
    f = generate_frames(sc, sensors_for(cfg, {k.replace("FL.", "") if k.startswith("FL.") else k: v
                                              for k, v in eff.items()}), seed=2)
    rmse = {}
    for learning in (True, False):
        core = GatewayCore(cfg)
        LearningStore(core, "/nonexistent-learning-dir", enabled=learning)
        c = decode_outputs(core.on_frames(f))["FL"]
        v = (c["quality"] <= 1) & np.isfinite(c["speed"]) & (c["t"] > 0.2)
        err = c["speed"][v] - sc.wheels["FL"].at(c["t"][v] - 0.0052)[1]   # frames stamped at true time
        rmse[learning] = math.sqrt(float(np.mean(err ** 2)))
        if learning:
            r = wheel_report(core, "FL")
    assert r["counters"]["restarts"] == 0
    if name in NOT_AN_ELLIPSE:
        assert r["applied"] == [] and r["counters"]["withdrawn"] >= 1
        assert rmse[True] == rmse[False]
    elif name in HARMONIC:
        assert rmse[True] <= rmse[False], rmse
        assert set(r["applied"]) <= {"harmonic3"} or "harmonic3" in r["applied"], r   # no gain in its place
    else:
        assert rmse[True] < 0.8 * rmse[False], rmse


# ---------------------------------------------------------------- replay = live
def test_the_harmonic_and_delay_state_is_in_the_arrays_whatever_the_chunking():
    """A speed ramp with a 3rd harmonic and a channel delay (both applied, with the calibration kernel's speed
    tracker): the whole log at once and in chunks of 37 frames give the same outputs byte for byte."""
    from gateway.sim.scenarios import WheelMotion
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL")})
    t = np.linspace(0.0, 4.0, 4001)
    sc = make_scenario("constant", 4.0, speed=20.0)
    for pos in sc.wheels:
        sc.wheels[pos] = WheelMotion(t, 20.0 + 30.0 * t, np.full_like(t, 30.0))
    f = generate_frames(sc, sensors_for(cfg, {**EFFECTS, "sincos.harmonic3": 0.01, "sincos.channel_delay": 50e-6}),
                        seed=5)
    outs = []
    for chunk in (len(f), 37):
        core = GatewayCore(cfg)
        LearningStore(core, "/nonexistent-learning-dir")
        got = []
        for k in range(0, len(f), chunk):
            got += [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in core.on_frames(f[k:k + chunk])]
        outs.append(got)
        r = wheel_report(core, "FL")
    assert {"harmonic3", "channel_delay"} <= set(r["applied"]), r
    assert outs[0] == outs[1]
