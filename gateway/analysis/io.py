"""Whole recorded logs as numpy arrays, per message id, decoded with the gateway's own compiled rules.

The analysis needs whole records at once, so a log is read once (``gateway.offline.read_table``: the fast
candump reader, python-can for every other format) into ``{id: Frames}`` (arrival times, an ``n x 8`` byte
matrix and the bus of each frame). Signals are extracted for all frames of an id by the engine's bit
extraction (``gateway.engine.decode.decode_signal_raw``) and cantools' scaling; the gateway's own input
streams (unwrapped Sin-Cos sample index, edge counts, ECU times, rejects and resyncs) come from the
engine's decode stage (``decode_frames``), so the analysis sees exactly what the daemon and replay see.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..codec import SINCOS_RATE, WHEELS, load_dbc
from ..engine import decode as dec
from ..engine._jit import njit
from ..offline import read_table


@dataclass
class Frames:
    """All classic frames of one arbitration id, in log order."""

    t: np.ndarray        # arrival time, s
    data: np.ndarray     # uint8 (n, 8), zero padded
    dlc: np.ndarray      # int: bytes of data (at most 8)
    channel: np.ndarray | None = None   # str per frame: the bus it was logged on (python-can's channel)

    def __len__(self):
        return len(self.t)

    def buses(self) -> list[str]:
        return np.unique(self.channel).tolist() if self.channel is not None else []

    def on_bus(self, bus: str) -> "Frames":
        keep = self.channel == bus
        return Frames(self.t[keep], self.data[keep], self.dlc[keep], self.channel[keep])


EXTENDED_KEY = 1 << 29     # extended ids are keyed id + 2**29: never the same key as an 11-bit id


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
    tab = read_table(path)          # FileNotFoundError / LogFormatError naming the file (and line)
    keep = ~(tab.is_error | tab.is_remote | tab.is_fd)
    if not keep.any():
        return {}
    names = np.array(["" if c is None else str(c) for c in tab.channels], dtype=str)
    ids = tab.arb_id[keep] + np.where(tab.is_ext[keep], EXTENDED_KEY, 0)
    data = np.ascontiguousarray(tab.data[keep, :8])
    return _group(tab.ts[keep], ids.astype(np.int64), data, np.minimum(tab.dlen[keep], 8).astype(np.int64),
                  names[tab.chan[keep]])


# ---------------------------------------------------------------- signals
@njit
def _raw_column(data, start, length, big_endian, signed, out):
    """The engine's bit extraction of one signal for every row of an (n, 8) byte matrix."""
    for n in range(data.shape[0]):
        out[n] = dec.decode_signal_raw(data[n], start, length, big_endian, signed)


def decode_signal(signal, data: np.ndarray, scaled: bool = True) -> np.ndarray:
    """One cantools signal for every row of an ``(n, 8)`` uint8 matrix (Intel or Motorola, signed or not).

    A 32-bit IEEE float is its bits reinterpreted; ValueError naming the signal for a layout the engine's
    extraction cannot handle (doubles, more than 62 bits, beyond 8 bytes)."""
    single = bool(getattr(signal, "is_float", False)) and signal.length == 32
    if single:
        start, length, big, signed = signal.start, 32, signal.byte_order == "big_endian", False
    else:
        start, length, big, signed = dec.signal_row(signal)[0][:4]
    data = np.ascontiguousarray(data, dtype=np.uint8)
    raw = np.empty(len(data), np.int64)
    _raw_column(data, start, length, bool(big), bool(signed), raw)
    val = raw.astype(np.uint32).view(np.float32).astype(float) if single else raw.astype(float)
    if not scaled:
        return val
    return val * float(signal.scale) + float(signal.offset)


def decode_message(message, frames: Frames, scaled: bool = True) -> dict[str, np.ndarray]:
    return {s.name: decode_signal(s, frames.data, scaled) for s in message.signals}


# ---------------------------------------------------------------- the gateway's own inputs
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
    rejected: Counter = field(default_factory=Counter)   # input frames the decode stage rejected, by reason


