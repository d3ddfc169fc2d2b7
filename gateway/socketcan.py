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

import ctypes
import ctypes.util
import errno
import logging
import os
import select
import socket
import struct
import time

import can
import numpy as np

from .offline.frames import FrameTable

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


# ---------------------------------------------------------------- batched receive: the kernel's can_frame structs
CAN_MTU, CANFD_MTU = 16, 72
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CANFD_BRS, CANFD_ESI = 0x01, 0x02
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")                                # struct timespec, as python-can reads it
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
_FD_LENGTHS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 12, 12, 12, 16, 16, 16, 16, 20, 20, 20, 20, 24, 24, 24, 24]
                       + [32] * 8 + [48] * 16 + [64] * 16, np.int64)   # payload length -> next valid CAN FD length
DRAIN_LIMIT = 1024      # frames per drain at most: a backlog (3 s at full load) is worked off in bounded batches


class ReceiveError(Exception):
    """A receive failed part-way through a drain: ``table`` holds the frames read before the error."""

    def __init__(self, error: OSError, table):
        super().__init__(str(error))
        self.error = error
        self.table = table


def frames_from_records(rec: np.ndarray, size: np.ndarray, stamp: np.ndarray | None, msg_flags: np.ndarray,
                        channel):
    """Received records as a FrameTable, attribute for attribute what python-can's ``capture_message`` makes of
    each (``dissect_can_frame``: payload length rounded up to a CAN FD length, ``len8_dlc`` kept for classic
    frames, FD flags only on FD frames; ``is_rx`` from MSG_DONTROUTE; the SO_TIMESTAMPNS stamp).

    ``rec``: (n, CANFD_MTU) bytes as the kernel wrote them (``struct can_frame`` or ``canfd_frame``), ``size``
    the bytes of each record (16 classic, 72 FD), ``stamp`` (n, 2) int64 seconds and nanoseconds, or None
    where the kernel gave none (then the read instant), ``msg_flags`` per record."""
    n = len(size)
    if n == 0:
        return _EMPTY
    no = np.zeros(n, bool)
    can_id = np.ascontiguousarray(rec[:, :4]).view("=u4")[:, 0].astype(np.int64)
    ln, fl, len8 = (rec[:, k].astype(np.int64) for k in (4, 5, 7))
    is_fd = size == CANFD_MTU
    if not is_fd.any():          # the usual drain: classic frames only, 8 data bytes wide
        is_fd = brs = esi = no
        data = rec[:, 8:16].copy()
        if (ln | len8).max() > 8:     # odd lengths (len > 8, or len8_dlc in use): the general rule
            ln = _FD_LENGTHS[np.minimum(ln, 64)]
            dlc = np.where((ln == 8) & (len8 > 8) & (len8 <= 15), len8, ln)
            dlen = np.minimum(ln, 8)
        else:                         # DLC 0-8, the data as it is
            dlc = dlen = ln
    else:                        # CAN FD frames among them (a bus opened with fd=True)
        data = rec[:, 8:CANFD_MTU].copy()
        ln = _FD_LENGTHS[np.minimum(ln, 64)]
        dlc = np.where(~is_fd & (ln == 8) & (len8 > 8) & (len8 <= 15), len8, ln)
        dlen = np.minimum(ln, np.where(is_fd, 64, np.maximum(size - 8, 0)))   # the bytes the record really holds
        fl = np.where(is_fd, fl, 0)
        brs, esi = (fl & CANFD_BRS) != 0, (fl & CANFD_ESI) != 0
    if dlen.min() < data.shape[1]:
        data[np.arange(data.shape[1])[None, :] >= dlen[:, None]] = 0   # zero padded beyond the payload
    if stamp is not None:
        ts = stamp[:, 0].astype(np.float64) + stamp[:, 1].astype(np.float64) * 1e-9   # python-can's own sum
    else:     # no kernel stamp (SO_TIMESTAMPNS off): the read instant, as a last resort
        ts = np.full(n, time.time())
    is_rx = (msg_flags & _MSG_DONTROUTE) == 0
    if can_id.max() < CAN_ERR_FLAG:   # no EFF/RTR/ERR flag on any frame
        ext = rtr = err = no
        arb_id = can_id & 0x7FF
    else:
        ext, rtr, err = (can_id & CAN_EFF_FLAG) != 0, (can_id & CAN_RTR_FLAG) != 0, (can_id & CAN_ERR_FLAG) != 0
        arb_id = np.where(ext, can_id & 0x1FFFFFFF, can_id & 0x7FF)
    return FrameTable(ts=ts, arb_id=arb_id, is_ext=ext, is_remote=rtr, is_error=err, is_fd=is_fd, brs=brs,
                      esi=esi, is_rx=is_rx, dlc=dlc, dlen=dlen, data=data, chan=np.zeros(n, np.int32),
                      channels=[channel])


