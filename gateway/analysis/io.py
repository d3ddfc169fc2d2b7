"""Bulk reading of recorded logs into numpy arrays, per message id, and vectorised signal decoding.

The real-time gateway decodes frame by frame (``gateway.codec``); the analysis
needs whole records at once, so here a log is read once into ``{id: Frames}``
(arrival times and an ``n x 8`` byte matrix), signals are extracted for all
frames of an id with integer bit operations (checked against cantools in the
tests), and the wrap-arounds of the ICD's counters and timestamps are undone
with the same rules as ``gateway.codec.InputDecoder`` (nearest value congruent
to the raw one, given the arrival-time advance). No per-frame Python loop
except the reading itself, which has a fast path for candump text logs.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..codec import SINCOS_RATE, WHEELS, load_dbc


@dataclass
class Frames:
    """All classic frames of one arbitration id, in log order."""

    t: np.ndarray        # arrival time, s
    data: np.ndarray     # uint8 (n, 8), zero padded
    dlc: np.ndarray      # int
    channel: np.ndarray | None = None   # str per frame: the bus it was logged on (python-can's channel)

    def __len__(self):
        return len(self.t)

    def buses(self) -> list[str]:
        return np.unique(self.channel).tolist() if self.channel is not None else []

    def on_bus(self, bus: str) -> "Frames":
        keep = self.channel == bus
        return Frames(self.t[keep], self.data[keep], self.dlc[keep], self.channel[keep])


_CANDUMP = re.compile(rb"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]{1,8})#([0-9A-Fa-f]*)(?:\s+[RT])?\s*$", re.M)


_HEX = np.full(256, 255, dtype=np.uint8)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
for _i, _c in enumerate(b"ABCDEF"):
    _HEX[_c] = 10 + _i


def _read_candump_numpy(raw: bytes) -> dict[int, Frames] | None:
    """candump -L text parsed with array operations (about 1 s for 10 minutes of four wheels).

    Needs every line to be a classic data frame ``(sec.frac) chan ID#DATA`` with the same
    timestamp layout; returns None otherwise (the regex parser handles the rest)."""
    buf = np.frombuffer(raw, dtype=np.uint8)
    if len(buf) == 0:
        return {}
    nl = np.flatnonzero(buf == 10)
    if len(nl) == 0 or nl[-1] != len(buf) - 1:
        nl = np.append(nl, len(buf))
    starts = np.concatenate(([0], nl[:-1] + 1))
    keep = nl > starts                        # skip empty lines
    starts, ends = starts[keep], nl[keep]
    if len(starts) == 0:
        return {}
    n = len(starts)
    close = np.flatnonzero(buf == ord(")"))
    hashes = np.flatnonzero(buf == ord("#"))
    if len(close) != n or len(hashes) != n or np.any(buf[starts] != ord("(")):
        return None
    if np.any(buf[hashes + 1] == ord("#")) or np.any(buf[hashes + 1] == ord("R")):
        return None                           # FD or remote frames
    dots = np.flatnonzero(buf == ord("."))
    # the timestamp's dot is the first dot of each line: one per line in candump (channel names have none)
    if len(dots) != n:
        return None
    int_len = dots - starts - 1
    frac_len = close - dots - 1
    if np.ptp(frac_len) or frac_len[0] > 9 or int_len.max() > 12 or int_len.min() < 1:
        return None
    F = int(frac_len[0])
    ints = np.zeros(n, dtype=np.int64)
    for k in range(1, int(int_len.max()) + 1):       # integer part right-aligned on the dot (any width)
        m = int_len >= k
        dgt = buf[dots[m] - k].astype(np.int64) - 48
        if np.any((dgt < 0) | (dgt > 9)):
            return None
        ints[m] += dgt * 10 ** (k - 1)
    fp = buf[dots[:, None] + 1 + np.arange(F)].astype(np.int64) - 48
    if np.any((fp < 0) | (fp > 9)):
        return None
    fracs = fp @ (10 ** np.arange(F - 1, -1, -1, dtype=np.int64))
    t = ints.astype(float) + fracs / 10.0 ** F
    # identifier: the hex run just before '#', after the last space
    id_len = np.zeros(n, dtype=np.int64)
    for k in range(1, 9):
        c = buf[hashes - k]
        grow = (id_len == k - 1) & (_HEX[c] != 255)
        id_len[grow] = k
    if np.any(id_len == 0) or np.any(buf[hashes - id_len - 1] != ord(" ")):
        return None
    ids = np.zeros(n, dtype=np.int64)
    for k in range(1, 9):
        m = id_len >= k
        ids[m] += _HEX[buf[hashes[m] - k]].astype(np.int64) << (4 * (k - 1))
    ids = ids + np.where(id_len > 3, 1 << 29, 0)
    data_end = ends.copy()
    while True:                               # trailing spaces / CR
        ws = (data_end > hashes + 1) & np.isin(buf[np.maximum(data_end - 1, 0)], (13, 32, 9))
        if not ws.any():
            break
        data_end[ws] -= 1
    # python-can's writer appends the direction: " R" (received) or " T" (transmitted)
    flag = (data_end - 2 > hashes) & np.isin(buf[np.maximum(data_end - 1, 0)], (ord("R"), ord("T"))) & \
        (buf[np.maximum(data_end - 2, 0)] == 32)
    data_end[flag] -= 2
    nhex = data_end - hashes - 1
    if np.any(nhex % 2) or np.any(nhex > 16):
        return None
    dlc = nhex // 2
    pos = hashes[:, None] + 1 + np.arange(16)
    valid = np.arange(16)[None, :] < nhex[:, None]
    chars = np.where(valid, buf[np.minimum(pos, len(buf) - 1)], ord("0"))
    nib = _HEX[chars]
    if np.any(nib == 255):
        return None
    data = (nib[:, 0::2] << 4 | nib[:, 1::2]).astype(np.uint8)
    # channel: the field between ") " and " ID#", as codes of its (few) distinct byte strings
    c0 = close + 2
    c1 = hashes - id_len - 1
    clen = c1 - c0
    if np.any(buf[close + 1] != 32) or clen.min() < 1 or clen.max() > 32:
        return None
    W = int(clen.max())
    cmat = buf[np.minimum(c0[:, None] + np.arange(W, dtype=np.int64), len(buf) - 1)]
    cmat[np.arange(W)[None, :] >= clen[:, None]] = 0
    if W <= 8:      # names up to 8 bytes (can0, vcan12, 1): one integer each, cheap to compare
        key = np.zeros((n, 8), np.uint8)
        key[:, :W] = cmat
        key = key.view("<u8").reshape(-1)
    else:
        key = np.ascontiguousarray(cmat).view(f"V{W}").reshape(-1)
    if np.all(key == key[0]):                 # one bus: the common case, no sort
        uniq, code = key[:1], np.zeros(n, np.int64)
    else:
        uniq, code = np.unique(key, return_inverse=True)
    names = np.array([bytes(np.asarray(cmat[np.flatnonzero(key == u)[0]])).rstrip(b"\0").decode("ascii", "replace")
                      for u in uniq])
    return _group(t, ids, data, dlc, names[code.reshape(-1)])


def _read_candump(path: Path) -> dict[int, Frames] | None:
    raw = path.read_bytes()
    fast = _read_candump_numpy(raw)
    if fast is not None:
        return fast
    lines = sum(1 for line in raw.split(b"\n") if line.strip())
    found = _CANDUMP.findall(raw)
    # Remote (R), error and FD (##) frames do not match: let python-can handle such logs.
    if len(found) != lines:
        return None
    if not found:
        return {}
    ts, chans, ids, datas = zip(*found)
    t = np.array(ts, dtype=float)
    # ids longer than 3 hex digits are extended: the gateway never uses them; keep them apart by +2^29
    id_arr = np.array([int(i, 16) + (1 << 29 if len(i) > 3 else 0) for i in ids], dtype=np.int64)
    dlc = np.fromiter((len(d) // 2 for d in datas), dtype=np.int64, count=len(datas))
    padded = b"".join(d.ljust(16, b"0")[:16] for d in datas)
    data = np.frombuffer(bytes.fromhex(padded.decode()), dtype=np.uint8).reshape(-1, 8)
    return _group(t, id_arr, data, dlc, np.array([c.decode("ascii", "replace") for c in chans]))


def _group(t, ids, data, dlc, channel) -> dict[int, Frames]:
    order = np.argsort(ids, kind="stable")
    ids_s = ids[order]
    cuts = np.flatnonzero(np.diff(ids_s)) + 1
    out = {}
    for part in np.split(order, cuts):
        if len(part):
            out[int(ids[part[0]])] = Frames(t[part], data[part], dlc[part], channel[part])
    return out


def read_frames(path: str | Path) -> dict[int, Frames]:
    """Every classic data frame of a log (any python-can format), grouped by arbitration id.

    Extended ids are keyed with ``+ 2**29`` so they never alias an 11-bit id;
    error, remote and FD frames are skipped. Each frame keeps its channel (``Frames.channel``,
    "" when the format has none): the same id on two buses is two different messages."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    if p.suffix.lower() == ".log":
        fast = _read_candump(p)
        if fast is not None:
            return fast
    import can
    ts, ids, rows, dlcs, chans = [], [], [], [], []
    reader = can.LogReader(str(p))
    try:
        for m in reader:
            if m.is_error_frame or m.is_remote_frame or getattr(m, "is_fd", False):
                continue
            ts.append(m.timestamp)
            ids.append(m.arbitration_id + ((1 << 29) if m.is_extended_id else 0))
            d = bytes(m.data)[:8]
            rows.append(d.ljust(8, b"\0"))
            dlcs.append(len(d))
            chans.append("" if m.channel is None else str(m.channel))
    finally:
        stop = getattr(reader, "stop", None)
        if stop:
            stop()
    if not ts:
        return {}
    data = np.frombuffer(b"".join(rows), dtype=np.uint8).reshape(-1, 8)
    return _group(np.asarray(ts, float), np.asarray(ids, np.int64), data, np.asarray(dlcs, np.int64),
                  np.asarray(chans, dtype=str))


