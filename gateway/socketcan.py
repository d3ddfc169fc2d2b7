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

import errno
import logging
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
_CAN_FRAME = np.dtype([("can_id", "=u4"), ("len", "u1"), ("flags", "u1"), ("res", "u1"), ("len8_dlc", "u1"),
                       ("data", "u1", 8)])                      # struct can_frame, CAN_MTU bytes
_TIMESPEC_DTYPE = np.dtype([("sec", f"=i{struct.calcsize('l')}"), ("nsec", f"=i{struct.calcsize('l')}")])
_FD_LENGTHS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 12, 12, 12, 16, 16, 16, 16, 20, 20, 20, 20, 24, 24, 24, 24]
                       + [32] * 8 + [48] * 16 + [64] * 16, np.int64)   # payload length -> next valid CAN FD length
DRAIN_LIMIT = 1024      # frames per drain at most: a backlog (3 s at full load) is worked off in bounded batches


class ReceiveError(Exception):
    """A receive failed part-way through a drain: ``table`` holds the frames read before the error."""

    def __init__(self, error: OSError, table):
        super().__init__(str(error))
        self.error = error
        self.table = table


def frames_from_structs(frames: list[bytes], stamps: list[bytes | None], msg_flags: list[int], channel):
    """The received structs as a FrameTable, attribute for attribute what python-can's ``capture_message``
    makes of each (``dissect_can_frame``: payload length rounded up to a CAN FD length, ``len8_dlc`` kept for
    classic frames, FD flags only on FD frames; ``is_rx`` from MSG_DONTROUTE; the SO_TIMESTAMPNS stamp)."""
    n = len(frames)
    if n == 0:
        return _EMPTY
    no = np.zeros(n, bool)
    plain = False
    if all(len(f) == CAN_MTU for f in frames):
        a = np.frombuffer(b"".join(frames), _CAN_FRAME)
        is_fd = brs = esi = no
        can_id, ln = a["can_id"].astype(np.int64), a["len"].astype(np.int64)
        data = a["data"].copy()
        plain = can_id.max() < CAN_ERR_FLAG          # no EFF/RTR/ERR flag on any frame: the usual drain
        if (a["len"] | a["len8_dlc"]).max() > 8:     # odd lengths (len > 8, or len8_dlc in use): the general rule
            ln = _FD_LENGTHS[np.minimum(ln, 64)]
            len8 = a["len8_dlc"].astype(np.int64)
            dlc = np.where((ln == 8) & (len8 > 8) & (len8 <= 15), len8, ln)
            dlen = np.minimum(ln, 8)
        else:                                        # the usual case: DLC 0-8, the data as it is
            dlc = dlen = ln
        if dlen.min() < 8:
            data[np.arange(8)[None, :] >= dlen[:, None]] = 0   # zero padded beyond the payload, as FrameTable
    else:     # CAN FD frames among them (a bus opened with fd=True): per frame, rarely on this gateway's inputs
        is_fd = np.array([len(f) == CANFD_MTU for f in frames])
        hdr = [struct.unpack_from("=IBB1xB", f) for f in frames]
        can_id, ln, fl, len8 = (np.array(col, np.int64) for col in zip(*hdr))
        data = np.zeros((n, 64), np.uint8)
        for i, f in enumerate(frames):
            body = f[8:]
            data[i, :len(body)] = np.frombuffer(body, np.uint8)
        ln = _FD_LENGTHS[np.minimum(ln, 64)]
        dlc = np.where(~is_fd & (ln == 8) & (len8 > 8) & (len8 <= 15), len8, ln)
        dlen = np.minimum(ln, np.where(is_fd, 64, 8))            # the bytes the struct really holds
        data[np.arange(64)[None, :] >= dlen[:, None]] = 0
        fl = np.where(is_fd, fl, 0)
        brs, esi = (fl & CANFD_BRS) != 0, (fl & CANFD_ESI) != 0
    if None not in stamps:
        tsp = np.frombuffer(b"".join(stamps), _TIMESPEC_DTYPE)
        ts = tsp["sec"].astype(np.float64) + tsp["nsec"].astype(np.float64) * 1e-9   # python-can's own sum
    else:     # no kernel stamp (SO_TIMESTAMPNS off): the read instant, as a last resort
        now = time.time()
        ts = np.array([now if st is None else (lambda v: v[0] + v[1] * 1e-9)(_TIMESPEC.unpack_from(st))
                       for st in stamps], np.float64)
    is_rx = (np.array(msg_flags, np.int64) & socket.MSG_DONTROUTE) == 0 if any(msg_flags) else ~no
    if plain:
        ext = rtr = err = no
        arb_id = can_id & 0x7FF
    else:
        ext, rtr, err = (can_id & CAN_EFF_FLAG) != 0, (can_id & CAN_RTR_FLAG) != 0, (can_id & CAN_ERR_FLAG) != 0
        arb_id = np.where(ext, can_id & 0x1FFFFFFF, can_id & 0x7FF)
    return FrameTable(ts=ts, arb_id=arb_id, is_ext=ext, is_remote=rtr, is_error=err, is_fd=is_fd, brs=brs,
                      esi=esi, is_rx=is_rx, dlc=dlc, dlen=dlen, data=data, chan=np.zeros(n, np.int32),
                      channels=[channel])


_EMPTY = FrameTable.empty()     # a drain that found nothing (read-only: nobody writes into an input table)


class FrameReader:
    """Reads every frame queued on a kernel CAN socket in one go: ``recvmsg`` with MSG_DONTWAIT until the
    queue is empty (or ``limit`` frames), the SO_TIMESTAMPNS receive stamp of each, and the lot as one
    ``FrameTable`` (arrays: time stamps, ids, flags, DLC, data) - no ``can.Message`` per frame unless asked
    (``FrameTable.to_messages``). The socket's own blocking mode is left alone (python-can sends on it)."""

    def __init__(self, sock: socket.socket, channel=None):
        self.sock = sock
        self.channel = channel or None
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)   # python-can sets it too; the stand-in needs it

    def fileno(self) -> int:
        return self.sock.fileno()

    def drain(self, limit: int = DRAIN_LIMIT):
        """(FrameTable of the frames read, whether the queue was emptied). Raises ReceiveError carrying the
        frames read before a failed receive (ENETDOWN: link down; ENODEV: interface gone, ...)."""
        recv = self.sock.recvmsg
        frames: list[bytes] = []
        stamps: list[bytes | None] = []
        flags: list[int] = []
        empty = False
        try:
            while len(frames) < limit:
                cf, anc, fl, _ = recv(CANFD_MTU, _ANCILLARY, socket.MSG_DONTWAIT)
                if not cf:          # the stand-in's peer closed: as an interface gone, nothing more will come
                    raise OSError(errno.ENODEV, "the peer of the frame socket closed")
                frames.append(cf)
                stamps.append(anc[0][2][:_TIMESPEC.size] if anc else None)
                flags.append(fl)
        except BlockingIOError:
            empty = True
        except OSError as exc:
            raise ReceiveError(exc, frames_from_structs(frames, stamps, flags, self.channel)) from exc
        return frames_from_structs(frames, stamps, flags, self.channel), empty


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