_EMPTY = FrameTable.empty()     # a drain that found nothing (read-only: nobody writes into an input table)


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [("msg_name", ctypes.c_void_p), ("msg_namelen", ctypes.c_uint32), ("msg_iov", ctypes.c_void_p),
                ("msg_iovlen", ctypes.c_size_t), ("msg_control", ctypes.c_void_p),
                ("msg_controllen", ctypes.c_size_t), ("msg_flags", ctypes.c_int)]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


_CMSG_HDR = struct.Struct("@Lii")        # struct cmsghdr: cmsg_len, cmsg_level, cmsg_type
SCM_TIMESTAMPNS = SO_TIMESTAMPNS
_SOL_SOCKET, _MSG_DONTROUTE, _MSG_DONTWAIT = int(socket.SOL_SOCKET), int(socket.MSG_DONTROUTE), int(socket.MSG_DONTWAIT)


def _recvmmsg():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        f = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    f.argtypes = (ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p)
    f.restype = ctypes.c_int
    return f


class FrameReader:
    """Reads every frame queued on a kernel CAN socket in one go, with the SO_TIMESTAMPNS receive stamp of
    each, as one ``FrameTable`` (arrays: time stamps, ids, flags, DLC, data) - no ``can.Message`` per frame
    unless asked (``FrameTable.to_messages``). The socket's own blocking mode is left alone (python-can sends
    on it).

    On Linux one ``recvmmsg(2)`` call (through ctypes; Python has no binding) reads up to ``limit`` records
    into buffers allocated once, so a drain costs one system call and a few array operations whatever the
    frame count; elsewhere, or for a socket-like object without a file descriptor of its own (tests), Python's
    ``recvmsg`` once per frame fills the same buffers. Both feed the one conversion, ``frames_from_records``."""

    def __init__(self, sock, channel=None, limit: int = DRAIN_LIMIT, batched: bool = True):
        self.sock = sock
        self.channel = channel or None
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)   # python-can sets it too; the stand-in needs it
        self.limit = limit
        self.rec = np.zeros((limit, CANFD_MTU), np.uint8)
        self.size = np.zeros(limit, np.int64)
        self.stamp = np.zeros((limit, 2), np.int64)
        self.flags = np.zeros(limit, np.int64)
        self.has_stamp = np.zeros(limit, bool)
        self._mm = _recvmmsg() if batched and isinstance(sock, socket.socket) else None
        if self._mm is not None:
            self._setup_batch()

    def _setup_batch(self) -> None:
        n = self.limit
        self._ctl = np.zeros((n, _ANCILLARY), np.uint8)
        self._iov = (_Iovec * n)()
        self._hdr = (_Mmsghdr * n)()
        base, ctl = self.rec.ctypes.data, self._ctl.ctypes.data
        for i in range(n):
            self._iov[i].iov_base = base + i * CANFD_MTU
            self._iov[i].iov_len = CANFD_MTU
            h = self._hdr[i].msg_hdr
            h.msg_iov = ctypes.addressof(self._iov[i])
            h.msg_iovlen = 1
            h.msg_control = ctl + i * _ANCILLARY
        # the fields the kernel rewrites per call, as arrays over the header array (reset with one assignment)
        hdrs = np.ctypeslib.as_array(ctypes.cast(self._hdr, ctypes.POINTER(ctypes.c_uint8)),
                                     (n * ctypes.sizeof(_Mmsghdr),)).reshape(n, ctypes.sizeof(_Mmsghdr))
        off = _Mmsghdr.msg_hdr.offset

        def field(name, ctype, dtype, o=None):
            o = (off + getattr(_Msghdr, name).offset) if o is None else o
            return hdrs[:, o:o + ctypes.sizeof(ctype)].view(dtype)[:, 0]
        self._controllen = field("msg_controllen", ctypes.c_size_t, np.uintp)
        self._msgflags = field("msg_flags", ctypes.c_int, np.intc)
        self._msglen = field(None, ctypes.c_uint, np.uintc, _Mmsghdr.msg_len.offset)
        cm = _CMSG_HDR.size
        self._cm_level = self._ctl[:, 8:12].view(np.intc)[:, 0]
        self._cm_type = self._ctl[:, 12:16].view(np.intc)[:, 0]
        self._cm_ts = self._ctl[:, cm:cm + 16].view(np.int64)
        self._controllen[:] = _ANCILLARY
        self._hdr_ptr = ctypes.addressof(self._hdr)

    def fileno(self) -> int:
        return self.sock.fileno()

    def drain(self, limit: int | None = None):
        """(FrameTable of the frames read, whether the queue was emptied). Raises ReceiveError carrying the
        frames read before a failed receive (ENETDOWN: link down; ENODEV: interface gone, ...)."""
        limit = min(limit or self.limit, self.limit)
        if self._mm is not None:
            return self._drain_batch(limit)
        recv = self.sock.recvmsg
        k = 0
        try:
            while k < limit:
                cf, anc, fl, _ = recv(CANFD_MTU, _ANCILLARY, socket.MSG_DONTWAIT)
                if not cf:          # the stand-in's peer closed: as an interface gone, nothing more will come
                    raise OSError(errno.ENODEV, "the peer of the frame socket closed")
                self.rec[k, :len(cf)] = np.frombuffer(cf, np.uint8)
                self.size[k] = len(cf)
                self.flags[k] = fl
                stamped = bool(anc) and anc[0][0] == socket.SOL_SOCKET and anc[0][1] == SCM_TIMESTAMPNS
                if stamped:
                    self.stamp[k] = _TIMESPEC.unpack_from(anc[0][2])
                self.has_stamp[k] = stamped
                k += 1
        except BlockingIOError:
            return self._table(k), True
        except OSError as exc:
            raise ReceiveError(exc, self._table(k)) from exc
        return self._table(k), False

    def _drain_batch(self, limit: int):
        k = self._mm(self.sock.fileno(), self._hdr_ptr, limit, _MSG_DONTWAIT, None)
        if k < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                return _EMPTY, True
            raise ReceiveError(OSError(err, os.strerror(err)), _EMPTY)
        size = self._msglen[:k].astype(np.int64)
        closed = np.flatnonzero(size == 0)       # a zero-length record: the stand-in's peer closed
        n = int(closed[0]) if len(closed) else k
        self.size[:n] = size[:n]
        self.flags[:n] = self._msgflags[:n]
        self.has_stamp[:n] = ((self._controllen[:n] >= _ANCILLARY) & (self._cm_level[:n] == _SOL_SOCKET)
                              & (self._cm_type[:n] == SCM_TIMESTAMPNS))
        self.stamp[:n] = self._cm_ts[:n]
        self._controllen[:k] = _ANCILLARY        # the kernel wrote the lengths it used: room again for the next
        table = self._table(n)
        if len(closed):
            raise ReceiveError(OSError(errno.ENODEV, "the peer of the frame socket closed"), table)
        return table, k < limit

    def _table(self, k: int):
        if k == 0:
            return _EMPTY
        stamp = self.stamp[:k] if self.has_stamp[:k].all() else None
        if stamp is None and self.has_stamp[:k].any():      # some stamped, some not: the stamped ones keep theirs
            t = frames_from_records(self.rec[:k], self.size[:k], None, self.flags[:k], self.channel)
            good = self.has_stamp[:k]
            t.ts[good] = self.stamp[:k][good, 0] + self.stamp[:k][good, 1] * 1e-9
            return t
        return frames_from_records(self.rec[:k], self.size[:k], stamp, self.flags[:k], self.channel)


