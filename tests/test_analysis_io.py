"""Bulk reading and vectorised decoding used by the analysis agree with python-can and cantools."""
from __future__ import annotations

import can
import cantools
import numpy as np
import pytest

from gateway.analysis.io import decode_signal, gateway_inputs, read_frames
from gateway.codec import InputDecoder, EncoderFrame, SinCosFrame, load_dbc
from gateway.config import build_config
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

from .conftest import SHARED


def test_vectorised_decode_equals_cantools():
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, (300, 8), dtype=np.uint8)
    dbs = [load_dbc()]
    p = SHARED / "data" / "vehicle-brz" / "sample_can_spec.dbc"
    if p.exists():
        dbs.append(cantools.database.load_file(str(p), strict=False))
    db = cantools.database.load_string('''VERSION ""
BS_:
BU_: X
BO_ 100 M: 8 X
 SG_ BE : 7|12@0- (0.5,1) [-1000|1000] "" X
 SG_ BU : 23|9@0+ (1,0) [0|511] "" X
''', "dbc", strict=False)
    dbs.append(db)
    for d in dbs:
        for m in d.messages:
            rows = [m.decode(bytes(r[:m.length]), decode_choices=False, scaling=True) for r in data]
            for s in m.signals:
                want = np.array([r[s.name] for r in rows], float)
                np.testing.assert_allclose(decode_signal(s, data), want, rtol=0, atol=1e-9, err_msg=f"{m.name}.{s.name}")


def test_inputs_keep_the_decoders_rejects_and_resyncs(tmp_path):
    """A damaged log: a reordered pair, a duplicate and a silence longer than the resync time on SINCOS_FL are
    taken as the gateway's decoder takes them (rejects counted, the resync opens a new gap-free segment)."""
    cfg = build_config(None, ("FL",))
    frames = generate_frames(make_scenario("constant", 2.0), sensors_for(cfg), seed=4)
    fl = [i for i, m in enumerate(frames) if m.arbitration_id == load_dbc().get_message_by_name("SINCOS_FL").frame_id]
    gone = {id(frames[i]) for i in fl[400:500]}          # 0.2 s of SINCOS_FL lost: beyond the resync time
    frames[fl[100]], frames[fl[101]] = frames[fl[101]], frames[fl[100]]
    frames.insert(fl[300] + 1, frames[fl[300]])
    frames = [m for m in frames if id(m) not in gone]
    log = tmp_path / "bad.log"
    write_log(log, frames)
    inp = gateway_inputs(read_frames(log))
    dec = InputDecoder()
    kept = [r for r in (dec.decode(m) for m in can.LogReader(str(log))) if isinstance(r, SinCosFrame) and r.wheel == "FL"]
    s = inp.sincos["FL"]
    np.testing.assert_array_equal(s.frame_index, [r.index for r in kept])
    assert inp.rejected["duplicate"] == 1 and inp.rejected["reordered"] == 1
    resync = [k for k, r in enumerate(kept) if r.resync]
    assert resync and s.segment[2 * resync[0]] == s.segment[2 * resync[0] - 1] + 1


def test_foreign_float_signals():
    """A 32-bit float decodes as cantools does; a double (beyond the engine's 62-bit extraction) is named."""
    db = cantools.database.load_string('''VERSION ""
BS_:
BU_: X
BO_ 100 M: 8 X
 SG_ F : 0|32@1- (2,1) [0|0] "" X
 SG_ G : 39|32@0- (1,0) [0|0] "" X
BO_ 101 D: 8 X
 SG_ W : 0|64@1- (1,0) [0|0] "" X
SIG_VALTYPE_ 100 F : 1;
SIG_VALTYPE_ 100 G : 1;
SIG_VALTYPE_ 101 W : 2;
''', "dbc", strict=False)
    m = db.get_message_by_name("M")
    vals = np.random.default_rng(1).normal(0, 1e3, (50, 2)).astype(np.float32)
    data = np.array([bytearray(m.encode({"F": 2 * float(f) + 1, "G": float(g)})) for f, g in vals], np.uint8)
    np.testing.assert_allclose(decode_signal(m.get_signal_by_name("F"), data), 2 * vals[:, 0].astype(float) + 1)
    np.testing.assert_array_equal(decode_signal(m.get_signal_by_name("G"), data), vals[:, 1].astype(float))
    with pytest.raises(ValueError, match="W"):
        decode_signal(db.get_message_by_name("D").get_signal_by_name("W"), np.zeros((3, 8), np.uint8))


