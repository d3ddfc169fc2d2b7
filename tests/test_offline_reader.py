"""The fast candump reader gives exactly python-can's messages (python-can's CanutilsLogReader is the reference),
and the fast writer exactly python-can's text."""
import io
import random

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from gateway.offline.candump import format_candump, read_candump
from gateway.offline.frames import FrameTable, LogFormatError, message_key, read_messages


def python_can(path):
    return [message_key(m) for m in can.LogReader(str(path))]


def fast(path):
    return [message_key(m) for m in read_candump(path).to_messages()]


def check(tmp_path, text: str | bytes, name="x.log"):
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    ref = python_can(p)
    got = fast(p)
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert a == b
    return ref


VARIETY = """\
(0.000000) can0 081#26128070C1B06F00 R
(0.000100) can0 123#R
(0.000200) can0 123#R5 T
(0.000300) can0 1234ABCD#DEADBEEF T
(0.000400) can0 00000123#R8
(0.000500) vcan1 7FF# R
(0.000600) 0 1#01
(0.000700) 12 2#0102 t
(0.000800) my-bus_1 3#010203 r
(0.000900) can0 20000080#0000000000000000
(0.001000) can0 20000004#0000000000000000 R
(0.001100) can0 080#00112233445566778899 R
(10.001200) can0 088#0011223344556677 R
(1700000000.123456) can0 089#00 R
(0.5) can0 08A#AA
(12.000000000) can0 08B#BBBB T
(0.001300) can0 123##1001122 R
(0.001400) can0 124##3 T
(0.001500) can0 1aB#aabbCCdd R

(0.001600) can0 08C#0A0B0C0D0E0F1011 R
"""


def test_variety_of_lines(tmp_path):
    ref = check(tmp_path, VARIETY)
    kinds = {(m[1], m[2], m[3], m[4], m[5], m[8], m[9]) for m in ref}
    assert len(kinds) > 12          # really different frames: ext/std, remote, error, FD, rx/tx, DLCs


def test_crlf_tabs_spaces_and_odd_lines(tmp_path):
    text = VARIETY.replace("\n", "\r\n")
    check(tmp_path, text, "crlf.log")
    check(tmp_path, "(0.1)\tcan0\t123#11 R\n(0.2)  can0 124#22\n   \n(0.3) can0 125#33 R   \n", "tabs.log")
    check(tmp_path, "(0.1) can0 123#11 R\n(0.2) can0 124#22 R", "no_final_newline.log")
    check(tmp_path, "", "empty.log")
    check(tmp_path, "\n\n\n", "blank.log")
    check(tmp_path, "(0.1) can0 12#1 R\n(0.2) can0 13#123 R\n", "odd_hex.log")
    check(tmp_path, "(-0.5) can0 12#11 R\n(+1.5) can0 13#22 R\n(1e-3) can0 14#33\n", "signs.log")
    check(tmp_path, "(0.1) kanal\u00e4 12#11 R\n".encode(), "utf8.log")


def test_malformed_lines_raise_like_python_can(tmp_path):
    """Where python-can's reader raises, the fast reader raises too, as LogFormatError naming the file, the line
    number and the expected form; where python-can reads the line, it reads the same."""
    for i, bad in enumerate(["(0.1) can0 123#11 R extra\n", "(0.1) can0\n", "(x) can0 123#11\n",
                             "(0.1) can0 123#GG R\n", "(0.1) can0 123#R5x\n", "hello world\n"]):
        p = tmp_path / f"bad{i}.log"
        p.write_text("(0.0) can0 100#00 R\n" * 100 + bad + "(0.2) can0 100#00 R\n")
        try:
            ref = python_can(p)
        except Exception:
            with pytest.raises(LogFormatError) as exc:
                read_candump(p)
            msg = str(exc.value)
            assert msg.startswith(f"{p}:101: ") and "expected a candump -L line" in msg, msg
            assert repr(bad.strip()) in msg, msg
        else:
            assert fast(p) == ref
    with pytest.raises(LogFormatError, match=r"bin\.log:3: unreadable line \(not utf-8 text\)"):
        (tmp_path / "bin.log").write_bytes(b"(0.0) can0 100#00 R\n" * 2 + bytes(range(128, 256)) + b"\n")
        read_candump(tmp_path / "bin.log", encoding="utf-8")


