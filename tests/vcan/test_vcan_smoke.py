"""Smoke tests of the SocketCAN stack the gateway runs on (vcan, python-can, can-utils).

Run them with ``tools/vcan-harness``; they are deselected in the normal run.
Inside the harness VM Python runs ~19x slower than on the host (software
emulation), so frame counts are kept small and nothing depends on pacing.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import time

import can
import pytest

import rxq

pytestmark = pytest.mark.vcan

MARKER_ID = 0x7FF  # frames with this id are sync markers, not payload


def _drain(bus: can.BusABC, expected: int, timeout: float = 10.0) -> list[can.Message]:
    """Receive up to ``expected`` frames, giving up after ``timeout`` s of silence."""
    out = []
    while len(out) < expected:
        msg = bus.recv(timeout=timeout)
        if msg is None:
            break
        out.append(msg)
    return out


def _drain_now(bus: can.BusABC) -> list[can.Message]:
    """Everything already queued on the socket (no waiting)."""
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def _drain_raw_now(sock: socket.socket) -> list[rxq.RxFrame]:
    out = []
    while True:
        try:
            out.append(rxq.recv_frame(sock, socket.MSG_DONTWAIT))
        except BlockingIOError:
            return out


def _payload(n: int) -> list[can.Message]:
    """``n`` distinct frames: standard and extended ids, lengths 0..8, a counter in the data."""
    msgs = []
    for i in range(n):
        ext = i % 3 == 0
        arb = (0x1000000 + i) if ext else (0x100 + i % 0x600)
        length = i % 9
        data = (i.to_bytes(4, "big") * 2)[:length]
        msgs.append(can.Message(arbitration_id=arb, is_extended_id=ext, data=data))
    return msgs


def _key(msg) -> tuple:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))


def test_python_can_roundtrip_1000_frames(can_bus, vcan_report):
    """(a) 1000 frames from one bus all arrive, in order, at a second one, with kernel timestamps."""
    n = 1000
    tx = can_bus()
    rx = can_bus()
    # Sized so the whole burst fits even if the reader falls behind (~1 KiB/frame).
    rxq.set_rcvbuf(rx.socket, 2 * 1024 * 1024)

    sent = _payload(n)
    t0 = time.time()
    for msg in sent:
        tx.send(msg)
    t_sent = time.time()
    got = _drain(rx, n)
    t1 = time.time()

    assert len(got) == n, f"received {len(got)} of {n} frames"
    assert [_key(m) for m in got] == [_key(m) for m in sent]
    stamps = [m.timestamp for m in got]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])), "kernel timestamps went backwards"
    assert stamps[-1] > stamps[0]
    # SO_TIMESTAMPNS stamps are wall-clock times of the kernel's receive path.
    assert t0 - 1.0 <= stamps[0] and stamps[-1] <= t1 + 1.0
    assert rxq.socket_drops(rx.socket) == 0
    vcan_report(
        f"{n} frames sent in {t_sent - t0:.2f} s, all received; "
        f"kernel timestamps span {stamps[-1] - stamps[0]:.3f} s"
    )


def test_candump_log_roundtrip(can_bus, require_tool, tmp_path):
    """(b) ``candump -L`` records frames sent by python-can; can.LogReader reads them back."""
    candump = require_tool("candump")
    tx = can_bus()
    log_path = tmp_path / "candump.log"  # .log suffix -> can.LogReader picks CanutilsLogReader

    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [candump, "-L", tx.channel], stdout=log, stderr=subprocess.PIPE, text=True
        )
    try:
        # candump gives no "ready" signal: send sync markers until one shows up
        # in its output (candump flushes stdout after every frame).
        marker = can.Message(arbitration_id=MARKER_ID, is_extended_id=False, data=b"sync")
        deadline = time.monotonic() + 30
        while log_path.stat().st_size == 0:
            assert proc.poll() is None, f"candump exited: {proc.stderr.read()}"
            assert time.monotonic() < deadline, "candump never recorded the sync marker"
            tx.send(marker)
            time.sleep(0.1)

        sent = _payload(200)
        for msg in sent:
            tx.send(msg)
        end = can.Message(arbitration_id=MARKER_ID, is_extended_id=False, data=b"end")
        tx.send(end)
        deadline = time.monotonic() + 30
        while f"{MARKER_ID:03X}#656E64" not in log_path.read_text():  # b"end" in hex
            assert time.monotonic() < deadline, "candump never recorded the end marker"
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)

    with can.LogReader(log_path) as reader:
        recorded = list(reader)
    payload = [m for m in recorded if m.arbitration_id != MARKER_ID or m.is_extended_id]
    assert [_key(m) for m in payload] == [_key(m) for m in sent]
    assert all(m.channel == tx.channel for m in payload)
    stamps = [m.timestamp for m in payload]
    assert all(b >= a for a, b in zip(stamps, stamps[1:]))


@pytest.mark.parametrize(
    ("frame", "arb", "ext", "data"),
    [
        ("123#DEADBEEF", 0x123, False, b"\xde\xad\xbe\xef"),
        ("1ABCDE01#0102030405060708", 0x1ABCDE01, True, bytes(range(1, 9))),
        ("456#", 0x456, False, b""),
    ],
    ids=["standard", "extended", "empty"],
)
def test_cansend_received_by_python_can(can_bus, require_tool, frame, arb, ext, data):
    """(c) a frame sent by can-utils' ``cansend`` is received by python-can."""
    cansend = require_tool("cansend")
    rx = can_bus()
    subprocess.run([cansend, rx.channel, frame], check=True, timeout=60)
    msg = rx.recv(timeout=10)
    assert msg is not None, f"no frame received after cansend {frame}"
    assert (msg.arbitration_id, msg.is_extended_id, bytes(msg.data)) == (arb, ext, data)
    assert not msg.is_remote_frame and not msg.is_error_frame


