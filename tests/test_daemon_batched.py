"""The daemon's batched receive: it drains the bus at the output ticks (SocketCAN: the kernel socket itself,
``recvmsg`` until empty; elsewhere python-can's ``recv(timeout=0)``) and hands each batch to the core.

Checked on python-can's virtual bus and on the SocketCAN stand-in (``SeqpacketBus``: kernel ``can_frame``
structs with SO_TIMESTAMPNS stamps on an AF_UNIX SOCK_SEQPACKET pair, read by the very reader SocketCAN gets):
a live run gives exactly the outputs of the replay of its ``--record``; a burst larger than one drain; a quiet
bus still emits (invalid) outputs by the timer; the raw reader gives what python-can's ``capture_message`` does.
"""
import asyncio
import gc
import math
import os
import socket
import struct
import threading
import time

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import capture_message
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway import daemon
from gateway.codec import load_dbc
from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GRACE, GatewayCore
from gateway.daemon import acceptance_filters, serve
from gateway.offline.frames import message_key
from gateway.outputs import decode_outputs
from gateway.record import Recorder
from gateway.replay import replay_frames
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for
from gateway.socketcan import SO_TIMESTAMPNS, FrameReader, SeqpacketBus, can_frame_struct

DB = load_dbc()


def two_wheels():
    return GatewayConfig(wheels={"FL": WheelSpec("FL"), "FR": WheelSpec("FR")})


class Counting:
    """The core, with the size of every batch the daemon handed it."""

    def __init__(self, core):
        self._core = core
        self.batches = []

    def on_frames(self, msgs):
        self.batches.append(len(msgs))
        return self._core.on_frames(msgs)

    def on_table(self, table):        # the daemon hands a socket drain over as arrays when the core takes them
        self.batches.append(len(table))
        return self._core.on_table(table)

    def outputs_of_table(self, table):   # ... and takes the outputs back as arrays
        self.batches.append(len(table))
        return self._core.outputs_of_table(table)

    def __getattr__(self, name):
        return getattr(self._core, name)


class PairECU:
    """The peer of a SeqpacketBus: sends frames as kernel structs (paced, or at once), and reads back what the
    daemon sends (as another node on a SocketCAN bus would)."""

    def __init__(self, peer: socket.socket):
        self.peer = peer
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)   # room for a burst (net.core.wmem_max)
        peer.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)    # capture_message needs the stamp
        self.received: list[can.Message] = []
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        self.peer.settimeout(0.05)
        while not self._stop.is_set():
            try:
                m = capture_message(self.peer)
            except can.CanOperationError:
                continue   # a time-out
            except struct.error:
                return     # the daemon's end closed
            self.received.append(m)

    def send(self, frames, paced=True):
        t0, first = time.monotonic(), frames[0].timestamp
        for m in frames:
            if paced:
                d = t0 + (m.timestamp - first) - time.monotonic()
                if d > 0:
                    time.sleep(d)
            self.peer.sendall(can_frame_struct(m.arbitration_id, bytes(m.data)))

    def close(self):
        self._stop.set()
        self._reader.join(2)


def input_frames(scenario="lock", seconds=1.2, config=None, seed=3):
    cfg = config or two_wheels()
    return generate_frames(make_scenario(scenario, seconds), sensors_for(cfg), seed=seed)


