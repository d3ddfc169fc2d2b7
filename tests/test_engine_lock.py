"""Lock detection uses every sensor a wheel has, whichever estimator is chosen for the speed (issue 14)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.config import build_config
from gateway.core import GatewayCore
from gateway.offline.frames import FrameTable
from gateway.outputs import decode_outputs
from gateway.sim.ecu import generate_frames, sensors_for
from gateway.sim.scenarios import make_scenario


def _lock_outputs(spec, seed=4, vehicle_ref=True):
    cfg = build_config(None, (spec, "FR", "RL", "RR"))
    sc = make_scenario("lock", 2.5)
    frames = generate_frames(sc, sensors_for(cfg), seed=seed, vehicle_ref=vehicle_ref)
    core = GatewayCore(cfg)
    out = core.on_table(FrameTable.from_messages(frames))
    return sc, decode_outputs(out)["FL"], core


def _first_locked(o):
    on = np.flatnonzero(np.asarray(o["locked"]) == 1)
    return o["lock_t"][on[0]] if len(on) else math.nan


def _true_stop(sc, radius=0.30, lock_speed=0.3):
    """First instant the true FL peripheral speed is below lock-speed (what the detector can see)."""
    m = sc.wheels["FL"]
    return float(m.t[np.flatnonzero(radius * np.abs(m.omega) < lock_speed)[0]])


@pytest.mark.parametrize("estimator", ["mt", "m", "t", "dlmt", "tsa", "tsa-nrls", "notch"])
def test_an_encoder_estimator_with_a_healthy_sincos_still_sees_the_lock(estimator):
    """The tone wheel stops giving edges when the wheel locks and its estimator holds a value; the Sin-Cos
    sensor of the same wheel still says the wheel stands (``demo --wheel FL:estimator=mt`` once sent a
    frozen 7.66 rad/s and never locked)."""
    sc, o, _ = _lock_outputs(f"FL:estimator={estimator}")
    t_lock = _first_locked(o)
    assert t_lock - _true_stop(sc) < 0.030, t_lock


def test_a_tone_wheel_alone_locks_after_the_time_one_tooth_takes_at_lock_speed():
    """Edges stop: the wheel turned less than one tooth pitch since the last one, so |omega| is below
    (2 pi / ppr) / age; below lock-speed after (2 pi / 48) 0.30 m / 0.3 m/s = 131 ms."""
    sc, o, _ = _lock_outputs("FL:sensors=encoder")
    t_lock = _first_locked(o)
    delay = t_lock - _true_stop(sc)
    bound = (2 * math.pi / 48) * 0.30 / 0.3
    assert 0.0 < delay < bound + 0.030, delay
    # and it stays locked while the vehicle moves, then lets go when the wheel turns again (never here)
    after = np.asarray(o["locked"])[np.asarray(o["lock_t"]) > t_lock + 0.05]
    assert after.all()


def test_no_false_lock_on_rolling_encoder_only_wheels():
    cfg = build_config(None, ("FL:sensors=encoder", "FR:sensors=encoder", "RL:sensors=encoder",
                              "RR:sensors=encoder"))
    sc = make_scenario("constant", 2.0, speed=30.0)
    core = GatewayCore(cfg)
    out = decode_outputs(core.on_table(FrameTable.from_messages(generate_frames(sc, sensors_for(cfg), seed=1))))
    for w in ("FL", "FR", "RL", "RR"):
        assert not np.asarray(out[w]["locked"]).any(), w
        q = np.asarray(out[w]["quality"])[np.asarray(out[w]["t"]) > 0.2]
        assert (q == 0).all(), (w, np.unique(q, return_counts=True))   # steady wheels are valid, not degraded


def test_a_lock_repeat_says_slip_not_available_when_the_speed_is_not():
    """When the sensors fall silent the speed goes out as not available; the 10 Hz WHEEL_LOCK repeat must not
    keep sending the last slip as if it were still measured (a short demo once ended with nan speeds and
    slip 0)."""
    cfg = build_config(None, ("FL", "FR", "RL", "RR"))
    sc = make_scenario("constant", 1.0, speed=60.0)
    frames = generate_frames(sc, sensors_for(cfg), seed=2)
    core = GatewayCore(cfg)
    out = core.on_table(FrameTable.from_messages(frames)) + core.on_time(frames[-1].timestamp + 0.5)
    o = decode_outputs(out)["FL"]
    t_stop = frames[-1].timestamp
    late = np.asarray(o["lock_t"]) > t_stop + 0.1
    assert late.any()
    assert np.isnan(np.asarray(o["slip"], float)[late]).all()
    early = (np.asarray(o["lock_t"]) > 0.3) & (np.asarray(o["lock_t"]) < t_stop - 0.05)
    assert np.isfinite(np.asarray(o["slip"], float)[early]).all()     # while measured, it is sent
