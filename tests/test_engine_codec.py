"""The engine's compiled decode/encode stages against cantools (every signal, any layout) and themselves (chunks, no-JIT).

The second DBC (Motorola layout, other start bits, other ids and scales) shows the tables are general;
the NUMBA_DISABLE_JIT run shows the compiled code is the plain-Python source.
"""
import hashlib
import math
import os
import random
import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway import codec
from gateway.engine import decode as dec
from gateway.engine import encode as enc

ROOT = Path(__file__).resolve().parent.parent
DB = codec.load_dbc()

# Motorola byte order throughout, samples at other bits with another scale, ids shuffled inside the input range
_SC = """BO_ {id} SINCOS_{w}: 8 SINCOS_ECU
 SG_ Status : 7|8@0+ (1,0) [0|255] "" GATEWAY
 SG_ Counter : 15|8@0+ (1,0) [0|255] "" GATEWAY
 SG_ Sin0 : 23|12@0- (0.005,0) [-10.24|10.235] "V" GATEWAY
 SG_ Cos0 : 27|12@0- (0.005,0) [-10.24|10.235] "V" GATEWAY
 SG_ Sin1 : 47|12@0- (0.005,0) [-10.24|10.235] "V" GATEWAY
 SG_ Cos1 : 51|12@0- (0.005,0) [-10.24|10.235] "V" GATEWAY
"""
_ENC = """BO_ {id} ENC_{w}: 8 ENC_ECU
 SG_ FrameTime : 7|24@0+ (1,0) [0|16777215] "us" GATEWAY
 SG_ LastEdgeTime : 31|24@0+ (1,0) [0|16777215] "us" GATEWAY
 SG_ EdgeCount : 55|16@0+ (1,0) [0|65535] "" GATEWAY
"""
MOTOROLA_DBC = ('VERSION ""\nNS_ :\nBS_:\nBU_: SINCOS_ECU ENC_ECU REF_SENSOR GATEWAY\n'
                + "".join(_SC.format(id=0x88 + i, w=w) for i, w in enumerate(codec.WHEELS))
                + "".join(_ENC.format(id=0x80 + i, w=w) for i, w in enumerate(codec.WHEELS))
                + """BO_ 143 VEHICLE_REF: 8 REF_SENSOR
 SG_ Counter : 3|4@0+ (1,0) [0|15] "" GATEWAY
 SG_ RefSpeed : 15|16@0+ (0.02,0) [0|1310.68] "m/s" GATEWAY
VAL_ 143 RefSpeed 65535 "NotAvailable" ;
""")