class FrameWriter:
    """Writes output frames to a kernel CAN socket as ``struct can_frame`` records straight from the engine's
    arrays (``OutputFrames``: ids, payloads, lengths): one ``send`` with MSG_DONTWAIT per frame (CAN_RAW takes
    one frame per call), no ``can.Message`` and no python-can ``send`` per frame. A refused frame (transmit
    queue full, link down) is reported back, never waited for."""

    def __init__(self, sock: socket.socket):
        self.sock = sock

    @staticmethod
    def records(out) -> np.ndarray:
        """(n, CAN_MTU) classic frames: can_id (standard ids, no flags), len, data zero padded beyond it."""
        n = len(out)
        rec = np.zeros((n, CAN_MTU), np.uint8)
        rec[:, :4] = np.ascontiguousarray(out.arb_id, "=u4").view(np.uint8).reshape(n, 4)
        rec[:, 4] = out.length
        rec[:, 8:] = out.data[:, :8]
        rec[:, 8:][np.arange(8)[None, :] >= np.asarray(out.length)[:, None]] = 0
        return rec

    def write(self, out) -> tuple[np.ndarray, list[OSError]]:
        """(mask of the frames the socket took, the errors of those it refused, in order)."""
        n = len(out)
        taken = np.ones(n, bool)
        errors: list[OSError] = []
        if not n:
            return taken, errors
        buf = memoryview(self.records(out).tobytes())
        send = self.sock.send
        for k in range(n):
            try:
                send(buf[CAN_MTU * k:CAN_MTU * (k + 1)], _MSG_DONTWAIT)
            except OSError as exc:
                taken[k] = False
                errors.append(exc)
        return taken, errors


