"""Codec: round trips of every ICD message (hypothesis over signal ranges) and every wrap-around."""
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.codec import (EncoderFrame, InputDecoder, OutputEncoder, RefSpeedFrame, Rejected, SinCosFrame,
                           load_dbc)

DB = load_dbc()
WHEELS = ("FL", "FR", "RL", "RR")
volts = st.integers(-2048, 2047).map(lambda r: r * 0.0025)


def frame(name, values, t=0.0, **kw):
    m = DB.get_message_by_name(name)
    return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=False, data=m.encode(values), **kw)


@given(w=st.sampled_from(WHEELS), counter=st.integers(0, 127).map(lambda c: 2 * c), s0=volts, c0=volts, s1=volts,
       c1=volts, status=st.integers(0, 3))
def test_sincos_round_trip(w, counter, s0, c0, s1, c1, status):
    d = InputDecoder(DB)
    f = d.decode(frame(f"SINCOS_{w}", dict(Counter=counter, Sin0=s0, Cos0=c0, Sin1=s1, Cos1=c1, Status=status)))
    assert isinstance(f, SinCosFrame) and f.wheel == w and f.index == counter and f.status == status
    for a, b in ((f.sin0, s0), (f.cos0, c0), (f.sin1, s1), (f.cos1, c1)):
        assert a == pytest.approx(b, abs=1e-9)


@given(w=st.sampled_from(WHEELS), count=st.integers(0, 65535), last=st.integers(0, 2 ** 24 - 1),
       lag=st.integers(0, 2 ** 23))
def test_encoder_round_trip(w, count, last, lag):
    frame_time = (last + lag) % 2 ** 24
    d = InputDecoder(DB)
    f = d.decode(frame(f"ENC_{w}", dict(EdgeCount=count, LastEdgeTime=last, FrameTime=frame_time)))
    assert isinstance(f, EncoderFrame) and f.edge_count == count
    assert f.frame_time * 1e6 == pytest.approx(frame_time)
    # the last edge is unwrapped relative to the frame time: never after it, even across the 2^24 wrap
    assert (f.frame_time - f.last_edge_time) * 1e6 == pytest.approx(lag)


@given(speed=st.integers(0, 65534).map(lambda r: r * 0.01), counter=st.integers(0, 15))
def test_vehicle_ref_round_trip(speed, counter):
    f = InputDecoder(DB).decode(frame("VEHICLE_REF", dict(RefSpeed=speed, Counter=counter)))
    assert isinstance(f, RefSpeedFrame) and f.speed == pytest.approx(speed, abs=1e-6) and f.counter == counter


def test_vehicle_ref_not_available():
    f = InputDecoder(DB).decode(frame("VEHICLE_REF", dict(RefSpeed="NotAvailable", Counter=0)))
    assert f.speed is None


def decoded_output(msg):
    return DB.decode_message(msg.arbitration_id, msg.data, decode_choices=False)


@given(w=st.sampled_from(WHEELS), speed=st.floats(-400, 400), quality=st.integers(0, 3),
       radius=st.floats(0.1, 1.0))
def test_speed_output_round_trip_and_saturation(w, speed, quality, radius):
    msg, q = OutputEncoder(DB).speed(w, 1.0, speed, radius, quality)
    d = decoded_output(msg)
    if abs(speed) <= 327.67:
        assert d["Speed"] == pytest.approx(speed, abs=0.005 + 1e-9)
    else:  # saturated, never wrapped, and the Quality says so
        assert d["Speed"] == pytest.approx(math.copysign(327.67, speed))
        assert q >= 1
    assert d["LinearSpeed"] == pytest.approx(min(abs(speed) * radius, 655.34), abs=0.005 + 1e-9)
    assert d["Quality"] == q


@given(w=st.sampled_from(WHEELS), accel=st.floats(-5000, 5000))
def test_accel_output_round_trip(w, accel):
    msg, q = OutputEncoder(DB).accel(w, 0.0, accel, 0)
    d = decoded_output(msg)
    assert d["Accel"] == pytest.approx(max(-3276.7, min(3276.7, accel)), abs=0.05 + 1e-9)
    assert q == (1 if abs(accel) > 3276.7 else 0)


