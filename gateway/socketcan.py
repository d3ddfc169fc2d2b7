"""SocketCAN specifics the daemon needs beyond python-can: receive-buffer sizing and the kernel's
drop counter.

python-can's ``SocketcanBus`` already gives kernel receive timestamps
(SO_TIMESTAMPNS) and installs the acceptance filter (CAN_RAW_FILTER) and the
error-frame mask. What it does not do: size the receive buffer for the worst
burst, or tell how many frames the kernel dropped because that buffer was
full. ``SO_MEMINFO`` reads the socket's cumulative drop counter (the value
``SO_RXQ_OVFL`` would attach to frames) on demand, without touching the
receive path. Measured on Debian's 6.1 kernel with vcan: each queued classic
frame costs a full skb, about 1 KiB of receive buffer, so the default buffer
(212992 bytes, doubled by the kernel) holds only a few hundred frames.
"""
from __future__ import annotations

import logging
import socket
import struct

log = logging.getLogger("gateway.socketcan")

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)
_SK_MEMINFO_RCVBUF, _SK_MEMINFO_DROPS = 1, 8   # kernel ABI indices of SK_MEMINFO_VARS

#: frames the receive buffer must hold: 3 s of full four-wheel load (2,900 frames/s), so that a
#: stall of the loop (swap, a slow disk under --record, a debugger) loses nothing
BURST_FRAMES = 8192
BYTES_PER_QUEUED_FRAME = 1024


def set_rcvbuf(sock: socket.socket, nbytes: int) -> int:
    """Ask for ``nbytes`` of receive buffer (SO_RCVBUFFORCE when privileged, else SO_RCVBUF, which
    net.core.rmem_max caps); return what the kernel granted."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def socket_meminfo(sock: socket.socket) -> dict[str, int]:
    buf = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 64)
    vals = struct.unpack_from(f"={len(buf) // 4}I", buf)
    return {"rcvbuf": vals[_SK_MEMINFO_RCVBUF], "drops": vals[_SK_MEMINFO_DROPS]}


class KernelDrops:
    """Increments of a socket's cumulative (uint32, wrapping) drop counter."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.total = 0
        self._last = self._read()

    def _read(self) -> int:
        try:
            return socket_meminfo(self.sock)["drops"]
        except OSError:
            return 0

    def poll(self) -> int:
        now = self._read()
        new = (now - self._last) & 0xFFFFFFFF
        self._last = now
        self.total += new
        return new


def prepare(bus, rcvbuf: int | None = None) -> KernelDrops | None:
    """Size the receive buffer of a python-can SocketcanBus (``rcvbuf`` bytes, default for
    BURST_FRAMES) and start counting kernel drops. None for buses without a kernel socket."""
    sock = getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1):
        return None
    want = rcvbuf or BURST_FRAMES * BYTES_PER_QUEUED_FRAME
    try:
        got = set_rcvbuf(sock, want)
    except OSError as exc:
        log.warning("cannot size the receive buffer: %s", exc)
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if got < want:
        log.warning("receive buffer is %d bytes (about %d frames), wanted %d: raise net.core.rmem_max "
                    "or give the service CAP_NET_ADMIN", got, got // BYTES_PER_QUEUED_FRAME, want)
    else:
        log.info("receive buffer %d bytes (about %d frames)", got, got // BYTES_PER_QUEUED_FRAME)
    return KernelDrops(sock)


IFF_UP = 0x1


class InterfaceWatch:
    """Watches the kernel interface a SocketCAN bus is bound to.

    ``poll()`` returns "up", "down" or "gone". Down (``ip link set can0 down``): the socket stays
    bound and frames flow again once the link is up, so the daemon keeps running and resumes by
    itself; sends fail meanwhile and are counted. Gone (the interface was removed, or re-created with
    a new index, e.g. a USB adapter re-plugged): the socket is bound to a device that no longer
    exists and will never receive again, so the daemon exits non-zero and systemd restarts it.
    """

    def __init__(self, name: str, root: str = "/sys/class/net"):
        self.name = name
        self.root = root
        self.ifindex = self._read("ifindex")

    def _read(self, what: str) -> str | None:
        try:
            with open(f"{self.root}/{self.name}/{what}") as fh:
                return fh.read().strip()
        except OSError:
            return None

    def poll(self) -> str:
        idx = self._read("ifindex")
        if idx is None or idx != self.ifindex:
            return "gone"
        flags = self._read("flags")
        try:
            return "up" if flags is not None and int(flags, 16) & IFF_UP else "down"
        except ValueError:
            return "up"


def watch(bus) -> InterfaceWatch | None:
    sock = getattr(bus, "socket", None)
    channel = getattr(bus, "channel", None)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1) or not channel:
        return None
    w = InterfaceWatch(str(channel))
    return w if w.ifindex is not None else None
