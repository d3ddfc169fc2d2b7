"""Receive errors through python-can's asyncio reader (the loop's exception handler, the known trap):
a link going down (ENETDOWN) must not stop the daemon - the socket delivers again when the link is up -
while an interface that is gone (ENODEV) makes it exit with the bus-failure code for systemd to restart.
The bus is a real file descriptor (a socketpair) so the Notifier takes the same add_reader path as
SocketCAN; the vcan group checks the real interface."""
import asyncio
import errno
import socket

import can
import pytest

from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.daemon import EXIT_BUS_FAILURE, serve


class SocketPairBus(can.BusABC):
    """Each byte written to the other end is one event: b"f" a frame, b"d" ENETDOWN, b"g" ENODEV."""

    def __init__(self):
        self._a, self.peer = socket.socketpair()
        self._a.setblocking(False)
        self.sent = []
        super().__init__(channel="pair")

    def fileno(self):
        return self._a.fileno()

    def _recv_internal(self, timeout):
        try:
            b = self._a.recv(1)
        except BlockingIOError:
            return None, False
        if b == b"d":
            raise can.CanOperationError("Error receiving: Network is down", error_code=errno.ENETDOWN)
        if b == b"g":
            raise can.CanOperationError("Error receiving: No such device", error_code=errno.ENODEV)
        return can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False), False

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def shutdown(self):
        self._a.close()
        self.peer.close()
        super().shutdown()


@pytest.mark.parametrize("event,exits", [(b"d", False), (b"g", True)])
async def test_link_down_is_survived_and_a_gone_interface_exits(event, exits):
    bus = SocketPairBus()
    core = GatewayCore(GatewayConfig(wheels={"FL": WheelSpec("FL")}))
    stop = asyncio.Event()
    task = asyncio.create_task(serve(core, bus, stop))
    try:
        await asyncio.sleep(0.2)
        bus.peer.send(b"f")
        await asyncio.sleep(0.1)
        bus.peer.send(event)
        await asyncio.sleep(0.3)
        if exits:
            assert task.done() and task.result() == EXIT_BUS_FAILURE
            return
        assert not task.done(), "the daemon stopped on a link-down receive error"
        n = core.counters()["received"]
        bus.peer.send(b"ff")                       # the link is back: frames flow again
        await asyncio.sleep(0.2)
        assert core.counters()["received"] == n + 2
        stop.set()
        assert await asyncio.wait_for(task, 5) == 0
    finally:
        if not task.done():
            stop.set()
            await asyncio.wait_for(task, 5)
        bus.shutdown()


def test_refused_sends_are_counted_and_logged_with_their_cause(caplog):
    from gateway.daemon import Sender

    class Refusing(can.BusABC):
        def __init__(self):
            self.errors = []
            super().__init__(channel="x")

        def send(self, msg, timeout=None):
            if self.errors:
                raise self.errors.pop(0)

        def _recv_internal(self, timeout):
            return None, False

    bus = Refusing()
    send = Sender(bus)
    msg = can.Message(arbitration_id=0x94, data=bytes(8), is_extended_id=False)
    bus.errors = [can.CanOperationError("Failed to transmit: Network is down", error_code=errno.ENETDOWN)] * 2
    caplog.set_level("WARNING", logger="gateway.daemon")
    send([msg, msg, msg])                   # two refused (one streak: logged once), one sent
    bus.errors = [can.CanOperationError("Failed to transmit: No buffer space", error_code=errno.ENOBUFS)]
    send([msg])                             # a new streak: logged again, with its own cause
    assert (send.sent, send.dropped) == (1, 3)
    lines = [r.getMessage() for r in caplog.records if "transmit refused" in r.getMessage()]
    assert len(lines) == 2 and "(link down)" in lines[0] and "(transmit queue full)" in lines[1]
    bus.shutdown()


def test_the_raw_writer_counts_what_the_socket_refused_and_records_only_what_went_out(caplog):
    """On a kernel socket the engine's output arrays go out as can_frame records; a full transmit queue
    refuses some: those are counted and logged once per streak, and only the frames that went out are recorded."""
    import socket

    import numpy as np

    from gateway.daemon import Sender
    from gateway.engine.api import OutputFrames
    from gateway.socketcan import SeqpacketBus

    bus, peer = SeqpacketBus.pair("can0")
    bus.socket.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)     # a tiny queue the peer never reads
    recorded = []
    send = Sender(bus, recorder=recorded.append)
    assert send.writer is not None
    n = 500
    data = (np.arange(n * 8) % 251).astype(np.uint8).reshape(n, 8)
    out = OutputFrames(np.arange(n) * 0.01, np.full(n, 0x94), data, np.full(n, 6))
    caplog.set_level("WARNING", logger="gateway.daemon")
    send(out)
    assert send.sent > 0 and send.dropped > 0 and send.sent + send.dropped == n
    got = []
    peer.setblocking(False)
    try:
        while True:
            got.append(peer.recv(72))
    except BlockingIOError:
        pass
    assert len(got) == send.sent == len(recorded)
    for rec, m in zip(got, recorded):           # the record is what the socket took, byte for byte
        assert rec[:4] == (0x94).to_bytes(4, "little") and rec[4] == 6 and rec[8:14] == bytes(m.data)
        assert rec[14:] == bytes(2) and not m.is_rx
    lines = [r.getMessage() for r in caplog.records if "transmit refused" in r.getMessage()]
    assert len(lines) == 1 and "(transmit queue full)" in lines[0]      # one streak at the end: logged once
    bus.shutdown()
    peer.close()