def _decode(tables, state, f: Frames, key: int):
    """The engine's decode stage over all frames of one input id, in log order: (kinds, recs)."""
    n = len(f)
    kinds = np.zeros(n, np.int64)
    recs = np.zeros((n, dec.REC_SIZE))
    # Frames hold classic data frames only (read_frames drops error, remote and FD frames)
    flags = np.full(n, dec.FLAG_EXTENDED if key >= EXTENDED_KEY else 0, np.int64)
    arb = np.full(n, key - EXTENDED_KEY if key >= EXTENDED_KEY else key, np.int64)
    dlc = np.asarray(f.dlc, np.int64)
    dec.decode_frames(tables.ids, tables.sig_i, tables.sig_f, state.st_i, state.st_f, state.counts,
                      np.asarray(f.t, np.float64), arb, flags, dlc, dlc, np.ascontiguousarray(f.data, np.uint8),
                      kinds, recs)
    return kinds, recs


def gateway_inputs(frames: dict[int, Frames], db=None) -> GatewayInputs:
    """The gateway's input streams from a log, decoded by the engine's decode stage with the gateway DBC.

    Each input id is decoded in its own log order (the stage's state is per wheel and message, so the
    interleaving of ids does not matter); rejected frames (duplicates, reordered, odd counters, wrong DLC)
    are left out and counted in ``rejected``, a resync starts a new gap-free segment."""
    db = db or load_dbc()
    tables = dec.build_decoder(db, WHEELS)
    state = dec.new_state(len(WHEELS))
    out = GatewayInputs()
    tmin, tmax = np.inf, -np.inf
    for w in WHEELS:
        key = db.get_message_by_name(f"SINCOS_{w}").frame_id
        f = frames.get(key)
        if f is not None and len(f):
            kinds, recs = _decode(tables, state, f, key)
            ok = kinds == dec.SINCOS
            r = recs[ok]
            t = f.t[ok]
            idx = r[:, dec.REC_INDEX].astype(np.int64)
            new_run = (np.diff(idx) != dec.SINCOS_STEP) | (r[1:, dec.REC_RESYNC] != 0)
            seg_frame = np.concatenate(([0], np.cumsum(new_run)))
            out.sincos[w] = SinCosStream(
                w, t, idx, np.column_stack([idx, idx + 1]).reshape(-1),
                r[:, [dec.REC_SIN0, dec.REC_SIN1]].reshape(-1), r[:, [dec.REC_COS0, dec.REC_COS1]].reshape(-1),
                np.repeat(seg_frame, 2), r[:, dec.REC_STATUS].astype(int))
            if len(t):
                tmin, tmax = min(tmin, t[0]), max(tmax, t[-1])
        key = db.get_message_by_name(f"ENC_{w}").frame_id
        f = frames.get(key)
        if f is not None and len(f):
            kinds, recs = _decode(tables, state, f, key)
            ok = kinds == dec.ENC
            r = recs[ok]
            t = f.t[ok]
            out.encoder[w] = EncoderStream(w, t, r[:, dec.REC_EDGE_COUNT].astype(np.int64),
                                           r[:, dec.REC_LAST_EDGE_TIME].copy(), r[:, dec.REC_FRAME_TIME].copy())
            if len(t):
                tmin, tmax = min(tmin, t[0]), max(tmax, t[-1])
    key = db.get_message_by_name("VEHICLE_REF").frame_id
    f = frames.get(key)
    if f is not None and len(f):
        kinds, recs = _decode(tables, state, f, key)
        ok = kinds == dec.REF
        out.ref_t = f.t[ok].copy()
        out.ref_speed = recs[ok, dec.REC_REF_SPEED].copy()
        if ok.any():
            tmin, tmax = min(tmin, out.ref_t[0]), max(tmax, out.ref_t[-1])
    out.rejected = dec.rejected_counts(state.counts)
    if np.isfinite(tmin):
        out.t0, out.duration = float(tmin), float(tmax - tmin)
    return out