def test_burst_rcvbuf_and_rxq_ovfl(can_bus, vcan_channel, vcan_report):
    """(d) a 5000-frame burst sent before anyone reads: default vs raised SO_RCVBUF.

    Four readers see the same burst: python-can buses with the default and a
    raised receive buffer, and raw sockets (tests/vcan/rxq.py) with the same
    two sizes that also get the kernel's drop counter via SO_RXQ_OVFL.
    """
    n = 5000
    big = 8 * 1024 * 1024  # requested; ~1 KiB per queued frame -> room for >5000

    tx = can_bus()
    bus_default = can_bus()
    bus_raised = can_bus()
    eff_bus_raised = rxq.set_rcvbuf(bus_raised.socket, big)
    raw_default = rxq.open_can_raw(vcan_channel)
    raw_raised = rxq.open_can_raw(vcan_channel, rcvbuf=big)
    try:
        eff_default = raw_default.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        eff_raised = raw_raised.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

        # Payload: the frame's index in the first 4 data bytes.
        t0 = time.time()
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x200, is_extended_id=False, data=i.to_bytes(4, "big")))
        t_burst = time.time() - t0
        # Loopback delivery on vcan normally completes inside send() (netif_rx,
        # then the NET_RX softirq on the same CPU), but under load the kernel
        # may defer the softirq to ksoftirqd: give it a moment to finish.
        time.sleep(0.5)
        mi_default = rxq.socket_meminfo(raw_default)
        mi_raised = rxq.socket_meminfo(raw_raised)
        got_bus_default = _drain_now(bus_default)
        got_bus_raised = _drain_now(bus_raised)
        got_raw_default = _drain_raw_now(raw_default)
        got_raw_raised = _drain_raw_now(raw_raised)

        # SO_RXQ_OVFL reports sk_drops as it was when a frame was *queued*: the
        # frames that made it in were queued before the overflow, so they still
        # carry 0.  One more frame, queued now that there is room, carries the total.
        tx.send(can.Message(arbitration_id=MARKER_ID, is_extended_id=False, data=b"probe"))
        probe_default = rxq.recv_frame(raw_default)
        probe_raised = rxq.recv_frame(raw_raised)
        meminfo_drops_default = rxq.socket_drops(raw_default)
        bus_drops_default = rxq.socket_drops(bus_default.socket)  # SO_MEMINFO works on any socket
        bus_drops_raised = rxq.socket_drops(bus_raised.socket)
    finally:
        raw_default.close()
        raw_raised.close()

    per_frame = mi_raised["rmem_alloc"] / n  # skb truesize of one queued classic frame
    indices = lambda frames: [int.from_bytes(bytes(f.data[:4]), "big") for f in frames]  # noqa: E731

    # Raised buffer: nothing lost, in order.
    assert len(got_bus_raised) == n and indices(got_bus_raised) == list(range(n))
    assert len(got_raw_raised) == n and indices(got_raw_raised) == list(range(n))
    assert probe_raised.drops == 0 and bus_drops_raised == 0
    # Default buffer: the kernel keeps the head of the burst and drops the tail,
    # and every frame is accounted for either as received or as a counted drop.
    k = len(got_raw_default)
    assert indices(got_raw_default) == list(range(k))
    assert indices(got_bus_default) == list(range(len(got_bus_default)))
    assert all(f.drops == 0 for f in got_raw_default)
    assert probe_default.arbitration_id == MARKER_ID and probe_default.data == b"probe"
    assert k + probe_default.drops == n
    assert meminfo_drops_default == probe_default.drops
    assert len(got_bus_default) + bus_drops_default == n
    if eff_default < n * 256:  # no skb fits in 256 bytes: the default buffer must overflow
        assert probe_default.drops > 0

    vcan_report(
        f"burst of {n} sent in {t_burst:.2f} s; ~{per_frame:.0f} bytes of rcvbuf per queued frame"
    )
    vcan_report(
        f"default SO_RCVBUF={eff_default} (filled to {mi_default['rmem_alloc']}): python-can received {len(got_bus_default)} "
        f"(SO_MEMINFO drops {bus_drops_default}), raw received {k} "
        f"(SO_RXQ_OVFL drops {probe_default.drops}, SO_MEMINFO drops {meminfo_drops_default})"
    )
    vcan_report(
        f"raised SO_RCVBUF={eff_raised} (python-can bus {eff_bus_raised}): python-can received "
        f"{len(got_bus_raised)}, raw received {len(got_raw_raised)} "
        f"(SO_RXQ_OVFL drops {probe_raised.drops})"
    )
