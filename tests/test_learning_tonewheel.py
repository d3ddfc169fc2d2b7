"""The online tone-wheel calibration (gateway/engine/learn_pitch.py): the per-tooth angle error table learned
from the edge times alone, its tooth index kept through wraps and lost frames and re-found after a jump, and
its safety rules (each shown failing with the rule off)."""
import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from gateway.codec import load_dbc
from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.engine import learn_pitch as P
from gateway.engine import wheel as W
from gateway.faults import Fault
from gateway.engine.learn_pitch import pitch_arrays, pitch_report
from gateway.learning_state import LearningStore
from gateway.outputs import decode_outputs
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for

TEETH = {"encoder.pitch_error": 0.02, "encoder.eccentricity": 0.003}
PPR = 48
PITCH = 2 * math.pi / PPR


def engine(sensors="encoder", estimator="", learning=True, directory="/nonexistent-learning-dir"):
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors=sensors, estimator=estimator)})
    core = GatewayCore(cfg)
    LearningStore(core, directory, enabled=learning)
    return cfg, core


def sim(cfg, duration, speed, effects=None, scenario="constant", seed=3):
    sens = sensors_for(cfg, effects or {})
    sc = make_scenario(scenario, duration, speed=speed)
    return sc, sens, generate_frames(sc, sens, seed=seed)


def true_table(tone_wheel) -> np.ndarray:
    """The simulated wheel's tooth angle errors (rad) by its own boundary index, mean removed."""
    k = np.arange(tone_wheel.ppr)
    err = np.random.default_rng(tone_wheel.seed).normal(0.0, tone_wheel.pitch_error, tone_wheel.ppr) \
        if tone_wheel.pitch_error else np.zeros(tone_wheel.ppr)
    e = err * PITCH + tone_wheel.eccentricity * np.sin(k * PITCH + tone_wheel.eccentricity_phase)
    return e - e.mean()


def learned(core):
    pf, pi = pitch_arrays(core, "FL")
    w = pf[P.PF_W:P.PF_W + PPR]
    sigma = np.sqrt(pf[P.PF_S:P.PF_S + PPR] / np.maximum(w, 1e-12) ** 2)
    return pf[P.PF_TABLE:P.PF_TABLE + PPR].copy(), sigma, pf, pi


def aligned(table, truth):
    """The truth rotated to the learned table's tooth numbering (the best circular correlation)."""
    s = max(range(PPR), key=lambda s: float(np.dot(table, np.roll(truth, -s))))
    return np.roll(truth, -s)


def first_harmonic(e):
    k = np.arange(len(e))
    return 2.0 / len(e) * abs(np.sum(e * np.exp(-2j * np.pi * k / len(e))))


def rmse(sc, outs, t0, t1, start, delay):
    c = decode_outputs(outs)["FL"]
    t = c["t"] - start
    m = (t >= t0) & (t < t1) & np.isfinite(c["speed"]) & (c["quality"] <= 1)
    truth = sc.wheels["FL"].at(t[m] - delay)[1]
    return math.sqrt(float(np.mean((c["speed"][m] - truth) ** 2)))


def edit_enc(frames, edit):
    """Frames with each ENC_FL frame passed through ``edit(t, fields) -> fields or None`` (None: dropped)."""
    db = load_dbc()
    msg = db.get_message_by_name("ENC_FL")
    out = []
    for m in frames:
        if m.arbitration_id != msg.frame_id:
            out.append(m)
            continue
        f = edit(m.timestamp - frames[0].timestamp, msg.decode(bytes(m.data)))
        if f is None:
            continue
        m2 = m.__class__(timestamp=m.timestamp, arbitration_id=m.arbitration_id, is_extended_id=False,
                         data=msg.encode(f))
        out.append(m2)
    return out


def counters(pi):
    return {n: int(pi[P.PI_CNT + j]) for j, n in enumerate(P.COUNTER_NAMES)}