def test_bulk_inputs_equal_the_gateway_decoder(tmp_path):
    cfg = build_config(None, ("FL", "RR"))
    log = tmp_path / "x.log"
    write_log(log, generate_frames(make_scenario("constant", 1.0), sensors_for(cfg), seed=4))
    inp = gateway_inputs(read_frames(log))
    dec = InputDecoder()
    sc, enc = [], []
    for m in can.LogReader(str(log)):
        r = dec.decode(m)
        if isinstance(r, SinCosFrame) and r.wheel == "FL":
            sc.append((r.index, r.sin0, r.cos1))
        elif isinstance(r, EncoderFrame) and r.wheel == "RR":
            enc.append((r.edge_count, r.last_edge_time, r.frame_time))
    s = inp.sincos["FL"]
    np.testing.assert_array_equal(s.frame_index, [x[0] for x in sc])
    np.testing.assert_allclose(s.sin[0::2], [x[1] for x in sc])
    np.testing.assert_allclose(s.cos[1::2], [x[2] for x in sc])
    e = inp.encoder["RR"]
    np.testing.assert_array_equal(e.edge_count, [x[0] for x in enc])
    np.testing.assert_allclose(e.last_edge_time, [x[1] for x in enc], atol=1e-9)
    np.testing.assert_allclose(e.frame_time, [x[2] for x in enc], atol=1e-9)


@pytest.mark.parametrize("suffix", [".asc", ".csv"])
def test_other_log_formats_read_the_same(tmp_path, suffix):
    cfg = build_config(None, ("FL",))
    frames = generate_frames(make_scenario("constant", 0.3), sensors_for(cfg), seed=4)
    for m in frames:
        m.timestamp = float(m.timestamp) + 1000.0   # plain floats (the CSV writer prints numpy's repr)
    write_log(tmp_path / "a.log", frames)
    write_log(tmp_path / f"a{suffix}", frames)
    a, b = read_frames(tmp_path / "a.log"), read_frames(tmp_path / f"a{suffix}")
    assert sorted(a) == sorted(b)
    t0a = min(f.t[0] for f in a.values())
    t0b = min(f.t[0] for f in b.values())          # ASC stores times relative to its start
    for k in a:
        np.testing.assert_array_equal(a[k].data, b[k].data)
        np.testing.assert_allclose(a[k].t - t0a, b[k].t - t0b, atol=2e-5)


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_each_frame_keeps_its_bus(tmp_path, suffix):
    """The same id on two buses is two messages: the reader keeps the channel of every frame (candump's fast
    array parser and python-can's readers alike)."""
    p = tmp_path / f"two{suffix}"
    with can.Logger(str(p)) as w:
        for i in range(20):
            w.on_message_received(can.Message(timestamp=1.0 + 0.01 * i, arbitration_id=0xD0, is_extended_id=False,
                                              data=bytes([i] * 8), channel="can0" if suffix == ".log" else 0))
            w.on_message_received(can.Message(timestamp=1.005 + 0.01 * i, arbitration_id=0xD0, is_extended_id=False,
                                              data=bytes([i] * 6), channel="vcan12" if suffix == ".log" else 1))
    f = read_frames(p)[0xD0]
    names = f.buses()
    assert len(names) == 2, names
    first, second = (f.on_bus(b) for b in names)
    assert set(first.dlc.tolist()) == {8} and set(second.dlc.tolist()) == {6}
    assert len(first) == len(second) == 20
