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

from .engine import decode as D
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
CAN_MTU, CANFD_MTU = D.CAN_MTU, D.CANFD_MTU
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")                                # struct timespec, as python-can reads it
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size)
DRAIN_LIMIT = 1024      # frames per drain at most: a backlog (3 s at full load) is worked off in bounded batches


class ReceiveError(Exception):
    """A receive failed part-way through a drain: ``table`` holds the frames read before the error."""

    def __init__(self, error: OSError, table):
        super().__init__(str(error))
        self.error = error
        self.table = table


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
_STAMP_LEN = socket.CMSG_LEN(_TIMESPEC.size)     # ancillary data that holds a whole timespec


def _libc_call(name: str):
    """libc's ``recvmmsg`` or ``sendmmsg`` (int fd, struct mmsghdr *, unsigned n, int flags[, timeout]), or None."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        f = getattr(libc, name)
    except (OSError, AttributeError):
        return None
    f.argtypes = (ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int) + (
        (ctypes.c_void_p,) if name == "recvmmsg" else ())
    f.restype = ctypes.c_int
    return f


class FrameReader:
    """Reads every frame queued on a kernel CAN socket in one go, with the SO_TIMESTAMPNS receive stamp of
    each, as one ``FrameTable`` (arrays: time stamps, ids, flags, DLC, data) - no ``can.Message`` per frame
    unless asked (``FrameTable.to_messages``). The socket's own blocking mode is left alone (python-can sends
    on it).

    On Linux one ``recvmmsg(2)`` call (through ctypes; Python has no binding) reads up to ``limit`` records
    and their ancillary data into buffers allocated once; elsewhere, or for a socket-like object without a
    file descriptor of its own (tests), Python's ``recvmsg`` once per frame fills the same buffers. Either
    way one compiled kernel (``engine.decode.dissect_records``) makes the table's columns, exactly as
    python-can's ``capture_message`` makes each message."""

    def __init__(self, sock, channel=None, limit: int = DRAIN_LIMIT, batched: bool = True):
        self.sock = sock
        self.channel = channel or None
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)   # python-can sets it too; the stand-in needs it
        self.limit = n = limit
        self.rec = np.zeros((n, CANFD_MTU), np.uint8)
        self._can_id = self.rec.view(np.uint32)[:, 0]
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
        # the fields the kernel writes per record, as arrays over the header and ancillary buffers
        size = ctypes.sizeof(_Mmsghdr)
        hdrs = np.ctypeslib.as_array(ctypes.cast(self._hdr, ctypes.POINTER(ctypes.c_uint8)), (n * size,))
        hdrs = hdrs.reshape(n, size)

        def field(offset, ctype, dtype):
            return hdrs[:, offset:offset + ctypes.sizeof(ctype)].view(dtype)[:, 0]
        msg = _Mmsghdr.msg_hdr.offset
        self._controllen = field(msg + _Msghdr.msg_controllen.offset, ctypes.c_size_t, np.uintp)
        self._msgflags = field(msg + _Msghdr.msg_flags.offset, ctypes.c_int, np.intc)
        self._msglen = field(_Mmsghdr.msg_len.offset, ctypes.c_uint, np.uintc)
        cm = _CMSG_HDR.size
        self._cm_level = self._ctl[:, 8:12].view(np.intc)[:, 0]
        self._cm_type = self._ctl[:, 12:16].view(np.intc)[:, 0]
        self._cm_ts = self._ctl[:, cm:cm + 16].view(np.int64)
        self._controllen[:] = _ANCILLARY
        self._hdr_ptr = ctypes.addressof(self._hdr)
        self._mm = _libc_call("recvmmsg") if batched and isinstance(sock, socket.socket) else None
        self._dissect(0, *self._columns(0))     # load (or compile) the kernel now, not on the first drain

    def fileno(self) -> int:
        return self.sock.fileno()

    def drain(self, limit: int | None = None):
        """(FrameTable of the frames read, whether the queue was emptied). Raises ReceiveError carrying the
        frames read before a failed receive (ENETDOWN: link down; ENODEV: interface gone, ...)."""
        limit = min(limit or self.limit, self.limit)
        if self._mm is None:
            return self._drain_each(limit)
        k = self._mm(self.sock.fileno(), self._hdr_ptr, limit, _MSG_DONTWAIT, None)
        if k < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK):
                return _EMPTY, True
            raise ReceiveError(OSError(err, os.strerror(err)), _EMPTY)
        table, closed = self._table(k)
        self._controllen[:k] = _ANCILLARY        # the kernel wrote the lengths it used: room again for the next
        if closed:
            raise ReceiveError(OSError(errno.ENODEV, "the peer of the frame socket closed"), table)
        return table, k < limit

    def _drain_each(self, limit: int):
        recv = self.sock.recvmsg
        k = 0
        try:
            while k < limit:
                cf, anc, fl, _ = recv(CANFD_MTU, _ANCILLARY, socket.MSG_DONTWAIT)
                if not cf:          # the stand-in's peer closed: as an interface gone, nothing more will come
                    raise OSError(errno.ENODEV, "the peer of the frame socket closed")
                self.rec[k, :len(cf)] = np.frombuffer(cf, np.uint8)
                self._msglen[k] = len(cf)
                self._msgflags[k] = fl
                self._controllen[k] = 0
                if anc:
                    level, kind, body = anc[0]
                    self._cm_level[k], self._cm_type[k] = level, kind
                    self._cm_ts[k] = _TIMESPEC.unpack_from(body) if len(body) >= _TIMESPEC.size else (0, 0)
                    self._controllen[k] = socket.CMSG_LEN(len(body))
                k += 1
        except BlockingIOError:
            return self._table(k)[0], True
        except OSError as exc:
            raise ReceiveError(exc, self._table(k)[0]) from exc
        return self._table(k)[0], False

    @staticmethod
    def _columns(k: int):
        return (np.empty(k), np.empty((3, k), np.int64), np.empty((7, k), np.bool_), np.empty((k, 8), np.uint8),
                np.empty((k, 64), np.uint8))

    def _dissect(self, k: int, ts, ints, bools, data8, data64):
        return D.dissect_records(self.rec, self._can_id, self._msglen, self._msgflags, self._controllen,
                                 self._cm_level, self._cm_type, self._cm_ts, _STAMP_LEN, _SOL_SOCKET,
                                 SCM_TIMESTAMPNS, _MSG_DONTROUTE, k, ts, ints, bools, data8, data64)

    def _table(self, k: int):
        """(FrameTable of the first ``k`` records, whether a zero-length record - the peer closed - ended it)."""
        if k == 0:
            return _EMPTY, False
        ts, ints, bools, data8, data64 = cols = self._columns(k)
        m, any_fd = self._dissect(k, *cols)
        if m == 0:
            return _EMPTY, True
        if m < k:
            ts, ints, bools, data8, data64 = ts[:m], ints[:, :m], bools[:, :m], data8[:m], data64[:m]
        if np.isnan(ts).any():    # no kernel stamp (SO_TIMESTAMPNS off): the read instant, as a last resort
            ts[np.isnan(ts)] = time.time()
        return FrameTable(ts=ts, arb_id=ints[0], is_ext=bools[0], is_remote=bools[1], is_error=bools[2],
                          is_fd=bools[3], brs=bools[4], esi=bools[5], is_rx=bools[6], dlc=ints[1], dlen=ints[2],
                          data=data64 if any_fd else data8, chan=np.zeros(m, np.int32),
                          channels=[self.channel]), m < k