def test_nan_goes_out_as_not_available_never_nan():
    enc = OutputEncoder(DB)
    msg, q = enc.speed("FL", 0.0, float("nan"), 0.3, 0)
    d = DB.decode_message(msg.arbitration_id, msg.data)
    assert str(d["Speed"]) == "NotAvailable" and str(d["LinearSpeed"]) == "NotAvailable" and q == 2
    msg, q = enc.accel("FL", 0.0, float("inf"), 0)
    assert str(DB.decode_message(msg.arbitration_id, msg.data)["Accel"]) == "NotAvailable" and q == 2
    m = enc.lock("FL", 0.0, False, float("nan"), 0)
    assert str(DB.decode_message(m.arbitration_id, m.data)["Slip"]) == "NotAvailable"


@given(locked=st.booleans(), slip=st.floats(-300, 300), lt=st.floats(0, 1e6))
def test_lock_output_round_trip(locked, slip, lt):
    m = OutputEncoder(DB).lock("RR", 0.0, locked, slip, lt)
    d = decoded_output(m)
    assert d["Locked"] == int(locked)
    assert d["Slip"] == max(-127, min(127, round(slip)))
    assert d["LockedTime"] == min(65535, int(lt))


@given(model=st.fixed_dictionaries({"Amplitude": st.floats(0, 10), "OffsetSin": st.floats(-0.3, 0.3),
                                    "GainSin": st.floats(-20, 20), "ResidualRms": st.floats(0, 200)}),
       code=st.integers(0, 100))
def test_diag_and_status_round_trip(model, code):
    enc = OutputEncoder(DB)
    d = decoded_output(enc.diag("FL", 0.0, model, code))
    assert d["FaultCode"] == min(15, code)
    assert d["Amplitude"] == pytest.approx(min(model["Amplitude"], 10.22), abs=0.005 + 1e-9)
    s = decoded_output(enc.status(0.0, 1e9, {"FL": 2}, 70000, 300, 3, 51.3))
    assert s["Uptime"] == 65535 and s["FramesReceived"] == 16383 and s["FramesRejected"] == 255
    assert s["ForeignSender"] == 0 and s["RecordingFailing"] == 0
    assert s["FaultFL"] == 2 and s["FaultRR"] == 3 and s["BusLoad"] == pytest.approx(51.5)
    s = decoded_output(enc.status(0.0, 5, {}, 100, 0, 0, 1.0, foreign=True, recording_failing=True))
    assert s["ForeignSender"] == 1 and s["RecordingFailing"] == 1 and s["FramesReceived"] == 100


def test_rolling_counters_wrap_at_16():
    enc = OutputEncoder(DB)
    counters = [decoded_output(enc.speed("FL", 0, 1.0, 0.3, 0)[0])["Counter"] for _ in range(40)]
    assert counters == [i % 16 for i in range(40)]


# ---------------------------------------------------------------- wrap-around of inputs
def sincos_stream(decoder, start, n, t0=0.0, step=2):
    out = []
    for k in range(n):
        raw = (start + step * k) % 256
        out.append(decoder.decode(frame("SINCOS_FL", dict(Counter=raw, Sin0=0, Cos0=4, Sin1=0, Cos1=4, Status=0),
                                        t=t0 + 0.002 * k)))
    return out


@given(start=st.integers(0, 127).map(lambda c: 2 * c))
def test_sincos_counter_unwraps_across_256(start):
    frames = sincos_stream(InputDecoder(DB), start, 300)
    assert [f.index for f in frames] == [start + 2 * k for k in range(300)]
    assert all(f.gap == 0 for f in frames)


def test_sincos_gap_is_counted_as_lost_frames_while_the_counter_can_tell():
    d = InputDecoder(DB)
    a = sincos_stream(d, 10, 1)[0]
    # 60 ms later (30 frames): missing frames, counted
    b = d.decode(frame("SINCOS_FL", dict(Counter=(10 + 60) % 256, Sin0=0, Cos0=4, Sin1=0, Cos1=4, Status=0), t=0.06))
    assert b.index == a.index + 60 and b.gap == 58 and not b.resync and d.lost_frames == 29


def test_a_long_silence_is_an_interruption_not_lost_frames():
    d = InputDecoder(DB)
    sincos_stream(d, 10, 1)
    # 400 ms later the 8-bit counter has wrapped 1.5 times: taken up afresh, nothing claimed as lost
    b = d.decode(frame("SINCOS_FL", dict(Counter=(10 + 400) % 256, Sin0=0, Cos0=4, Sin1=0, Cos1=4, Status=0), t=0.4))
    assert b.resync and b.gap == 0 and d.lost_frames == 0