# ---------------------------------------------------------------- learning
@pytest.mark.parametrize("speed,duration", [(10.0, 8.0), (100.0, 3.0)])
def test_pitch_errors_and_eccentricity_learned_within_sigma_from_cold(speed, duration):
    cfg, core = engine()
    _, sens, frames = sim(cfg, duration, speed, TEETH)
    core.on_frames(frames)
    table, sigma, pf, pi = learned(core)
    truth = aligned(table, true_table(sens["FL"].encoder))
    assert np.all(np.abs(table - truth) < 5 * sigma)          # every tooth
    assert math.sqrt(float(np.mean(((table - truth) / sigma) ** 2))) < 2.0
    assert np.all(sigma < 1e-4)
    # eccentricity = the table's first harmonic (the random pitch errors have one too: compare with the truth's)
    assert abs(pf[P.PF_ECC] - first_harmonic(truth)) < 3 * float(np.max(sigma))
    assert abs(first_harmonic(truth) - 0.003) < 0.001
    r = pitch_report(core, "FL")
    assert r["state"] == "converged" and r["applied"]
    assert r["table_rms_rad"] == pytest.approx(float(np.std(truth)), rel=0.05)


@pytest.mark.parametrize("speed", [10.0, 100.0])
def test_encoder_only_speed_within_10pct_of_clean_after_20_revolutions(speed):
    rev = 2 * math.pi / speed
    duration = 30.5 * rev + 0.2
    res = {}
    for case, effects, learning in (("clean", None, True), ("learning", TEETH, True), ("off", TEETH, False)):
        cfg, core = engine(learning=learning)
        sc, _, frames = sim(cfg, duration, speed, effects)
        outs = core.on_frames(frames)
        if case == "clean":
            c = decode_outputs(outs)["FL"]
            ok = np.isfinite(c["speed"])
            t = c["t"][ok] - frames[0].timestamp
            delay = min(np.arange(0.0, 0.02, 0.0002),
                        key=lambda d: float(np.mean((c["speed"][ok] - sc.wheels["FL"].at(t - d)[1]) ** 2)))
        res[case] = rmse(sc, outs, 20 * rev, 30 * rev, frames[0].timestamp, delay)
    # a clean tone wheel at constant speed is exact to the output's 0.01 rad/s: 10 % of it, or two of its steps
    assert res["learning"] <= max(1.10 * res["clean"], res["clean"] + 0.02), res
    assert res["off"] > 5 * res["learning"] and res["off"] > res["clean"] + 0.1, res   # the effect was there


def test_clean_tone_wheel_outputs_byte_for_byte_unchanged():
    """Every output frame but WHEEL_DIAG (its LearnState says whether learning is on) byte for byte; DIAG's fault."""
    diag = load_dbc().get_message_by_name("WHEEL_DIAG_FL").frame_id
    for sensors in ("encoder", "sincos+encoder"):
        outs = {}
        for learning in (True, False):
            cfg, core = engine(sensors, learning=learning)
            _, _, frames = sim(cfg, 4.0, 40.0)
            o = core.on_frames(frames)
            outs[learning] = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in o if m.arbitration_id != diag]
            outs[learning].append(decode_outputs(o)["FL"]["fault"].tolist())
            if learning:
                _, _, _, pi = learned(core)
                assert pi[P.PI_APPLY] == 0 and counters(pi)["revolutions_learned"] > 10
        assert outs[True] == outs[False]


def test_chunking_does_not_change_outputs_while_learning():
    cfg, core = engine()
    _, _, frames = sim(cfg, 3.0, 60.0, TEETH)
    whole = [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in core.on_frames(frames)]
    cfg, core = engine()
    parts = []
    rng = np.random.default_rng(1)
    k = 0
    while k < len(frames):
        n = int(rng.integers(1, 400))
        parts += [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in core.on_frames(frames[k:k + n])]
        k += n
    assert parts == whole
    assert learned(core)[3][P.PI_APPLY] == 1


# ---------------------------------------------------------------- the tooth index
def test_counter_wrap_keeps_the_tooth_index():
    """65536 is not a multiple of 48: an index taken from the 16-bit count would jump at the wrap."""
    cfg, core = engine()
    _, sens, frames = sim(cfg, 4.0, 100.0, TEETH)
    start = None

    def shift(t, f):
        nonlocal start
        if start is None:
            start = f["EdgeCount"]
        f["EdgeCount"] = (f["EdgeCount"] - start + 65536 - 1500) % 65536   # wraps after ~2 s at 100 rad/s
        return f

    core.on_frames(edit_enc(frames, shift))
    table, sigma, pf, pi = learned(core)
    truth = aligned(table, true_table(sens["FL"].encoder))
    assert np.all(np.abs(table - truth) < 5 * sigma)
    c = counters(pi)
    assert c["resynchronised"] == 0 and c["restarts"] == 0 and c["resync_failed"] == 0
    assert pi[P.PI_APPLY] == 1


