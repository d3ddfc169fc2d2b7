"""Host-side unit tests of tests/vcan/rxq.py's parsing (no CAN socket needed).

Not marked ``vcan``: these run in the normal test run; the real kernel
behaviour is exercised by test_vcan_smoke.py under tools/vcan-harness.
"""

from __future__ import annotations

import socket
import struct

import rxq


def _classic(can_id: int, data: bytes) -> bytes:
    return struct.pack("=IBBBB8s", can_id, len(data), 0, 0, 0, data)


def test_parse_classic_standard_and_extended():
    f = rxq.parse_frame(_classic(0x123, b"\x01\x02"), timestamp=1.5, drops=7)
    assert (f.arbitration_id, f.is_extended_id, f.data, f.is_fd) == (0x123, False, b"\x01\x02", False)
    assert (f.timestamp, f.drops) == (1.5, 7)

    f = rxq.parse_frame(_classic(0x80000000 | 0x1ABCDE01, bytes(8)))
    assert (f.arbitration_id, f.is_extended_id, len(f.data)) == (0x1ABCDE01, True, 8)

    f = rxq.parse_frame(_classic(0x40000000 | 0x7FF, b""))
    assert f.is_remote_frame and not f.is_error_frame and f.arbitration_id == 0x7FF


def test_parse_fd_frame():
    raw = struct.pack("=IBBBB64s", 0x321, 12, 0x01, 0, 0, bytes(range(12)))
    f = rxq.parse_frame(raw)
    assert f.is_fd and f.fd_flags == 0x01 and f.data == bytes(range(12))


def test_parse_ancillary():
    ts = struct.pack("@ll", 1700000000, 250_000_000)
    anc = [
        (socket.SOL_SOCKET, rxq.SO_TIMESTAMPNS, ts),
        (socket.SOL_SOCKET, rxq.SO_RXQ_OVFL, struct.pack("=I", 4242)),
    ]
    assert rxq.parse_ancillary(anc) == (1700000000.25, 4242)
    # The kernel omits the SO_RXQ_OVFL cmsg while the counter is zero.
    assert rxq.parse_ancillary(anc[:1]) == (1700000000.25, 0)
    assert rxq.parse_ancillary([]) == (None, 0)


def test_drop_tracker_wraps_at_2_32():
    t = rxq.DropTracker(initial=0xFFFFFFFE)
    assert t.update(0xFFFFFFFF) == 1
    assert t.update(2) == 3  # wrapped
    assert t.update(2) == 0
    assert t.total == 4


def test_ancillary_buffer_fits_both_cmsgs():
    assert rxq.ANCILLARY_BUFSIZE >= socket.CMSG_SPACE(16) + socket.CMSG_SPACE(4)
