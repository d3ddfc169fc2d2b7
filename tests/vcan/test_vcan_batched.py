"""The daemon's batched reader on a real AF_CAN socket: what ``FrameReader.drain`` reads from a SocketcanBus
is, frame for frame, what python-can's own ``recv`` gives on a second socket on the same vcan (the kernel
stamps a frame once, so even the time stamps are equal)."""
from __future__ import annotations

import struct

import can
import pytest

from gateway.daemon import Receiver
from gateway.offline.frames import message_key
from gateway.socketcan import frame_reader, set_rcvbuf

pytestmark = pytest.mark.vcan


def test_batched_reader_equals_python_can_recv(can_bus):
    filters = [{"can_id": 0x080, "can_mask": 0x7F0, "extended": False}]
    raw_bus = can_bus(can_filters=filters)
    ref_bus = can_bus(can_filters=filters)
    tx = can_bus()
    for b in (raw_bus, ref_bus):     # the default buffer holds ~280 frames: room for all of them
        set_rcvbuf(b.socket, 4 << 20)
    reader = frame_reader(raw_bus)
    assert reader is not None and Receiver(raw_bus).path.startswith("kernel socket")
    sent = []
    for i in range(200):
        m = can.Message(arbitration_id=0x080 + i % 16, data=bytes([i % 256] * (i % 9)), is_extended_id=False)
        sent.append(m)
        tx.send(m)
    tx.send(can.Message(arbitration_id=0x555, data=b"x"))                    # outside the filter: dropped
    tx.send(can.Message(arbitration_id=0x081, is_remote_frame=True, dlc=8, is_extended_id=False))   # remote: delivered
    # an error frame (CAN_ERR_FLAG), as a controller reports one: delivered by python-can's error mask
    tx.socket.send(struct.pack("=IB3x8s", 0x20000000 | 0x004, 8, bytes(8)))
    want = []
    while (m := ref_bus.recv(timeout=2.0)) is not None:
        want.append(m)
        if len(want) == 202:
            break
    got = []   # the kernel queues each frame on both sockets at once: the raw one holds all by now
    while True:
        table, empty = reader.drain(limit=64)      # several drains: a bounded batch each
        got += table.to_messages()
        if empty:
            break
    assert len(want) == 202
    assert [message_key(m) for m in got] == [message_key(m) for m in want]
    assert any(m.is_remote_frame for m in got)