async def live_run(tmp_path, kind, frames, config, *, paced=True, queued=False, quiet_tail=0.3):
    """The daemon (``serve``, with --record) on ``kind`` ("virtual" or "pair") fed with ``frames``; returns
    (core, record, ECU peer or None). ``queued``: every frame is already waiting in the socket (the bus's
    queue) when the daemon starts - a burst, as after a stall of the daemon."""
    core = Counting(GatewayCore(config))
    core.warm_up()      # as `run` does before it opens the bus: a compile must not stall the live loop
    rec = Recorder(tmp_path / "rec", "can0")
    ecu_peer = None
    if kind == "virtual":
        ch = f"batched-{os.getpid()}-{time.monotonic_ns()}"
        bus = can.Bus(interface="virtual", channel=ch, can_filters=acceptance_filters(core.db))
        ecu_bus = can.Bus(interface="virtual", channel=ch)

        def send(fr):
            t0, first = time.monotonic(), fr[0].timestamp
            for m in fr:
                if paced:
                    d = t0 + (m.timestamp - first) - time.monotonic()
                    if d > 0:
                        time.sleep(d)
                ecu_bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
    else:
        bus, peer = SeqpacketBus.pair("can0")
        ecu_peer = PairECU(peer)
        send = lambda fr: ecu_peer.send(fr, paced)   # noqa: E731
    stop = asyncio.Event()
    core.handed = []     # (instant handed to the bus, frame) of every output

    def on_outputs(msgs):
        now = time.time()
        core.frozen_while_serving = gc.get_freeze_count()
        core.handed += [(now, m) for m in msgs]
    if queued:
        send(frames)
    task = asyncio.create_task(serve(core, bus, stop, recorder=rec, on_outputs=on_outputs))
    await asyncio.sleep(0.15)
    if not queued:
        sender = threading.Thread(target=send, args=(frames,), daemon=True)
        sender.start()
        while sender.is_alive():
            await asyncio.sleep(0.05)
    deadline = time.monotonic() + 20
    while core.stats.received < len(frames) and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    await asyncio.sleep(quiet_tail)
    stop.set()
    assert await asyncio.wait_for(task, 10) == 0
    rec.close()
    bus.shutdown()
    if kind == "virtual":
        ecu_bus.shutdown()
    else:
        await asyncio.sleep(0.1)
        ecu_peer.close()
        peer.close()
    record = [m for f in rec.files() for m in can.LogReader(str(f))]
    return core, record, ecu_peer


def out_key(m):
    return m.arbitration_id, bytes(m.data), round(m.timestamp, 6)


def assert_replay_of_record_gives_the_live_outputs(core, record, config, min_outputs=100):
    """Replay the record's inputs through a fresh core whose clock starts where the daemon's did, then let its
    timer speak up to the daemon's last output (after the last input only the daemon's timer ran): every
    output is the daemon's, byte for byte, stamp for stamp, in the same order."""
    # a frame reaching the daemon after the timer spoke for its tick (held > GRACE between its stamp and the
    # queue; here the stamp is taken as it is queued) is the one case where the replay may differ, by design
    assert core.stats.late_frames == 0
    inputs = [m for m in record if m.is_rx]
    live = [m for m in record if not m.is_rx]
    assert len(inputs) == core.stats.received
    rep = GatewayCore(config)
    rep.start_clock(core.start)
    replayed = []
    replay_frames(rep, inputs, replayed.append)
    replayed += rep.on_time(max(m.timestamp for m in live) + 1e-6)
    got = [out_key(m) for m in live]
    want = [out_key(m) for m in replayed]
    assert len(got) > min_outputs
    first_diff = next((i for i, (a, b) in enumerate(zip(got, want)) if a != b), None)
    assert got == want, (len(got), len(want), first_diff)
    assert rep.counters()["received"] == core.counters()["received"]
    assert rep.counters()["rejected"] == core.counters()["rejected"]


@pytest.mark.parametrize("kind", ["virtual", "pair"])
async def test_live_batched_run_equals_the_replay_of_its_record(tmp_path, kind):
    cfg = two_wheels()
    frames = input_frames("lock", 1.5, cfg)
    core, record, ecu = await live_run(tmp_path, kind, frames, cfg)
    assert core.stats.received == len(frames)
    assert max(core.batches) > 1, "the daemon handled the frames one by one"
    assert len(core.batches) < len(frames) / 2
    assert_replay_of_record_gives_the_live_outputs(core, record, cfg)
    # the lock of FL went out as an event (stamped with the input that decided it, off the 100 ms grid of the
    # periodic repeats), at the next drain: within DRAIN_PERIOD + the batch's processing on an idle machine
    lock_id = DB.get_message_by_name("WHEEL_LOCK_FL").frame_id
    events = [(t, m) for t, m in core.handed if m.arbitration_id == lock_id
              and abs(m.timestamp * 10 - round(m.timestamp * 10)) > 1e-3
              and DB.decode_message(lock_id, m.data, decode_choices=False)["Locked"] == 1]
    assert events, "no WHEEL_LOCK event frame for the locked wheel"
    delay = events[0][0] - events[0][1].timestamp
    print(f"\n{kind}: lock event handed to the bus {1e3 * delay:.2f} ms after its deciding frame arrived")
    assert delay < 0.5
    if ecu is not None:   # the stand-in delivered every output to the other node
        sent = [m for m in record if not m.is_rx]
        assert [(m.arbitration_id, bytes(m.data)) for m in ecu.received] == \
            [(m.arbitration_id, bytes(m.data)) for m in sent]