def frame_writer(bus) -> FrameWriter | None:
    """A FrameWriter on the kernel socket behind ``bus`` (a SocketcanBus bound to one channel, or the
    SeqpacketBus stand-in), None where python-can's ``send`` must do it."""
    sock = getattr(bus, "socket", None)
    if isinstance(bus, SeqpacketBus):
        return FrameWriter(bus.socket)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1):
        return None
    if not getattr(bus, "channel", ""):
        return None                             # bound to every interface: no destination of its own
    return FrameWriter(sock)


def frame_reader(bus) -> FrameReader | None:
    """A FrameReader on the kernel socket behind ``bus`` when its frames can be read raw exactly as python-can
    would give them: a SocketcanBus bound to one channel with its acceptance filter in the kernel (else
    python-can filters in ``recv`` and only ``recv`` may read), or the SeqpacketBus stand-in. None otherwise."""
    sock = getattr(bus, "socket", None)
    if isinstance(bus, SeqpacketBus):
        return FrameReader(bus.socket, bus.channel)
    if not isinstance(sock, socket.socket) or sock.family != getattr(socket, "AF_CAN", -1):
        return None
    if not getattr(bus, "channel", ""):
        return None                             # bound to every interface: the channel comes per frame
    if getattr(bus, "filters", None) and not getattr(bus, "_is_filtered", False):
        return None                             # the kernel refused the filter: python-can filters in recv
    return FrameReader(sock, bus.channel)


class SeqpacketBus(can.BusABC):
    """A stand-in for a SocketCAN socket on a kernel without AF_CAN (benchmarks, tests): one end of an AF_UNIX
    SOCK_SEQPACKET pair on which every record is a kernel ``struct can_frame`` (16 bytes), received with
    SO_TIMESTAMPNS stamps - so the daemon's batched reader takes the very path it takes on SocketCAN.
    ``send`` writes the frame's struct back to the peer, never blocking (a full queue is a CanOperationError,
    as SocketCAN's ENOBUFS). The peer closing is the interface gone (ENODEV). No acceptance filter (the
    peer is trusted to send only inputs). ``pair()`` makes one with its peer socket (the ECU side)."""

    def __init__(self, sock: socket.socket, channel: str = "pair", **kwargs):
        if sock.family != socket.AF_UNIX or sock.type != socket.SOCK_SEQPACKET:
            raise ValueError("SeqpacketBus needs an AF_UNIX SOCK_SEQPACKET socket")
        if kwargs.get("can_filters"):
            raise ValueError("SeqpacketBus has no kernel acceptance filter: its peer must send only inputs")
        self.socket = sock
        self.channel = channel
        self.channel_info = f"can_frame structs on AF_UNIX SOCK_SEQPACKET ({channel})"
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        super().__init__(channel=channel, **kwargs)

    @classmethod
    def pair(cls, channel: str = "pair", **kwargs) -> tuple["SeqpacketBus", socket.socket]:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        return cls(a, channel, **kwargs), b

    def fileno(self) -> int:
        return self.socket.fileno()

    def _recv_internal(self, timeout):
        from can.interfaces.socketcan.socketcan import capture_message
        if not select.select([self.socket], [], [], timeout)[0]:
            return None, False
        msg = capture_message(self.socket)
        if msg is not None and not msg.channel:
            msg.channel = self.channel
        return msg, False

    def send(self, msg: can.Message, timeout=None) -> None:
        from can.interfaces.socketcan.socketcan import build_can_frame
        try:
            self.socket.send(build_can_frame(msg), socket.MSG_DONTWAIT)
        except OSError as exc:
            raise can.CanOperationError(f"Failed to transmit: {exc.strerror}", exc.errno) from exc

    def shutdown(self) -> None:
        self.socket.close()
        super().shutdown()


def can_frame_struct(arbitration_id: int, data: bytes = b"", *, extended: bool = False, remote: bool = False,
                     error: bool = False, dlc: int | None = None) -> bytes:
    """A classic ``struct can_frame`` as the kernel delivers it (for the stand-in's peer: ECUs, tests)."""
    can_id = arbitration_id | (CAN_EFF_FLAG if extended else 0) | (CAN_RTR_FLAG if remote else 0) \
        | (CAN_ERR_FLAG if error else 0)
    n = len(data) if dlc is None else dlc
    return struct.pack("=IBB1xB8s", can_id, min(n, 8), 0, n if n > 8 else 0, bytes(data))