@pytest.mark.parametrize("name,text,where", [
    ("g.csv", "timestamp,arbitration_id,extended,remote,error,dlc,data\n1.0,0x80,0,0,0,8,AAAAAAAAAAA=\nx,y\n",
     "g.csv:3:"),
    ("g.trc", ";$FILEVERSION=1.1\n;$STARTTIME=45000.0\n;\n      1)         0.1  Rx         0080  8  00 00 00 00 00 00 00 00\n"
              "nonsense line\n", "g.trc:5:"),
    ("g.blf", "not a blf file at all", "g.blf: not readable as a Vector BLF log"),
    ("g.xyz", "(0.0) can0 100#00\n", "g.xyz: unknown log format '.xyz'"),
])
def test_read_messages_names_file_and_line(tmp_path, name, text, where):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(LogFormatError) as exc:
        list(read_messages(p))
    assert str(exc.value).startswith(f"{tmp_path}/{where}"), str(exc.value)


def test_read_messages_gives_python_cans_messages(tmp_path):
    """Where nothing is wrong, read_messages is exactly can.LogReader, in every text and binary format."""
    msgs = [can.Message(timestamp=1.0 + i / 1000, arbitration_id=0x80 + i % 9, data=bytes([i % 256] * 8),
                        channel="can0") for i in range(50)]
    for suffix in (".log", ".asc", ".blf", ".csv", ".trc", ".mf4", ".log.gz"):
        p = tmp_path / f"m{suffix}"
        with can.Logger(str(p)) as w:
            for m in msgs:
                w.on_message_received(m)
        assert [message_key(m) for m in read_messages(p)] == python_can(p), suffix


def test_simulated_log(tmp_path):
    from gateway.config import GatewayConfig
    from gateway.sim import generate_frames, make_scenario, write_log
    from gateway.sim.ecu import sensors_for
    frames = generate_frames(make_scenario("abs", 1.0), sensors_for(GatewayConfig()), seed=4, t0=12345.678)
    p = tmp_path / "sim.log"
    write_log(p, frames, channel="vcan0")
    assert fast(p) == python_can(p)


def _line(r: random.Random) -> str:
    ts = r.choice([f"{r.uniform(0, 99999):.6f}", f"{r.uniform(0, 2e9):.6f}", f"{r.uniform(0, 10):.{r.randint(0, 9)}f}"])
    chan = r.choice(["can0", "vcan0", "can1", "0", "3", "c", "bus-A_2"])
    ext = r.random() < 0.3
    cid = r.randrange(1 << 29) if ext else r.randrange(1 << 11)
    ids = f"{cid:08X}" if ext else f"{cid:03X}"
    if r.random() < 0.05:
        ids = "20000080"
    kind = r.random()
    if kind < 0.1:
        data = "R" + (str(r.randint(0, 8)) if r.random() < 0.5 else "")
    elif kind < 0.15:
        data = f"#{r.randint(0, 3)}" + "".join(f"{r.randrange(256):02X}" for _ in range(r.choice([8, 12, 16, 64])))
    else:
        n = r.choice([8, 8, 8, 0, 1, 2, 3, 4, 5, 6, 7])
        data = "".join(f"{r.randrange(256):02x}" if r.random() < 0.2 else f"{r.randrange(256):02X}" for _ in range(n))
    tail = r.choice(["", " R", " T", " r", " t"])
    return f"({ts}) {chan} {ids}#{data}{tail}"


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 32 - 1))
def test_random_logs(tmp_path_factory, seed):
    r = random.Random(seed)
    lines = []
    for _ in range(r.randint(1, 300)):
        if r.random() < 0.7 and lines:
            lines.append(lines[-1][:1] + lines[-1][1:])   # runs of equal layout (the in-place path)
        lines.append(_line(r))
    p = tmp_path_factory.mktemp("rnd") / "r.log"
    p.write_text("\n".join(lines) + "\n")
    assert fast(p) == python_can(p)