# ---------------------------------------------------------------- signals
def decode_signal(signal, data: np.ndarray, scaled: bool = True) -> np.ndarray:
    """One cantools signal for every row of an ``(n, 8)`` uint8 matrix (Intel or Motorola, signed or not)."""
    data = np.ascontiguousarray(data, dtype=np.uint8)
    n = len(data)
    length = int(signal.length)
    if signal.byte_order == "little_endian":
        word = data.view("<u8").reshape(n)
        shift = int(signal.start)
    else:
        word = data.view(">u8").reshape(n)
        s = int(signal.start)
        msb = (7 - s // 8) * 8 + (s % 8)        # position of the MSB in the big-endian 64-bit word
        shift = msb - length + 1
    mask = np.uint64((1 << length) - 1) if length < 64 else np.uint64(0xFFFFFFFFFFFFFFFF)
    raw = (word >> np.uint64(shift)) & mask
    if getattr(signal, "is_float", False):
        val = raw.astype(np.uint32).view(np.float32).astype(float) if length == 32 else raw.view(np.float64)
    elif signal.is_signed:
        r = raw.astype(np.int64)
        val = np.where(r >= (1 << (length - 1)), r - (1 << length), r).astype(float)
    else:
        val = raw.astype(float)
    if not scaled:
        return val
    return val * float(signal.scale) + float(signal.offset)


def decode_message(message, frames: Frames, scaled: bool = True) -> dict[str, np.ndarray]:
    return {s.name: decode_signal(s, frames.data, scaled) for s in message.signals}


# ---------------------------------------------------------------- unwrapping
def unwrap_counter(raw: np.ndarray, t: np.ndarray, modulus: int, rate: float) -> np.ndarray:
    """Unwrap a counter of ``modulus`` that advances at ``rate`` per second of arrival time.

    Like ``gateway.codec.nearest_congruent``: each step is the value congruent to the raw
    difference nearest to the advance expected from the arrival times. Returns int64,
    starting at ``raw[0]``."""
    raw = np.asarray(raw, np.int64)
    if len(raw) == 0:
        return raw
    d = np.mod(np.diff(raw), modulus)
    expected = np.maximum(np.diff(t), 0.0) * rate
    step = d + modulus * np.round((expected - d) / modulus).astype(np.int64)
    return raw[0] + np.concatenate(([0], np.cumsum(step)))


@dataclass
class SinCosStream:
    """One wheel's Sin-Cos samples, two per frame, as the gateway receives them."""

    wheel: str
    frame_t: np.ndarray     # arrival time of each accepted frame, s (bus clock)
    frame_index: np.ndarray  # unwrapped ECU sample index of sample 0 of each frame
    index: np.ndarray       # per sample: ECU sample index
    sin: np.ndarray
    cos: np.ndarray
    segment: np.ndarray     # per sample: id of the gap-free run it belongs to
    status: np.ndarray      # per frame

    @property
    def ecu_time(self) -> np.ndarray:
        return self.index / SINCOS_RATE


@dataclass
class EncoderStream:
    wheel: str
    t: np.ndarray           # arrival, s
    edge_count: np.ndarray  # unwrapped, int64
    last_edge_time: np.ndarray  # ECU s (unwrapped)
    frame_time: np.ndarray      # ECU s (unwrapped)


@dataclass
class GatewayInputs:
    sincos: dict[str, SinCosStream] = field(default_factory=dict)
    encoder: dict[str, EncoderStream] = field(default_factory=dict)
    ref_t: np.ndarray | None = None
    ref_speed: np.ndarray | None = None   # m/s, NaN = not available
    t0: float = 0.0
    duration: float = 0.0


def _dedupe_increasing(key: np.ndarray) -> np.ndarray:
    """Mask keeping frames whose key strictly increases over every earlier kept one (drops duplicates/reorders)."""
    running = np.maximum.accumulate(key)
    keep = np.ones(len(key), bool)
    keep[1:] = key[1:] > running[:-1]
    return keep


def gateway_inputs(frames: dict[int, Frames], db=None) -> GatewayInputs:
    """The gateway's input streams from a log, decoded in bulk with the gateway DBC."""
    db = db or load_dbc()
    out = GatewayInputs()
    tmin, tmax = np.inf, -np.inf
    for w in WHEELS:
        m = db.get_message_by_name(f"SINCOS_{w}")
        f = frames.get(m.frame_id)
        if f is not None and len(f):
            ok = f.dlc == 8
            ff = Frames(f.t[ok], f.data[ok], f.dlc[ok])
            s = decode_message(m, ff)
            counter = s["Counter"].astype(np.int64)
            even = counter % 2 == 0
            t, counter = ff.t[even], counter[even]
            sig = {k: v[even] for k, v in s.items()}
            idx = unwrap_counter(counter, t, 256, SINCOS_RATE)
            keep = _dedupe_increasing(idx)
            t, idx = t[keep], idx[keep]
            sig = {k: v[keep] for k, v in sig.items()}
            seg_frame = np.concatenate(([0], np.cumsum(np.diff(idx) != 2)))
            n = len(idx)
            out.sincos[w] = SinCosStream(
                w, t, idx, np.column_stack([idx, idx + 1]).reshape(-1),
                np.column_stack([sig["Sin0"], sig["Sin1"]]).reshape(-1),
                np.column_stack([sig["Cos0"], sig["Cos1"]]).reshape(-1),
                np.repeat(seg_frame, 2), sig["Status"].astype(int))
            if n:
                tmin, tmax = min(tmin, t[0]), max(tmax, t[-1])
        m = db.get_message_by_name(f"ENC_{w}")
        f = frames.get(m.frame_id)
        if f is not None and len(f):
            ok = f.dlc == 8
            ff = Frames(f.t[ok], f.data[ok], f.dlc[ok])
            s = decode_message(m, ff)
            fr = unwrap_counter(s["FrameTime"].astype(np.int64), ff.t, 1 << 24, 1e6)
            keep = _dedupe_increasing(fr)
            fr = fr[keep]
            t = ff.t[keep]
            count_raw = s["EdgeCount"].astype(np.int64)[keep]
            count = count_raw[0] + np.concatenate(([0], np.cumsum(np.mod(np.diff(count_raw), 65536))))
            last_raw = s["LastEdgeTime"].astype(np.int64)[keep]
            frame_raw = s["FrameTime"].astype(np.int64)[keep]
            last = fr - np.mod(frame_raw - last_raw, 1 << 24)
            out.encoder[w] = EncoderStream(w, t, count, last * 1e-6, fr * 1e-6)
            tmin, tmax = min(tmin, t[0]), max(tmax, t[-1])
    m = db.get_message_by_name("VEHICLE_REF")
    f = frames.get(m.frame_id)
    if f is not None and len(f):
        raw = decode_signal(m.get_signal_by_name("RefSpeed"), f.data, scaled=False)
        sp = decode_signal(m.get_signal_by_name("RefSpeed"), f.data)
        out.ref_t = f.t.copy()
        out.ref_speed = np.where(raw == 0xFFFF, np.nan, sp)
        tmin, tmax = min(tmin, f.t[0]), max(tmax, f.t[-1])
    if np.isfinite(tmin):
        out.t0, out.duration = float(tmin), float(tmax - tmin)
    return out