def test_duplicate_and_reordered_frames_are_rejected_and_counted():
    d = InputDecoder(DB)
    f = [frame("SINCOS_FL", dict(Counter=c, Sin0=0, Cos0=4, Sin1=0, Cos1=4, Status=0), t=t)
         for c, t in ((0, 0.0), (2, 0.002), (4, 0.004))]
    assert isinstance(d.decode(f[0]), SinCosFrame)
    assert isinstance(d.decode(f[2]), SinCosFrame)  # frame 1 late
    late = d.decode(f[1])
    dup = d.decode(f[2])
    assert isinstance(late, Rejected) and late.reason == "reordered"
    assert isinstance(dup, Rejected) and dup.reason == "duplicate"
    assert d.rejected["reordered"] == 1 and d.rejected["duplicate"] == 1


@given(count0=st.integers(0, 65535), t0=st.integers(0, 2 ** 24 - 1), edges=st.integers(0, 20))
@settings(max_examples=50, deadline=None)
def test_encoder_counter_and_timestamps_unwrap(count0, t0, edges):
    d = InputDecoder(DB)
    got = []
    for k in range(4000):  # 20 s: the 24-bit us clock wraps at 16.8 s
        ft = t0 + 5000 * k
        count = count0 + edges * k
        f = d.decode(frame("ENC_FL", dict(EdgeCount=count % 65536, LastEdgeTime=(ft - 1234) % 2 ** 24,
                                          FrameTime=ft % 2 ** 24), t=0.005 * k))
        got.append(f)
    assert all(isinstance(f, EncoderFrame) for f in got)
    assert [f.edge_count - got[0].edge_count for f in got] == [edges * k for k in range(4000)]
    ft = [round(f.frame_time * 1e6) for f in got]
    assert all(b - a == 5000 for a, b in zip(ft, ft[1:]))
    assert all(round((f.frame_time - f.last_edge_time) * 1e6) == 1234 for f in got)


def test_vehicle_ref_counter_wrap_and_loss():
    d = InputDecoder(DB)
    for k in list(range(20)) + [21]:  # wraps at 16, then one frame lost
        d.decode(frame("VEHICLE_REF", dict(RefSpeed=10.0, Counter=k % 16), t=0.01 * k))
    assert d.lost_frames == 1 and not d.rejected


@pytest.mark.parametrize("kind,msg", [
    ("wrong_dlc", can.Message(arbitration_id=0x080, data=b"\x00" * 5, is_extended_id=False)),
    ("remote_frame", can.Message(arbitration_id=0x080, is_remote_frame=True, dlc=8, is_extended_id=False)),
    ("error_frame", can.Message(arbitration_id=0, is_error_frame=True)),
    ("fd_frame", can.Message(arbitration_id=0x080, data=b"\x00" * 8, is_fd=True, is_extended_id=False)),
    ("extended_id", can.Message(arbitration_id=0x080, data=b"\x00" * 8, is_extended_id=True)),
    ("unknown_input_id", can.Message(arbitration_id=0x08A, data=b"\x00" * 8, is_extended_id=False)),
    ("odd_counter", can.Message(arbitration_id=0x080, data=b"\x01" + b"\x00" * 7, is_extended_id=False)),
])
def test_bad_input_is_rejected_by_kind(kind, msg):
    d = InputDecoder(DB)
    r = d.decode(msg)
    assert isinstance(r, Rejected) and r.reason == kind and d.rejected[kind] == 1


def test_foreign_frames_are_ignored_not_rejected():
    d = InputDecoder(DB)
    assert d.decode(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False)) is None
    assert d.decode(can.Message(arbitration_id=0x18FEF100, data=b"\x00" * 8, is_extended_id=True)) is None
    assert d.ignored == 2 and not d.rejected


def test_a_restarted_ecu_is_resynchronised_not_rejected_for_ever():
    d = InputDecoder(DB)
    sincos_stream(d, 100, 50)                 # counter ~ 100..198, then the ECU restarts at 0
    after = sincos_stream(d, 150, 10, t0=0.1)  # 150 is just behind 198: looks "older" for ever
    ok = [f for f in after if isinstance(f, SinCosFrame)]
    assert len(ok) == 8 and ok[0].resync and not ok[1].resync
    assert d.flagged["ecu_restart"] == 1 and d.rejected["reordered"] == 3