def test_long_runs_use_the_vectorised_path(tmp_path):
    line = "(1.000000) can0 081#26128070C1B06F00 R\n"
    p = tmp_path / "run.log"
    p.write_text(line * 5000 + "(2.5) can0 082#01 T\n" + line * 70)
    assert fast(p) == python_can(p)


# ---------------------------------------------------------------- writer
def python_can_text(msgs, channel):
    buf = io.StringIO()
    w = can.io.CanutilsLogWriter(buf, channel=channel)
    for m in msgs:
        w.on_message_received(m)
    return buf.getvalue().encode()


@pytest.mark.parametrize("t0", [0.0, 9.9995, 123456.7, 1_700_000_000.0])
def test_writer_matches_python_can(t0):
    rng = np.random.default_rng(int(t0))
    n = 3000
    us = np.sort(rng.integers(0, 30_000_000, n)) + int(round(t0 * 1e6))
    ts = us / 1e6
    ids = rng.integers(0, 0x800, n)
    dlen = rng.choice([8, 8, 8, 4, 0, 1], n)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    for i in range(n):
        data[i, dlen[i]:] = 0
    text = format_candump(ts, ids, data, dlen, "can0")
    msgs = [can.Message(timestamp=float(ts[i]), arbitration_id=int(ids[i]), is_extended_id=False, is_rx=False,
                        data=bytes(data[i, :dlen[i]]), channel="can0") for i in range(n)]
    assert text == python_can_text(msgs, "can0")


def test_frame_table_round_trip():
    msgs = [can.Message(timestamp=1.5, arbitration_id=0x123, data=b"\x01\x02", channel="a", is_rx=False),
            can.Message(timestamp=2.5, arbitration_id=0x1234567, is_extended_id=True, is_remote_frame=True, dlc=5,
                        channel=3),
            can.Message(timestamp=3.5, is_error_frame=True),
            can.Message(timestamp=4.5, arbitration_id=0x10, is_fd=True, bitrate_switch=True, data=bytes(range(12)),
                        channel="a")]
    assert [message_key(m) for m in FrameTable.from_messages(msgs).to_messages()] == [message_key(m) for m in msgs]


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(VARIETY.splitlines()), st.integers(1, 150)), min_size=0, max_size=12),
       st.integers(1, 200), st.booleans())
def test_the_log_in_pieces_is_the_whole_log(tmp_path_factory, runs, piece, newline_at_end):
    """``read_tables`` (pieces of a few lines, parsed by a reader thread ahead of the consumer) gives the very
    frames ``read_candump`` gives for the whole file, in order - runs of one layout cut anywhere, python-can's
    lines, empty lines, a last line without its newline."""
    from gateway.offline import candump, read_tables

    lines = [line for line, k in runs for _ in range(k)]    # runs of >= 64 equal lines take the fast path
    p = tmp_path_factory.mktemp("pieces") / "x.log"
    p.write_text("\n".join(lines) + ("\n" if newline_at_end and lines else ""))
    whole = [message_key(m) for m in read_candump(p).to_messages()]
    parts = [message_key(m) for t in candump.iter_candump(p, lines=piece) for m in t.to_messages()]
    assert parts == whole
    threaded = [message_key(m) for t in read_tables(p, read_ahead=1, lines=piece) for m in t.to_messages()]
    assert threaded == whole


def test_a_bad_line_in_a_later_piece_names_its_own_line_number(tmp_path):
    from gateway.offline import candump, read_tables

    p = tmp_path / "bad.log"
    p.write_text("(0.0) can0 100#00 R\n" * 300 + "(0.1) can0 123#GG R\n" + "(0.2) can0 100#00 R\n" * 5)
    with pytest.raises(LogFormatError, match=r"bad\.log:301: "):
        list(candump.iter_candump(p, lines=64))
    with pytest.raises(LogFormatError, match=r"bad\.log:301: "):
        list(read_tables(p))
    with pytest.raises(FileNotFoundError):
        list(read_tables(tmp_path / "missing.log"))
