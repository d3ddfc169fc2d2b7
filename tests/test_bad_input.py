"""Bad input on the frame path: counted by kind, never a crash, never NaN or out-of-range values on the
bus, never a stall of the other wheels. Property-based fuzzing with hypothesis."""
import math

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.codec import load_dbc
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.outputs import decode_outputs
from gateway.replay import replay_frames
from gateway.sim import faults as inject
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for

DB = load_dbc()
OUT_IDS = {m.frame_id: m for m in DB.messages if m.senders == ["GATEWAY"]}
CLEAN = generate_frames(make_scenario("constant", 0.6), sensors_for(GatewayConfig()), seed=3)


def assert_outputs_sane(outs):
    for m in outs:
        assert m.arbitration_id in OUT_IDS and m.dlc == 8 and not m.is_extended_id
        spec = OUT_IDS[m.arbitration_id]
        for name, v in spec.decode(bytes(m.data), decode_choices=False).items():
            assert math.isfinite(v)
            sig = spec.get_signal_by_name(name)
            raw_ok = sig.minimum - sig.scale * 1.01 <= v <= sig.maximum + sig.scale * 1.01  # NA patterns sit one LSB outside
            assert raw_ok, (spec.name, name, v)


frames_st = st.lists(st.builds(
    lambda aid, ext, data, dt, rtr, err, fd: (aid, ext, data, dt, rtr, err, fd),
    aid=st.one_of(st.integers(0x080, 0x08F), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF)),
    ext=st.booleans(), data=st.binary(min_size=0, max_size=8), dt=st.one_of(st.floats(-0.01, 0.05), st.just(float("nan"))),
    rtr=st.booleans(), err=st.booleans(), fd=st.booleans()), max_size=120)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk=frames_st, cut=st.integers(0, len(CLEAN)))
def test_fuzzed_frames_never_crash_and_counters_add_up(junk, cut):
    core = GatewayCore(GatewayConfig())
    out = []
    t = CLEAN[cut - 1].timestamp if cut else 0.0
    msgs = list(CLEAN[:cut])
    for aid, ext, data, dt, rtr, err, fd in junk:
        t = t + dt if math.isfinite(dt) else float("nan")
        aid = aid if ext else aid & 0x7FF
        try:
            m = can.Message(timestamp=t, arbitration_id=aid, is_extended_id=ext, data=data,
                            is_remote_frame=rtr and not fd, is_error_frame=err, is_fd=fd)
        except ValueError:
            continue
        msgs.append(m)
    for m in msgs:
        out += core.on_time(m.timestamp)
        out += core.on_message(m)
    c = core.counters()
    assert c["received"] == len(msgs)
    assert c["received"] == c["accepted"] + c["ignored"] + sum(c["rejected"].values())
    assert_outputs_sane(out)


def run(frames):
    core = GatewayCore(GatewayConfig())
    out = []
    replay_frames(core, frames, out.append)
    assert_outputs_sane(out)
    return core, decode_outputs(out, DB)


def healthy(dec, wheels=("FR", "RL", "RR")):
    for w in wheels:
        c = dec[w]
        assert np.all(c["quality"][c["t"] > 0.05] == 0), w
        assert np.all(np.abs(c["speed"][c["t"] > 0.05] - 60) < 2), w


def test_babbling_ecu_in_the_input_range_is_counted_and_does_not_stall_the_wheels():
    frames = inject.babble(CLEAN, 0.1, 0.5, rate=8000)
    core, dec = run(frames)
    assert core.counters()["rejected"]["unknown_input_id"] == 3200
    healthy(dec, ("FL", "FR", "RL", "RR"))
    assert all(np.all(np.diff(dec[w]["t"]) < 0.0105) for w in dec)   # no output late or missing


def test_duplicated_and_reordered_frames():
    frames = inject.duplicate(CLEAN, "SINCOS_FL", 0.2, 0.3)
    frames = inject.duplicate(frames, "ENC_FL", 0.2, 0.3)
    # swap two SINCOS_FL frames
    frames = inject.swap_pair(frames, "SINCOS_FL", 0.4, 0.41)
    core, dec = run(frames)
    rej = core.counters()["rejected"]
    assert rej["duplicate"] == 50 + 20 and rej["reordered"] == 1
    healthy(dec)


def test_malformed_frames_are_counted_by_kind():
    t = CLEAN[100].timestamp
    bad = [can.Message(timestamp=t, arbitration_id=0x080, data=b"\x00" * 4, is_extended_id=False),
           can.Message(timestamp=t, arbitration_id=0x081, is_remote_frame=True, dlc=8, is_extended_id=False),
           can.Message(timestamp=t, is_error_frame=True),
           can.Message(timestamp=t, arbitration_id=0x082, data=b"\x00" * 8, is_fd=True, is_extended_id=False),
           can.Message(timestamp=t, arbitration_id=0x083, data=b"\x00" * 8, is_extended_id=True),
           can.Message(timestamp=t, arbitration_id=0x555, data=b"\x00" * 8, is_extended_id=False)]
    core, dec = run(CLEAN[:101] + bad + CLEAN[101:])
    rej = core.counters()["rejected"]
    for kind in ("wrong_dlc", "remote_frame", "error_frame", "fd_frame", "extended_id"):
        assert rej[kind] == 1, kind
    assert core.counters()["ignored"] == 1
    healthy(dec, ("FL", "FR", "RL", "RR"))


def test_frames_for_an_unconfigured_wheel_are_counted():
    from gateway.config import WheelSpec
    core = GatewayCore(GatewayConfig(wheels={"FL": WheelSpec("FL", sensors="sincos")}))
    replay_frames(core, CLEAN, lambda m: None)
    rej = core.counters()["rejected"]
    assert rej["unconfigured_wheel"] > 0 and rej["unconfigured_sensor"] > 0


def test_non_finite_timestamps_are_rejected():
    core = GatewayCore(GatewayConfig())
    m = can.Message(timestamp=float("nan"), arbitration_id=0x080, data=b"\x00" * 8, is_extended_id=False)
    assert core.on_message(m) == [] and core.counters()["rejected"]["bad_timestamp"] == 1