def test_lost_frames_keep_the_index_and_a_count_jump_resynchronises():
    cfg, core = engine()
    _, sens, frames = sim(cfg, 6.0, 60.0, TEETH)

    def lose_then_jump(t, f):
        if 2.0 <= t < 2.1:
            return None                                    # 20 frames lost: the count still explains the speed
        if t >= 3.5:
            f["EdgeCount"] = (f["EdgeCount"] + 1000 + 17) % 65536   # ECU restart: a count unrelated to the old
        return f

    seen = {}

    core.on_frames(edit_enc([m for m in frames if m.timestamp - frames[0].timestamp < 3.0], lose_then_jump))
    _, _, _, pi = learned(core)
    seen["before_jump"] = counters(pi)
    assert pi[P.PI_APPLY] == 1
    rest = edit_enc(frames, lose_then_jump)
    rest = [m for m in rest if m.timestamp - frames[0].timestamp >= 3.0]
    core.on_frames(rest)
    table, sigma, pf, pi = learned(core)
    c = counters(pi)
    assert seen["before_jump"]["resynchronised"] == 0 and seen["before_jump"]["restarts"] == 0
    assert c["resynchronised"] == 1 and c["resync_failed"] == 0 and c["restarts"] == 0
    truth = aligned(table, true_table(sens["FL"].encoder))
    assert np.all(np.abs(table - truth) < 5 * sigma)
    assert pi[P.PI_APPLY] == 1 and pi[P.PI_STATE] != P.STATE_SEARCH


# ---------------------------------------------------------------- safety
@pytest.mark.parametrize("scenario,speed", [("torsional", 60.0), ("abs", None)])
def test_real_wheel_motion_is_not_learned(scenario, speed):
    """Both sensors see a torsional oscillation or ABS cycling: nothing is applied, the speed is unchanged."""
    res = {}
    for learning in (True, False):
        cfg, core = engine("sincos+encoder", estimator="mt", learning=learning)
        sc, _, frames = sim(cfg, 4.0, speed, scenario=scenario)
        outs = core.on_frames(frames)
        res[learning] = rmse(sc, outs, 0.3, 4.0, frames[0].timestamp, 0.0)
        if learning:
            _, _, _, pi = learned(core)
            assert pi[P.PI_APPLY] == 0 and pi[P.PI_PROVEN] == 0
            assert int(core.wi[0, W.WI_RAISED + W.F_SENSOR_CHANGED]) == 0
    assert abs(res[True] / res[False] - 1.0) < 0.02


def wrong_learned_state():
    """A proven table of another tone wheel (seed 7), 1000 times as heavy as a learned one (slow to forget):
    a state file from before the wheel was replaced, say."""
    cfg, core = engine("sincos+encoder", estimator="mt")
    _, _, frames = sim(cfg, 3.0, 60.0, {**TEETH, "encoder.seed": 7})
    core.on_frames(frames)
    pf, pi = pitch_arrays(core, "FL")
    assert pi[P.PI_APPLY] == 1
    f = pf[:P.PF_SAVED_END].copy()
    f[P.PF_W:P.PF_SAVED_END] *= 1000.0
    return f, pi[:P.PI_SAVED_END].copy()


def run_from_state(saved, duration, k_jump, worse_margin):
    """A run on the seed-0 wheel starting from ``saved`` with the two rules' thresholds (inf: off)."""
    cfg, core = engine("sincos+encoder", estimator="mt")
    pf, pi = pitch_arrays(core, "FL")
    pf[:P.PF_SAVED_END], pi[:P.PI_SAVED_END] = saved
    pf[P.PF_K_JUMP], pf[P.PF_WORSE_MARGIN] = k_jump, worse_margin
    sc, sens, frames = sim(cfg, duration, 60.0, TEETH)
    outs = core.on_frames(frames)
    return core, sc, sens, frames, outs


def test_a_table_worse_than_none_is_withdrawn():
    """The sensor-change rule is off in both runs (it would restart learning too): the verdict alone."""
    saved = wrong_learned_state()
    res = {}
    for rule in (True, False):
        core, sc, _, frames, outs = run_from_state(saved, 3.0, math.inf, P.WORSE_MARGIN if rule else math.inf)
        res[rule] = (rmse(sc, outs, 1.0, 3.0, frames[0].timestamp, 0.0), counters(learned(core)[3])["withdrawn"])
    cfg, core = engine("sincos+encoder", estimator="mt", learning=False)
    sc, _, frames = sim(cfg, 3.0, 60.0, TEETH)
    none = rmse(sc, core.on_frames(frames), 1.0, 3.0, frames[0].timestamp, 0.0)
    assert res[True][1] >= 1 and res[False][1] == 0
    assert res[True][0] <= 1.05 * none          # withdrawn: no worse than no correction
    assert res[False][0] > 1.2 * none           # the rule off: the wrong table stays applied


