"""Read CAN frames from a raw SocketCAN socket *with* the kernel's drop counter.

Stdlib only (no python-can), so it can be moved into the gateway package as is.

Why this exists
---------------
python-can's ``SocketcanBus`` does not report frames that the kernel dropped
because the socket's receive buffer was full.  Linux can tell us: with the
socket option ``SO_RXQ_OVFL`` set, every ``recvmsg()`` carries (as ancillary
data, ``SOL_SOCKET``/``SO_RXQ_OVFL``) a ``uint32`` copy of the socket's
cumulative drop counter ``sk_drops``.  python-can's ``capture_message`` sizes
its ancillary buffer for the timestamp only, so enabling ``SO_RXQ_OVFL`` on
``bus.socket`` does not help there (the counter is truncated away,
MSG_CTRUNC); one has to do the ``recvmsg`` oneself -- :func:`recv_frame`.

Kernel semantics worth knowing (verified on Debian's 6.1 kernel, vcan):

* The counter is cumulative since the socket was created and wraps at 2**32.
  Use :class:`DropTracker` to turn it into "new drops since last frame".
* The value attached to a frame is ``sk_drops`` *at the moment that frame was
  queued*.  When a burst overflows the buffer, the frames that did get queued
  were queued *before* the drops, so they all carry the old value; the drops
  only show up on the first frame queued after the reader has made room.
* The kernel attaches the cmsg only when the counter is non-zero, so a
  missing cmsg means "0 so far" (:func:`parse_ancillary` returns 0).
* :func:`socket_drops` reads the same counter on demand via ``SO_MEMINFO``
  (no frame needed) -- good for a periodic health metric.

The socket-option numbers below are the asm-generic values used on x86,
arm and arm64 (alpha, mips, parisc and sparc differ); Python's ``socket``
module does not export them.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

__all__ = [
    "SO_RCVBUFFORCE",
    "SO_TIMESTAMPNS",
    "SO_RXQ_OVFL",
    "SO_MEMINFO",
    "ANCILLARY_BUFSIZE",
    "RxFrame",
    "DropTracker",
    "open_can_raw",
    "enable_rxq_ovfl",
    "set_rcvbuf",
    "recv_frame",
    "parse_ancillary",
    "parse_frame",
    "socket_drops",
    "socket_meminfo",
]

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)

# SO_MEMINFO returns SK_MEMINFO_VARS uint32s; these indices are kernel ABI.
_SK_MEMINFO_RMEM_ALLOC = 0
_SK_MEMINFO_RCVBUF = 1
_SK_MEMINFO_DROPS = 8

CAN_MTU = 16  # sizeof(struct can_frame)
CANFD_MTU = 72  # sizeof(struct canfd_frame)
_CAN_EFF_FLAG = 0x80000000
_CAN_RTR_FLAG = 0x40000000
_CAN_ERR_FLAG = 0x20000000
_CAN_EFF_MASK = 0x1FFFFFFF
_CAN_SFF_MASK = 0x000007FF

_HEADER = struct.Struct("=IBB2x")  # can_id, len, flags (FD) / pad, res0, res1|len8_dlc
_TIMESPEC = struct.Struct("@ll")  # struct timespec (SO_TIMESTAMPNS)
_U32 = struct.Struct("=I")

#: Ancillary buffer large enough for the timestamp and the drop counter.
ANCILLARY_BUFSIZE = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size)


@dataclass(frozen=True, slots=True)
class RxFrame:
    """One received CAN frame plus what the kernel said about it."""

    arbitration_id: int  # without the EFF/RTR/ERR flag bits
    data: bytes
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    is_fd: bool
    fd_flags: int  # CANFD_BRS=1, CANFD_ESI=2 (0 for classic frames)
    timestamp: float | None  # kernel receive time (SO_TIMESTAMPNS), seconds since epoch
    drops: int  # cumulative kernel drop counter (uint32) when this frame was queued

    def to_message(self, channel: str | None = None):
        """Convert to a ``can.Message`` (imports python-can lazily)."""
        import can

        return can.Message(
            timestamp=self.timestamp or 0.0,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            is_fd=self.is_fd,
            bitrate_switch=bool(self.fd_flags & 0x01),
            error_state_indicator=bool(self.fd_flags & 0x02),
            data=self.data,
            channel=channel,
        )


class DropTracker:
    """Turn the cumulative, wrapping uint32 drop counter into increments.

    >>> t = DropTracker()
    >>> t.update(0), t.update(3), t.update(3), t.update(10)
    (0, 3, 0, 7)
    >>> t.total
    10
    """

    def __init__(self, initial: int = 0) -> None:
        self._last = initial & 0xFFFFFFFF
        self.total = 0

    def update(self, counter: int) -> int:
        """Feed the counter from a frame (or :func:`socket_drops`); return new drops."""
        new = (counter - self._last) & 0xFFFFFFFF
        self._last = counter & 0xFFFFFFFF
        self.total += new
        return new


def enable_rxq_ovfl(sock: socket.socket, *, timestamps: bool = True) -> None:
    """Ask the kernel to attach the drop counter (and, by default, a ns timestamp)."""
    sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    if timestamps:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)


def set_rcvbuf(sock: socket.socket, nbytes: int, *, force: bool = True) -> int:
    """Set the receive buffer; return the effective size the kernel reports.

    SO_RCVBUF is capped by net.core.rmem_max; SO_RCVBUFFORCE ignores the cap
    but needs CAP_NET_ADMIN (root), so try it first and fall back.  The kernel
    doubles the requested value (bookkeeping overhead), and each queued
    classic CAN frame costs a full skb (~700-900 bytes of "truesize"), not 16
    bytes -- size the buffer as frames * ~1 KiB.
    """
    if force:
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
            return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        except PermissionError:
            pass
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def open_can_raw(
    channel: str,
    *,
    rcvbuf: int | None = None,
    fd: bool = False,
    timestamps: bool = True,
    rxq_ovfl: bool = True,
) -> socket.socket:
    """Open and bind a CAN_RAW socket on ``channel`` ready for :func:`recv_frame`."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        if fd:
            sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
        if rxq_ovfl:
            enable_rxq_ovfl(sock, timestamps=timestamps)
        elif timestamps:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        if rcvbuf is not None:
            set_rcvbuf(sock, rcvbuf)
        sock.bind((channel,))
    except BaseException:
        sock.close()
        raise
    return sock


