"""Vectorised decode/encode (gateway.offline.bitcodec) against cantools, on random payloads and values:
the project DBC and a DBC with big-endian, signed, offset and short messages."""
import cantools
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.offline.bitcodec import MessageCodec

MIXED_DBC = '''VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 100 MIXED: 8 A
 SG_ BeSigned : 7|12@0- (0.5,-3) [-1027|1000] "" B
 SG_ LeSmall : 8|4@1+ (1,0) [0|15] "" B
 SG_ BeU : 23|16@0+ (1,0) [0|65535] "" B
 SG_ LeInt : 32|8@1- (2,1) [-255|255] "" B
 SG_ LeOff : 40|10@1+ (0.1,5) [5|107.3] "" B
 SG_ Bit : 55|1@0+ (1,0) [0|1] "" B
 SG_ BeSmall : 53|3@0+ (1,0) [0|7] "" B
 SG_ LeU : 56|8@1+ (0.25,0) [0|63.75] "" B
BO_ 101 SHORT: 5 A
 SG_ Be20 : 7|20@0- (0.01,0) [-5242.88|5242.87] "" B
 SG_ Le4 : 16|4@1- (1,0) [-8|7] "" B
 SG_ Le12 : 24|12@1+ (3,-100) [-100|12185] "" B
 SG_ Be4 : 39|4@0+ (1,0) [0|15] "" B
VAL_ 101 Le4 -8 "NotAvailable" ;
'''


def databases():
    return [load_dbc(), cantools.database.load_string(MIXED_DBC, database_format="dbc", strict=True)]


@pytest.mark.parametrize("db", databases(), ids=["project", "mixed"])
def test_decode_matches_cantools(db):
    rng = np.random.default_rng(3)
    for m in db.messages:
        c = MessageCodec(m)
        data = rng.integers(0, 256, (400, 8), dtype=np.uint8)
        raw = c.decode_raw(data)
        for i in range(len(data)):
            payload = bytes(data[i, :m.length])
            ref_raw = m.decode(payload, decode_choices=False, scaling=False)
            ref = m.decode(payload, decode_choices=False, scaling=True)
            for name in ref:
                assert raw[name][i] == ref_raw[name], (m.name, name)
                got = c.signals[name].scaled(raw[name][i:i + 1])[0]
                assert got == ref[name] and type(got.item()) is type(ref[name]), (m.name, name)


@pytest.mark.parametrize("db", databases(), ids=["project", "mixed"])
def test_encode_matches_cantools(db):
    rng = np.random.default_rng(4)
    for m in db.messages:
        c = MessageCodec(m)
        n = 300
        raws = {}
        for s in m.signals:
            lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
            raws[s.name] = rng.integers(lo, hi + 1, n)
        enc = c.encode_raw(raws, n)
        for i in range(n):
            ref = m.encode({k: int(v[i]) for k, v in raws.items()}, scaling=False, strict=False)
            assert bytes(enc[i]) == ref, m.name


@pytest.mark.parametrize("db", databases(), ids=["project", "mixed"])
def test_scaled_to_raw_matches_cantools(db):
    rng = np.random.default_rng(5)
    for m in db.messages:
        c = MessageCodec(m)
        for s in m.signals:
            sc = c.signals[s.name]
            lo, hi = s.minimum, s.maximum
            k = rng.integers(-50, 50, 200)
            ties = (np.round(np.clip(rng.uniform(lo, hi, 200), lo, hi) / s.scale) + 0.5 + 0 * k) * s.scale + s.offset
            values = np.concatenate([rng.uniform(lo, hi, 500), np.clip(ties, lo, hi), [lo, hi]])
            got = sc.to_raw(values)
            conv = s.conversion
            for v, g in zip(values.tolist(), got.tolist()):
                assert g == conv.numeric_scaled_to_raw(v), (m.name, s.name, v)


def test_payload_words_of_short_messages():
    db = cantools.database.load_string(MIXED_DBC, database_format="dbc", strict=True)
    m = db.get_message_by_name("SHORT")
    c = MessageCodec(m)
    data = np.zeros((1, 8), np.uint8)
    data[0, :5] = [0x12, 0x34, 0x56, 0x78, 0x9A]
    raw = c.decode_raw(data)
    assert {k: int(v[0]) for k, v in raw.items()} == m.decode(bytes(data[0, :5]), scaling=False, decode_choices=False)