def test_a_replaced_tone_wheel_restarts_learning_and_raises_sensor_changed():
    """The withdrawal rule is off in both runs: the sensor-change rule alone."""
    saved = wrong_learned_state()
    res = {}
    for rule in (True, False):
        core, _, sens, _, outs = run_from_state(saved, 4.0, P.K_JUMP if rule else math.inf, math.inf)
        table, _, _, pi = learned(core)
        err = float(np.std(table - aligned(table, true_table(sens["FL"].encoder))))
        res[rule] = (counters(pi)["restarts"], int(core.wi[0, W.WI_RAISED + W.F_SENSOR_CHANGED]), err,
                     decode_outputs(outs)["FL"]["fault"])
    assert res[True][0] >= 1 and res[True][1] >= 1 and Fault.SENSOR_CHANGED.value in set(res[True][3].tolist())
    assert res[False][0] == 0 and res[False][1] == 0
    assert res[True][2] < 3e-4 < res[False][2]      # relearned the new wheel; without the rule still the old one


def test_a_reversal_keeps_the_table_aligned():
    """Forward at 30 rad/s, through zero to -30 rad/s (the Sin-Cos speed gives the direction; the pick-up counts
    up either way): the phase is checked by correlation and found, the table learned forward is applied backward
    - nothing restarts or is withdrawn, learning goes on."""
    from gateway.sim.scenarios import FINE_RATE, Scenario, WheelMotion
    t = np.arange(int(10.0 * FINE_RATE) + 1) / FINE_RATE
    omega = np.where(t < 4.0, 30.0, np.where(t < 5.0, 30.0 - 60.0 * (t - 4.0), -30.0))
    sc = Scenario("reversal", 10.0, {"FL": WheelMotion(t, omega, np.gradient(omega, t))}, np.abs(omega) * 0.3, t,
                  {"FL": float("nan")})
    cfg, core = engine("sincos+encoder", estimator="mt")
    sens = sensors_for(cfg, TEETH)
    frames = generate_frames(sc, sens, seed=3)
    core.on_frames([m for m in frames if m.timestamp - frames[0].timestamp < 4.0])
    _, _, _, pi = learned(core)
    before = counters(pi)
    assert pi[P.PI_APPLY] == 1 and pi[P.PI_DIR] == 1
    core.on_frames([m for m in frames if m.timestamp - frames[0].timestamp >= 4.0])
    table, sigma, _, pi = learned(core)
    after = counters(pi)
    assert pi[P.PI_DIR] == -1 and pi[P.PI_APPLY] == 1
    assert after["restarts"] == 0 and after["resynchronised"] == 1 and after["withdrawn"] == 0
    assert after["resync_failed"] == 0
    assert after["revolutions_learned"] >= before["revolutions_learned"] + 10
    truth = aligned(table, true_table(sens["FL"].encoder))
    assert np.all(np.abs(table - truth) < 5 * sigma)


# ---------------------------------------------------------------- persistence and report
def test_state_file_round_trip_and_ppr_mismatch(tmp_path):
    cfg, core = engine(directory=tmp_path)
    _, _, frames = sim(cfg, 3.0, 60.0, TEETH)
    core.on_frames(frames)
    store = LearningStore(core, tmp_path)
    store.save()
    table = learned(core)[0]
    cfg2, core2 = engine(directory=tmp_path)
    store2 = LearningStore(core2, tmp_path)
    assert store2.load() == ["FL"]
    t2, _, _, pi2 = learned(core2)
    assert np.array_equal(t2, table) and pi2[P.PI_APPLY] == 1
    # another ppr: not loaded
    cfg3 = GatewayConfig(wheels={"FL": WheelSpec("FL", sensors="encoder", ppr=60)})
    core3 = GatewayCore(cfg3)
    assert LearningStore(core3, tmp_path).load() == []
    r = pitch_report(core, "FL")
    assert set(r) >= {"state", "applied", "table_rms_rad", "eccentricity_rad", "counters"}
    assert r["counters"]["withdrawn"] == 0 and r["counters"]["restarts"] == 0
    assert core.counters()["wheels"]["FL"]["tone_wheel_learning"] == r