def parse_ancillary(ancdata: list[tuple[int, int, bytes]]) -> tuple[float | None, int]:
    """Return ``(timestamp, drops)`` from ``recvmsg`` ancillary data.

    ``timestamp`` is None if SO_TIMESTAMPNS was not enabled; ``drops`` is 0
    when no SO_RXQ_OVFL cmsg is present (the kernel omits it while the
    counter is 0).
    """
    timestamp = None
    drops = 0
    for level, kind, data in ancdata:
        if level != socket.SOL_SOCKET:
            continue
        if kind == SO_RXQ_OVFL and len(data) >= _U32.size:
            (drops,) = _U32.unpack_from(data)
        elif kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            timestamp = sec + nsec * 1e-9
    return timestamp, drops


def parse_frame(raw: bytes, timestamp: float | None = None, drops: int = 0) -> RxFrame:
    """Decode a ``struct can_frame`` / ``struct canfd_frame`` as read from CAN_RAW."""
    can_id, length, flags = _HEADER.unpack_from(raw)
    is_fd = len(raw) == CANFD_MTU
    is_ext = bool(can_id & _CAN_EFF_FLAG)
    return RxFrame(
        arbitration_id=can_id & (_CAN_EFF_MASK if is_ext else _CAN_SFF_MASK),
        data=bytes(raw[8 : 8 + length]),
        is_extended_id=is_ext,
        is_remote_frame=bool(can_id & _CAN_RTR_FLAG),
        is_error_frame=bool(can_id & _CAN_ERR_FLAG),
        is_fd=is_fd,
        fd_flags=flags if is_fd else 0,
        timestamp=timestamp,
        drops=drops,
    )


def recv_frame(sock: socket.socket, flags: int = 0) -> RxFrame:
    """``recvmsg`` one frame from a CAN_RAW socket, with timestamp and drop counter.

    Blocks like ``sock.recv`` (honours the socket's timeout / non-blocking
    mode; pass ``flags=socket.MSG_DONTWAIT`` to poll).  Works on a socket
    from :func:`open_can_raw` or on ``bus.socket`` of a python-can
    SocketcanBus after :func:`enable_rxq_ovfl` (then don't mix with
    ``bus.recv`` on the same socket).
    """
    raw, ancdata, _msg_flags, _addr = sock.recvmsg(CANFD_MTU, ANCILLARY_BUFSIZE, flags)
    timestamp, drops = parse_ancillary(ancdata)
    return parse_frame(raw, timestamp, drops)


def socket_meminfo(sock: socket.socket) -> dict[str, int]:
    """Receive-side memory info via SO_MEMINFO: rmem_alloc, rcvbuf, drops (bytes / count)."""
    buf = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 64)
    vals = struct.unpack_from(f"={len(buf) // 4}I", buf)
    return {
        "rmem_alloc": vals[_SK_MEMINFO_RMEM_ALLOC],
        "rcvbuf": vals[_SK_MEMINFO_RCVBUF],
        "drops": vals[_SK_MEMINFO_DROPS],
    }


def socket_drops(sock: socket.socket) -> int:
    """The socket's cumulative drop counter right now (same value SO_RXQ_OVFL reports)."""
    return socket_meminfo(sock)["drops"]