def motorola_copy(m):
    """The output message ``m`` with its signals in reverse order, big-endian, packed from the first bit."""
    sigs, first = [], 0
    for s in reversed(m.signals):
        sigs.append(cantools.database.can.Signal(s.name, 8 * (first // 8) + 7 - first % 8, s.length, "big_endian",
                                                 s.is_signed, conversion=s.conversion, minimum=s.minimum,
                                                 maximum=s.maximum))
        first += s.length
    return cantools.database.can.Message(m.frame_id, m.name, m.length, sigs, strict=True)


OUTPUT_NAMES = [f"{k}_{w}" for k in enc.MESSAGE_NAMES[:enc.MSG_STATUS] for w in codec.WHEELS] + ["GATEWAY_STATUS"]
DB2 = cantools.database.load_string(MOTOROLA_DBC, database_format="dbc", strict=True)
DB2.messages.extend(motorola_copy(DB.get_message_by_name(name)) for name in OUTPUT_NAMES)
DB2.refresh()
DBS = {"project": DB, "motorola": DB2}
INPUT_NAMES = [f"{k}_{w}" for k in ("SINCOS", "ENC") for w in codec.WHEELS] + ["VEHICLE_REF"]
payloads = st.binary(min_size=8, max_size=8)


# ---------------------------------------------------------------- (a) bit decoding against cantools
def _check_message_decode(m, payload):
    row = np.frombuffer(payload, np.uint8)
    raw = m.decode(payload, decode_choices=False, scaling=False)
    scaled = m.decode(payload, decode_choices=False, scaling=True)
    for s in m.signals:
        ti, tf = dec.signal_row(s)
        r = dec.decode_signal_raw(row, ti[dec.SIG_START], ti[dec.SIG_LENGTH], bool(ti[dec.SIG_BIG]),
                                  bool(ti[dec.SIG_SIGNED]))
        assert r == raw[s.name], (m.name, s.name)
        if abs(r * s.scale) < 2 ** 53:     # the engine computes in float64: exact below 2**53
            assert r * tf[dec.SIG_SCALE] + tf[dec.SIG_OFFSET] == scaled[s.name], (m.name, s.name)


@settings(max_examples=300, deadline=None)
@given(which=st.sampled_from(sorted(DBS)), payload=payloads)
def test_decode_signal_equals_cantools_on_every_signal(which, payload):
    for m in DBS[which].messages:       # inputs and outputs: the bit extraction is the same for all
        _check_message_decode(m, payload)


@st.composite
def layouts(draw):
    """One signal anywhere in an 8-byte frame: byte order, sign, length, position (cantools' own numbering)."""
    length = draw(st.integers(1, dec.MAX_SIGNAL_BITS))
    first = draw(st.integers(0, 64 - length))            # first bit in the byte order's sequential numbering
    big = draw(st.booleans())
    start = 8 * (first // 8) + 7 - first % 8 if big else first
    order = "big_endian" if big else "little_endian"
    scale = draw(st.sampled_from([1, 0.01, 0.5, 3, 0.0025]))
    offset = draw(st.sampled_from([0, -40, 0.5]))
    sig = cantools.database.can.Signal(
        "X", start, length, order, draw(st.booleans()),
        conversion=cantools.database.conversion.BaseConversion.factory(scale=scale, offset=offset))
    return cantools.database.can.Message(0x7FF, "M", 8, [sig], strict=True)


@settings(max_examples=300, deadline=None)
@given(m=layouts(), payload=payloads)
def test_decode_signal_any_layout(m, payload):
    _check_message_decode(m, payload)


def test_build_decoder_refuses_what_it_cannot_decode():
    with pytest.raises(ValueError, match="SINCOS_FL.Sin0"):
        dec.build_decoder(cantools.database.load_string(
            MOTOROLA_DBC.replace("Sin0 : 23|12@0- (0.005,0)", "Sin0 : 23|12@0- (0.005,0.1)", 1), "dbc"))
    with pytest.raises(ValueError, match="SINCOS_FL.Cos1"):
        dec.build_decoder(cantools.database.load_string(
            MOTOROLA_DBC.replace("Cos1 : 51|12@0- (0.005,0)", "Cos1 : 51|12@0- (0.004,0)", 1), "dbc"))
    with pytest.raises(ValueError, match="ENC_FL.EdgeCount"):
        dec.build_decoder(cantools.database.load_string(
            MOTOROLA_DBC.replace("EdgeCount : 55|16@0+ (1,0)", "EdgeCount : 55|16@0- (1,0)", 1), "dbc"))
    with pytest.raises(ValueError, match="VEHICLE_REF.*outside the input range"):
        dec.build_decoder(cantools.database.load_string(MOTOROLA_DBC.replace("BO_ 143 ", "BO_ 300 ")
                                                        .replace("VAL_ 143", "VAL_ 300"), "dbc"))
    with pytest.raises(ValueError, match="no message ENC_RR"):
        dec.build_decoder(cantools.database.load_string(MOTOROLA_DBC.replace("ENC_RR", "ENC_XX"), "dbc"))


def test_ref_not_available_is_the_codecs_rule_for_every_raw():
    # codec tests round(speed / scale) == 0xFFFF on the scaled value; the table compares the raw with the
    # NotAvailable choice: the same frames for every raw value
    for db in DBS.values():
        sig = db.get_message_by_name("VEHICLE_REF").get_signal_by_name("RefSpeed")
        raw = np.arange(1 << sig.length)
        ti, _ = dec.signal_row(sig)
        assert ti[dec.SIG_HAS_NA]
        assert np.array_equal(np.rint(raw * sig.scale / sig.scale) == 0xFFFF, raw == ti[dec.SIG_NA_RAW])


# ---------------------------------------------------------------- (b) hostile streams (the generator reaches every rule)
DTS = (0.0, 0.0005, 0.001, 0.002, 0.002, 0.002, 0.005, 0.0999, 0.1, 0.10001, 0.3, -0.002, -0.2)


def random_frames(rng: random.Random, n: int, db):
    """A hostile input stream: counters advancing, repeating, jumping back and forward, silences, foreign and
    malformed frames; yields (can.Message, t override or None), or ("reset", wheel)."""
    wheels = codec.WHEELS
    sc = {w: rng.randrange(0, 256, 2) for w in wheels}
    fus = {w: rng.randrange(1 << 24) for w in wheels}
    cnt = {w: rng.randrange(1 << 16) for w in wheels}
    ref_counter = rng.randrange(16)
    t = rng.uniform(0, 100)
    for _ in range(n):
        t += rng.choice(DTS)
        target = rng.choice(("sincos",) * 4 + ("enc",) * 3 + ("ref", "foreign", "in_range", "random", "reset"))
        action = rng.choice(("next",) * 8 + ("dup", "back", "fwd", "odd"))
        w = rng.choice(wheels)
        if target == "reset":
            yield "reset", w
            continue
        ext = False
        if target == "sincos":
            step = {"next": 2, "dup": 0, "back": -rng.randrange(1, 300), "fwd": rng.randrange(0, 600),
                    "odd": 1}[action]
            sc[w] += step
            m = db.get_message_by_name(f"SINCOS_{w}")
            raw = {"Counter": sc[w] % 256, "Status": rng.choice((0, 1, 2, 3, 3, rng.randrange(256)))}
            for name in ("Sin0", "Cos0", "Sin1", "Cos1"):
                raw[name] = rng.randrange(-2048, 2048)
            if action == "odd":
                sc[w] -= 1
            aid, data = m.frame_id, m.encode(raw, scaling=False)
        elif target == "enc":
            step = {"next": 5000, "dup": 0, "back": -rng.randrange(1, 1 << 24), "fwd": rng.randrange(1 << 24),
                    "odd": 5000 + rng.randrange(-3000, 3000)}[action]
            fus[w] += step
            cnt[w] += rng.randrange(0, 80)
            m = db.get_message_by_name(f"ENC_{w}")
            raw = {"FrameTime": fus[w] % (1 << 24), "EdgeCount": cnt[w] % (1 << 16),
                   "LastEdgeTime": (fus[w] - rng.choice((0, rng.randrange(20000), rng.randrange(1 << 24))))
                   % (1 << 24)}
            aid, data = m.frame_id, m.encode(raw, scaling=False)
        elif target == "ref":
            ref_counter = (ref_counter + {"next": 1, "dup": 0, "back": -1, "fwd": rng.randrange(16),
                                          "odd": 8}[action]) % 16
            m = db.get_message_by_name("VEHICLE_REF")
            speed = rng.choice((65535, rng.randrange(65536), rng.randrange(3000)))
            aid, data = m.frame_id, m.encode({"Counter": ref_counter, "RefSpeed": speed}, scaling=False)
        else:
            aid = {"foreign": rng.randrange(0x800), "in_range": 0x80 + rng.randrange(16),
                   "random": rng.choice((rng.randrange(1 << 29), 0x880, -1))}[target]
            ext = target == "random" and aid >= 0x800 and rng.random() < 0.7
            data = bytes(rng.randrange(256) for _ in range(8))
        bad = rng.randrange(40)
        kw = dict(is_error_frame=bad == 0, is_extended_id=ext or bad == 1, is_remote_frame=bad == 2, is_fd=bad == 3)
        if bad == 4:
            data = data[:rng.randrange(9)] if rng.random() < 0.5 else data
            kw["dlc"] = rng.randrange(16)
        ts = {5: math.nan, 6: math.inf}.get(bad, t)
        msg = can.Message(timestamp=ts, arbitration_id=aid, data=data, check=False, **kw)
        yield msg, (None if rng.random() < 0.8 else rng.choice((ts, t + 0.001, math.nan)))



def test_streams_exercise_every_reason():
    """The stream generator must reach every rule the decoder has, or the equivalence above proves little."""
    d = dec.Decoder(DB)
    kinds = set()
    for msg, t in random_frames(random.Random(7), 20000, DB):
        if msg == "reset":
            d.reset_wheel(t)
            continue
        r = d.decode(msg, t)
        kinds.add(type(r).__name__)
        if isinstance(r, (codec.SinCosFrame, codec.EncoderFrame)) and r.resync:
            kinds.add(type(r).__name__ + "_resync")
    assert set(d.rejected) == set(dec.REJECT_REASONS[:dec.R_UNCONFIGURED_WHEEL])
    assert set(d.flagged) == set(dec.FLAGGED_NAMES)
    assert d.lost_frames > 0 and d.ignored > 0
    assert kinds == {"NoneType", "Rejected", "SinCosFrame", "EncoderFrame", "RefSpeedFrame", "SinCosFrame_resync",
                     "EncoderFrame_resync"}


# ---------------------------------------------------------------- (c) the same source without the compiler
def decode_chunk(frames, db=DB):
    """decode_frames (the chunk kernel) over (message, t override) pairs: tables, state, times, kinds, records."""
    tab = dec.build_decoder(db)
    s = dec.new_state(len(tab.wheels))
    k = len(frames)
    ts = np.array([m.timestamp if t is None else t for m, t in frames])
    data = np.zeros((k, 8), np.uint8)
    for i, (m, _) in enumerate(frames):
        data[i, :min(8, len(m.data))] = np.frombuffer(bytes(m.data)[:8], np.uint8)
    kinds, recs = np.zeros(k, np.int64), np.full((k, dec.REC_SIZE), -7.0)
    dec.decode_frames(tab.ids, tab.sig_i, tab.sig_f, s.st_i, s.st_f, s.counts, ts,
                      np.array([m.arbitration_id for m, _ in frames], np.int64),
                      np.array([dec.message_flags(m) for m, _ in frames], np.int64),
                      np.array([m.dlc for m, _ in frames], np.int64),
                      np.array([len(m.data) for m, _ in frames], np.int64), data, kinds, recs)
    return tab, s, ts, kinds, recs


def stream_digest(seed: int = 3, n: int = 4000) -> str:
    """sha256 over everything the compiled stages produce for a fixed stream."""
    h = hashlib.sha256()
    tab, s, ts, kinds, recs = decode_chunk([(m, t) for m, t in random_frames(random.Random(seed), n, DB)
                                            if m != "reset"])
    for a in (kinds, recs, s.st_i, s.st_f, s.counts):
        h.update(np.ascontiguousarray(a).tobytes())
    e = enc.Encoder(DB)
    for op, args in random_outputs(random.Random(seed), n // 4):
        h.update(repr(_frame(getattr(e, op)(*args))).encode())
    h.update(e.state.rolling.tobytes() + e.state.saturated.tobytes())
    return h.hexdigest()


def test_jit_disabled_gives_the_same_results():
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-c", "from tests.test_engine_codec import stream_digest as d; print(d())"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == stream_digest()


def test_chunk_kernel_equals_frame_by_frame():
    """decode_frames over a whole stream = the Decoder frame by frame (same objects, same counters)."""
    frames = [(m, t) for m, t in random_frames(random.Random(11), 3000, DB) if m != "reset"]
    d = dec.Decoder(DB)
    one = [d.decode(m, t) for m, t in frames]
    tab, s, ts, kinds, recs = decode_chunk(frames)
    assert [dec.record_to_frame(kinds[i], recs[i], ts[i], tab.wheels) for i in range(len(frames))] == one
    assert np.array_equal(s.counts, d.state.counts)


# ---------------------------------------------------------------- (a) bit packing against cantools
def _compiled_payload(m, values):
    row = np.zeros(8, np.uint8)
    for s in m.signals:
        ti, tf = dec.signal_row(s)
        enc.encode_signal_raw(row, ti[dec.SIG_START], ti[dec.SIG_LENGTH], bool(ti[dec.SIG_BIG]),
                              enc.scaled_to_raw(values[s.name], tf[dec.SIG_SCALE], tf[dec.SIG_OFFSET]))
    return row[:m.length].tobytes()


@settings(max_examples=60, deadline=None)
@given(which=st.sampled_from(sorted(DBS)), data=st.data())
def test_encode_equals_cantools_on_every_output_signal(which, data):
    for name in OUTPUT_NAMES:
        m = DBS[which].get_message_by_name(name)
        values = {}
        for s in m.signals:
            lsb = st.integers(round((s.minimum - s.offset) / s.scale), round((s.maximum - s.offset) / s.scale))
            values[s.name] = data.draw(st.one_of(
                st.floats(s.minimum, s.maximum),                              # anywhere in range
                lsb.map(lambda r, s=s: (r + 0.5) * s.scale + s.offset).filter(lambda v, s=s: v <= s.maximum),
                st.sampled_from((s.minimum, s.maximum))), label=s.name)      # rounding ties, the ends
        assert _compiled_payload(m, values) == m.encode(values, scaling=True, padding=False, strict=False), values


@settings(max_examples=300, deadline=None)
@given(m=layouts(), data=st.data())
def test_encode_signal_any_layout(m, data):
    s = m.signals[0]
    lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    raw = data.draw(st.integers(lo, hi))
    row = np.zeros(8, np.uint8)
    ti, tf = dec.signal_row(s)
    enc.encode_signal_raw(row, ti[dec.SIG_START], ti[dec.SIG_LENGTH], bool(ti[dec.SIG_BIG]), raw)
    assert row.tobytes() == m.encode({"X": raw}, scaling=False, padding=False, strict=False)
    value = data.draw(st.floats(-1e6, 1e6))
    want = s.conversion.numeric_scaled_to_raw(value)
    assert enc.scaled_to_raw(value, tf[dec.SIG_SCALE], tf[dec.SIG_OFFSET]) == want


def test_build_encoder_refuses_what_it_cannot_send():
    def broken(name, **change):
        db = cantools.database.load_string(MOTOROLA_DBC, "dbc")
        for out in OUTPUT_NAMES:
            m = motorola_copy(DB.get_message_by_name(out))
            if out == "WHEEL_SPEED_RL":
                for k, v in change.items():
                    setattr(m.get_signal_by_name(name), k, v)
            db.messages.append(m)
        db.refresh()
        return db

    with pytest.raises(ValueError, match="WHEEL_SPEED_RL.Speed: the signal needs a range"):
        enc.build_encoder(broken("Speed", minimum=None))
    with pytest.raises(ValueError, match="WHEEL_SPEED_RL.LinearSpeed: range .* does not fit"):
        enc.build_encoder(broken("LinearSpeed", maximum=1000.0))
    with pytest.raises(ValueError, match="WHEEL_SPEED_RL.Speed: IEEE float"):
        enc.build_encoder(broken("Speed", conversion=cantools.database.conversion.BaseConversion.factory(
            scale=1, offset=0, is_float=True)))


# ---------------------------------------------------------------- (b) random output calls
def random_outputs(rng: random.Random, n: int):
    """Calls of the output encoder: values in and far out of range, NaN, inf, None, every quality."""
    def value(span):
        return rng.choice((math.nan, math.inf, -math.inf, None, rng.uniform(-span, span), rng.uniform(-1, 1),
                           rng.uniform(-10 * span, 10 * span), 0.0, rng.randrange(-span, span) + 0.5))

    for _ in range(n):
        w, t = rng.choice(codec.WHEELS), rng.uniform(0, 1000)
        op = rng.choice(("speed", "accel", "lock", "diag", "status"))
        if op == "speed":
            yield op, (w, t, value(400), rng.choice((rng.uniform(0, 3), 0.3, math.nan)), rng.randrange(4))
        elif op == "accel":
            yield op, (w, t, value(4000), rng.randrange(4))
        elif op == "lock":
            slip = value(150)
            yield op, (w, t, rng.random() < 0.5, slip, rng.choice((rng.uniform(-100, 70000), rng.randrange(70000))))
        elif op == "diag":
            model = {name: value(20) for name in enc.DIAG_FIELDS if rng.random() < 0.8}
            yield op, (w, t, model, rng.randrange(-5, 80))
        else:
            faults = {x: rng.randrange(4) for x in codec.WHEELS if rng.random() < 0.7}
            yield op, (t, rng.choice((rng.uniform(0, 70000), rng.randrange(70000))), faults, rng.randrange(70000),
                       rng.randrange(300), rng.randrange(300), rng.choice((rng.uniform(-10, 200), 30.25, 0.75)))


def _frame(result):
    msg, q = result if isinstance(result, tuple) else (result, None)
    return msg.timestamp, msg.arbitration_id, msg.is_extended_id, bytes(msg.data), q