# ---------------------------------------------------------------- the kernel alone (property)
def synthetic_frames(table, omega, duration, frame_period=0.005):
    """ENC frames of a wheel at constant ``omega`` whose tooth j sits at j pitch + table[j mod ppr]: (edge count,
    last edge time, frame time), times quantised to the ECU's 1 us."""
    ppr = len(table)
    pitch = 2 * math.pi / ppr
    n = int(omega * duration / pitch) + 2
    j = np.arange(n)
    edges = np.floor((j * pitch + table[j % ppr]) / omega * 1e6) * 1e-6 + 0.01
    ft = np.arange(0.012, duration, frame_period)
    count = np.searchsorted(edges, ft, side="right")
    last = np.where(count > 0, edges[np.maximum(count - 1, 0)], 0.0)
    return count, last, ft


def run_kernel(table, omega, duration):
    pf, pi = np.zeros(P.PF_SIZE), np.zeros(P.PI_SIZE, np.int64)
    P.pitch_init(pf, pi)
    ppr = len(table)
    for c, le, ft in zip(*synthetic_frames(table, omega, duration)):
        P.learn_pitch(pf, pi, ppr, int(c), float(le), float(ft), omega, False, math.nan, False)
    return pf, pi


def frame_speed_rmse(table, omega, correction, shift):
    """RMS error of the speed between consecutive frames with their edge times corrected by ``correction``
    (indexed as the kernel numbers the teeth: sim tooth j is its j - shift)."""
    ppr = len(table)
    count, last, ft = synthetic_frames(table, omega, 10 * 2 * math.pi / omega)
    j = count - 1                                   # the sim's index of each frame's last edge
    le = last - correction[(j - shift) % ppr] / omega
    ok = np.diff(count) > 0
    w = np.diff(count)[ok] * (2 * math.pi / ppr) / np.diff(le)[ok]
    return math.sqrt(float(np.mean((w - omega) ** 2)))


@settings(max_examples=12, deadline=None)
@given(st.floats(0.005, 0.03), st.floats(0.0, 0.005), st.floats(0.0, 6.28), st.floats(15.0, 120.0),
       st.integers(0, 10_000))
@example(0.015625, 0.0039, 0.0, 52.0, 0)      # 1.99 edges per frame: every 2nd tooth seen for revolutions
@example(0.015625, 0.0039, 0.0, 112.0, 0)     # 4.28: the 11th harmonic aliased to a constant
def test_any_tooth_table_is_learned_and_removes_the_speed_error(pitch_rms, ecc, phase, omega, seed):
    """Per tooth within 6 sigma - except, near a whole number of edges per frame (52 rad/s: 2), the table's
    harmonic that the frames alias to a constant (every 2nd tooth seen for a few revolutions): the fit cannot
    see it then, nor can the estimator at that speed - so the property that holds at every speed is the
    speed error between frames, at least 90 % removed (beyond what the 1 us quantisation leaves)."""
    k = np.arange(PPR)
    table = np.random.default_rng(seed).normal(0.0, pitch_rms, PPR) * PITCH + ecc * np.sin(k * PITCH + phase)
    table -= table.mean()
    pf, pi = run_kernel(table, omega, 50 * 2 * math.pi / omega)
    learned_table = pf[P.PF_TABLE:P.PF_TABLE + PPR].copy()
    assert pi[P.PI_APPLY] == 1 and counters(pi)["withdrawn"] == 0 and counters(pi)["restarts"] == 0
    shift = max(range(PPR), key=lambda s: float(np.dot(learned_table, np.roll(table, -s))))
    raw = frame_speed_rmse(table, omega, np.zeros(PPR), 0)
    floor = frame_speed_rmse(table, omega, table, 0)          # the true table: quantisation alone
    corrected = frame_speed_rmse(table, omega, learned_table, shift)
    assert corrected < floor + 0.1 * raw, (raw, floor, corrected)


@settings(max_examples=8, deadline=None)
@given(st.floats(10.0, 200.0))
def test_an_ideal_tone_wheel_is_never_corrected(omega):
    pf, pi = run_kernel(np.zeros(PPR), omega, 40 * 2 * math.pi / omega)
    assert pi[P.PI_APPLY] == 0 and pi[P.PI_PROVEN] == 0 and counters(pi)["revolutions_learned"] >= 20