@pytest.mark.parametrize("kind", ["virtual", "pair"])
async def test_burst_larger_than_one_drain(tmp_path, kind, monkeypatch):
    monkeypatch.setattr(daemon, "DRAIN_LIMIT", 128)
    cfg = two_wheels()
    frames = input_frames("constant", 0.5, cfg)[:900]
    core, record, _ = await live_run(tmp_path, kind, frames, cfg, paced=False, queued=True)
    assert core.stats.received == len(frames) and sum(core.batches) == len(frames)
    assert max(core.batches) == 128 and sum(b == 128 for b in core.batches) >= 3, core.batches
    assert_replay_of_record_gives_the_live_outputs(core, record, cfg, min_outputs=20)


async def test_quiet_bus_still_emits_invalid_outputs_by_the_timer(tmp_path):
    cfg = GatewayConfig(wheels={"FL": WheelSpec("FL")})
    frames = input_frames("constant", 0.3, cfg)
    core, record, ecu = await live_run(tmp_path, "pair", frames, cfg, quiet_tail=0.6)
    out = [m for m in record if not m.is_rx]
    last_in = max(m.timestamp for m in record if m.is_rx)
    fl = decode_outputs(out, DB)["FL"]
    quiet = fl["t"] > last_in + cfg.wheels["FL"].stale_timeout + 2 * GRACE
    assert quiet.sum() >= 25, "outputs stopped when the bus went quiet"
    assert (fl["quality"][quiet] == 2).all() and all(math.isnan(v) for v in fl["speed"][quiet])
    # sent by the timer: stamped GRACE after their tick, one per 10 ms tick, none omitted
    ticks = fl["t"][quiet] - GRACE
    assert max(abs(t * 100 - round(t * 100)) for t in ticks) < 1e-3
    steps = [round((b - a) * 100) for a, b in zip(ticks, ticks[1:])]
    assert set(steps) == {1}, steps
    assert core.stats.timer_outputs > 0
    assert len(ecu.received) == len(out)
    # the long-lived heap is out of the cyclic collector's sight while serving, and given back after
    assert core.frozen_while_serving > 10_000 and gc.get_freeze_count() == 0


# ---------------------------------------------------------------- the raw reader against python-can's own
frame_fields = st.tuples(st.integers(0, 0xFFFFFFFF), st.integers(0, 64), st.integers(0, 255), st.integers(0, 15),
                         st.binary(min_size=8, max_size=8), st.booleans(), st.binary(min_size=64, max_size=64))


#: the frames a gateway really gets: classic, DLC 0-8, standard ids (or flagged: error, remote, extended)
ordinary_fields = st.tuples(st.one_of(st.integers(0, 0x7FF), st.integers(0, 0xFFFFFFFF)), st.integers(0, 8),
                            st.just(0), st.just(0), st.binary(min_size=8, max_size=8), st.just(False),
                            st.just(bytes(64)))


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.lists(frame_fields, min_size=1, max_size=40), st.lists(ordinary_fields, min_size=1, max_size=40)))
def test_raw_reader_gives_what_capture_message_gives(fields):
    """Any struct the socket may carry (classic and FD, flags, odd lengths, len8_dlc) gives the very message
    python-can's SocketcanBus.recv would give: same time stamp (SO_TIMESTAMPNS), id, flags, DLC, data."""
    raws = []
    for can_id, ln, fl, len8, data, fd, fd_data in fields:
        if fd:
            raws.append(struct.pack("=IBB1xB", can_id, ln, fl, len8) + fd_data)
        else:
            raws.append(struct.pack("=IBB1xB", can_id, min(ln, 15), fl, len8) + data)
    ref_bus, ref_peer = SeqpacketBus.pair("can0")
    raw_bus, raw_peer = SeqpacketBus.pair("can0")
    one_bus, one_peer = SeqpacketBus.pair("can0")
    try:
        for r in raws:
            ref_peer.send(r)
            raw_peer.send(r)
            one_peer.send(r)
        # recvmmsg into the reader's buffers, and Python's recvmsg per frame, give the same table
        batched, single = FrameReader(raw_bus.socket, "can0"), FrameReader(one_bus.socket, "can0", batched=False)
        assert batched._mm is not None and single._mm is None
        a, b = batched.drain(), single.drain()
        assert a[1] and b[1]
        for name in ("arb_id", "is_ext", "is_remote", "is_error", "is_fd", "brs", "esi", "is_rx", "dlc", "dlen",
                     "data"):
            assert np.array_equal(getattr(a[0], name), getattr(b[0], name)), name
        sent_from = time.time()
        for r in raws:
            raw_peer.send(r)
        want = []
        for _ in raws:
            m = capture_message(ref_bus.socket)
            m.channel = "can0"         # SocketcanBus.recv: "default to our own channel"
            want.append(m)
        table, empty = FrameReader(raw_bus.socket, "can0").drain()
        drained_at = time.time()
        got = table.to_messages()
        assert empty and len(got) == len(want)
        assert all(not row[n:].any() for row, n in zip(table.data, table.dlen))   # FrameTable: zero padded
        for g, w in zip(got, want):
            assert message_key(g)[1:] == message_key(w)[1:]
            # two sends, two stamps, not equal: each is the kernel's, taken between the send and the drain
            assert sent_from - 1e-3 <= g.timestamp <= drained_at
        # the same stamp bytes give the same float as python-can's sum
        again = SeqpacketBus.pair("can0")
        try:
            again[1].send(raws[0])
            anc_bus = again[0].socket
            cf, anc, flags, _ = anc_bus.recvmsg(72, socket.CMSG_SPACE(16), socket.MSG_PEEK)
            sec, ns = struct.unpack("@ll", anc[0][2])
            t, _ = FrameReader(anc_bus, "can0").drain()
            assert t.ts[0] == sec + ns * 1e-9
        finally:
            again[0].shutdown()
            again[1].close()
    finally:
        for b, p in ((ref_bus, ref_peer), (raw_bus, raw_peer), (one_bus, one_peer)):
            b.shutdown()
            p.close()