class FrameWriter:
    """Writes output frames to a kernel CAN socket as ``struct can_frame`` records straight from the engine's
    arrays (``OutputFrames``: ids, payloads, lengths), no ``can.Message`` and no python-can ``send`` per frame.
    One compiled kernel (``engine.decode.pack_can_frames``) fills a record buffer allocated once, and one
    ``sendmmsg(2)`` (ctypes; each record its own datagram, as CAN_RAW takes one frame per message) hands them
    all to the kernel with MSG_DONTWAIT; without it (a socket-like object in tests, no such call) Python's
    ``send`` per record. A refused frame (transmit queue full, link down) is reported back, never waited for,
    and the frames after it are still offered."""

    def __init__(self, sock: socket.socket, limit: int = DRAIN_LIMIT, batched: bool = True):
        self.sock = sock
        self.limit = n = limit
        self.rec = np.zeros((n, CAN_MTU), np.uint8)
        self._can_id = self.rec.view(np.uint32)[:, 0]
        self._flat = memoryview(self.rec.reshape(-1))
        self._iov = (_Iovec * n)()
        self._hdr = (_Mmsghdr * n)()
        base = self.rec.ctypes.data
        for i in range(n):
            self._iov[i].iov_base = base + i * CAN_MTU
            self._iov[i].iov_len = CAN_MTU
            self._hdr[i].msg_hdr.msg_iov = ctypes.addressof(self._iov[i])
            self._hdr[i].msg_hdr.msg_iovlen = 1
        self._hdr_ptr, self._hdr_size = ctypes.addressof(self._hdr), ctypes.sizeof(_Mmsghdr)
        self._mm = _libc_call("sendmmsg") if batched and isinstance(sock, socket.socket) else None
        empty = np.zeros(0, np.int64)
        D.pack_can_frames(empty, empty, np.zeros((0, 8), np.uint8), 0, self.rec, self._can_id)   # load it now

    def write(self, out) -> tuple[np.ndarray, list[OSError]]:
        """(mask of the frames the socket took, the errors of those it refused, in order)."""
        n = len(out)
        taken = np.ones(n, bool)
        errors: list[OSError] = []
        ids, lengths, data = out.arb_id, np.asarray(out.length, np.int64), out.data
        for off in range(0, n, self.limit):
            c = min(n - off, self.limit)
            D.pack_can_frames(ids[off:off + c], lengths[off:off + c], data[off:off + c], c, self.rec, self._can_id)
            j = 0
            while j < c:
                sent = self._send(j, c - j)
                if sent > 0:
                    j += sent
                else:                          # record j refused (its errno), the ones after it offered again
                    taken[off + j] = False
                    errors.append(self._error)
                    j += 1
        return taken, errors

    def _send(self, first: int, count: int) -> int:
        """Records ``first``.. offered to the socket: how many it took in order (0: the first refused)."""
        if self._mm is not None:
            k = self._mm(self.sock.fileno(), self._hdr_ptr + first * self._hdr_size, count, _MSG_DONTWAIT)
            if k > 0:
                return k
            err = ctypes.get_errno() if k < 0 else errno.EAGAIN
            self._error = OSError(err, os.strerror(err))
            return 0
        try:
            self.sock.send(self._flat[CAN_MTU * first:CAN_MTU * (first + 1)], _MSG_DONTWAIT)
            return 1
        except OSError as exc:
            self._error = exc
            return 0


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