def test_link_down_during_a_drain_keeps_the_frames_read_before_it():
    """A receive error part-way through a drain: the frames already read are handed on, the error with them."""
    import errno

    from gateway.socketcan import ReceiveError

    class FailingSocket:
        def __init__(self, sock):
            self.sock, self.n = sock, 0

        def recvmsg(self, *a):
            self.n += 1
            if self.n == 3:
                raise OSError(errno.ENETDOWN, "Network is down")
            return self.sock.recvmsg(*a)

        def setsockopt(self, *a):
            return self.sock.setsockopt(*a)

        def fileno(self):
            return self.sock.fileno()

    bus, peer = SeqpacketBus.pair("can0")
    try:
        for i in range(4):
            peer.send(can_frame_struct(0x081, bytes([i] * 8)))
        reader = FrameReader(FailingSocket(bus.socket), "can0")
        with pytest.raises(ReceiveError) as info:
            reader.drain()
        assert len(info.value.table) == 2 and info.value.error.errno == errno.ENETDOWN
        assert daemon.is_link_down(info.value.error)
        t, empty = reader.drain()
        assert len(t) == 2 and empty
    finally:
        bus.shutdown()
        peer.close()


# ---------------------------------------------------------------- the raw writer against python-can's own
@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.integers(0, 8), st.binary(min_size=8, max_size=8)),
                min_size=1, max_size=300))
def test_raw_writer_sends_what_python_can_would(frames):
    """``FrameWriter`` (one sendmmsg of records packed by a compiled kernel; Python's send per record where
    there is no sendmmsg) puts on the socket exactly python-can's ``build_can_frame`` of each output frame,
    in order, payload zero padded beyond its length - more frames than its buffer holds included."""
    from can.interfaces.socketcan.socketcan import build_can_frame

    from gateway.engine.api import OutputFrames
    from gateway.socketcan import FrameWriter

    ids = np.array([f[0] for f in frames], np.int64)
    lengths = np.array([f[1] for f in frames], np.int64)
    data = np.frombuffer(b"".join(f[2] for f in frames), np.uint8).reshape(-1, 8).copy()
    out = OutputFrames(np.zeros(len(frames)), ids, data, lengths)
    # python-can also copies the DLC (0-8) into len8_dlc (byte 7), which the kernel reads only for DLC 9-15 at
    # length 8; the writer leaves it 0, as <linux/can.h> asks
    want = [build_can_frame(can.Message(arbitration_id=a, data=d[:n], is_extended_id=False)) for a, n, d in frames]
    want = [w[:7] + b"\x00" + w[8:] for w in want]
    for batched in (True, False):
        bus, peer = SeqpacketBus.pair("can0")
        peer.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            writer = FrameWriter(bus.socket, limit=64, batched=batched)
            assert (writer._mm is not None) == batched
            taken, errors = writer.write(out)
            assert taken.all() and not errors
            peer.setblocking(False)
            got = []
            try:
                while True:
                    got.append(peer.recv(72))
            except BlockingIOError:
                pass
            assert got == want
        finally:
            bus.shutdown()
            peer.close()
