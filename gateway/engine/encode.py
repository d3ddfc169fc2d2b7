"""The engine's output stage: saturation, NotAvailable, Quality, rolling counters and bit-packing from tables.

A compiled port of ``gateway.codec.OutputEncoder`` (every rule of it). ``build_encoder`` turns cantools'
``Signal`` objects of WHEEL_SPEED/ACCEL/LOCK/DIAG_<W> and GATEWAY_STATUS into tables (ids, bit layouts,
scale, offset, minimum, maximum, the raw of the NotAvailable choice); the njit ``encode_*`` functions write
one frame's payload into a uint8 row and return its arbitration id. Raw values are cantools'
``encode(..., scaling=True)``: ``round((value - offset) / scale)``, ties to even; unused bits 0.

Rules (the spec is ``OutputEncoder``): a non-finite value goes out as the signal's NotAvailable choice, or as
its minimum when it has none; a value outside ``[minimum, maximum]`` is saturated and counted per (wheel,
signal) in ``saturated``; either makes a VALID Quality DEGRADED, and a NotAvailable Speed/Accel makes it
INVALID. Slip is rounded to an integer, LockedTime, FaultCode and the GATEWAY_STATUS counters are
truncated and clamped into their signal's range, BusLoad rounded to its resolution. Each (message kind,
wheel) of WHEEL_SPEED/ACCEL/LOCK has a rolling counter (``Counter`` signal, +1 per frame, wrapping).
"""
from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import can
import numpy as np

from ..codec import (QUALITY_DEGRADED, QUALITY_INVALID, QUALITY_VALID, WHEELS, load_dbc)
from ._jit import njit
from .decode import FRAME_BYTES, decode_signal_raw, signal_row

# ---------------------------------------------------------------- message kinds (rows of the tables)
MSG_SPEED, MSG_ACCEL, MSG_LOCK, MSG_DIAG, MSG_STATUS = range(5)
MESSAGE_NAMES = ("WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG", "GATEWAY_STATUS")
N_MSG = 5

# ---------------------------------------------------------------- signal slots per message kind
S_SPEED, S_LINEAR_SPEED, S_QUALITY, S_COUNTER = range(4)
A_ACCEL, A_QUALITY, A_COUNTER = range(3)
L_LOCKED, L_SLIP, L_LOCKED_TIME, L_COUNTER = range(4)
DIAG_FIELDS = ("Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError", "ResidualRms")
D_FAULT_CODE = len(DIAG_FIELDS)                 # slots 0..6 are the model fields, in DIAG_FIELDS order
ST_UPTIME, ST_RECEIVED, ST_REJECTED, ST_LOST, ST_BUS_LOAD, ST_FAULT = range(6)   # ST_FAULT + wheel: Fault<W>
SLOT_NAMES = (("Speed", "LinearSpeed", "Quality", "Counter"), ("Accel", "Quality", "Counter"),
              ("Locked", "Slip", "LockedTime", "Counter"), DIAG_FIELDS + ("FaultCode",),
              ("Uptime", "FramesReceived", "FramesRejected", "FramesLost", "BusLoad"))   # + Fault<W> per wheel

# ---------------------------------------------------------------- columns of the tables
E_START, E_LENGTH, E_BIG, E_SIGNED, E_HAS_NA, E_NA_RAW = range(6)      # sig_i (as decode.signal_row)
E_SCALE, E_OFFSET, E_MIN, E_MAX = range(4)                             # sig_f

# ---------------------------------------------------------------- saturation counters: saturated[wheel, SAT_*]
SAT_NAMES = ("Speed", "LinearSpeed", "Accel", "Slip") + DIAG_FIELDS
SAT_SPEED, SAT_LINEAR_SPEED, SAT_ACCEL, SAT_SLIP, SAT_DIAG = range(5)  # SAT_DIAG + model slot

# ---------------------------------------------------------------- rolling counters: rolling[ROLL_*, wheel]
ROLL_SPEED, ROLL_ACCEL, ROLL_LOCK = range(3)


class EncoderTables(NamedTuple):
    ids: np.ndarray        # int64 (N_MSG, n_wheels): arbitration id (GATEWAY_STATUS in column 0)
    lengths: np.ndarray    # int64 (N_MSG, n_wheels): payload bytes
    sig_i: np.ndarray      # int64 (N_MSG, n_wheels, slots, 6): start, length, big-endian, signed, has NA, NA raw
    sig_f: np.ndarray      # float64 (N_MSG, n_wheels, slots, 4): scale, offset, minimum, maximum


class EncoderState(NamedTuple):
    rolling: np.ndarray    # int64 (3, n_wheels): last counter sent, -1 before the first frame
    saturated: np.ndarray  # int64 (n_wheels, len(SAT_NAMES))


# ================================================================ bit packing
@njit
def scaled_to_raw(value, scale, offset):
    """cantools' numeric_scaled_to_raw of an integer signal: round((value - offset) / scale), ties to even."""
    return np.int64(np.rint((value - offset) / scale))


@njit
def _byte_of(v, e):
    """Bits e .. e+7 of ``v`` (e may be negative: the byte starts below the value's bit 0)."""
    if e >= 0:
        return (v >> e) & 0xFF
    return ((v & 0xFF) << -e) & 0xFF


@njit
def encode_signal_raw(data_row, start, length, big_endian, raw):
    """OR one signal's raw value (two's complement when negative) into the payload, cantools' bit numbering."""
    v = np.int64(raw) & ((np.int64(1) << length) - 1)
    if big_endian:
        network = 8 * (start // 8) + 7 - start % 8
        for k in range(network // 8, (network + length - 1) // 8 + 1):
            data_row[k] |= _byte_of(v, network + length - 1 - (8 * k + 7))
    else:
        for k in range(start // 8, (start + length - 1) // 8 + 1):
            data_row[k] |= _byte_of(v, 8 * k - start)


@njit
def _put(etab, k, w, slot, raw, data_row):
    s = etab.sig_i[k, w, slot]
    encode_signal_raw(data_row, s[E_START], s[E_LENGTH], s[E_BIG] != 0, raw)


@njit
def _put_value(etab, k, w, slot, value, data_row):
    f = etab.sig_f[k, w, slot]
    _put(etab, k, w, slot, scaled_to_raw(value, f[E_SCALE], f[E_OFFSET]), data_row)


@njit
def _saturate(etab, es, k, w, slot, sat, value):
    """(value to send, clipped or missing, NotAvailable): OutputEncoder._value."""
    f = etab.sig_f[k, w, slot]
    if not np.isfinite(value):
        if etab.sig_i[k, w, slot, E_HAS_NA] != 0:
            return np.nan, True, True
        return f[E_MIN], True, False
    if value < f[E_MIN] or value > f[E_MAX]:
        es.saturated[w, sat] += 1
        return (f[E_MIN] if value < f[E_MIN] else f[E_MAX]), True, False
    return value, False, False


@njit
def _put_saturated(etab, k, w, slot, value, na, data_row):
    if na:
        _put(etab, k, w, slot, etab.sig_i[k, w, slot, E_NA_RAW], data_row)
    else:
        _put_value(etab, k, w, slot, value, data_row)


@njit
def _clamped_int(etab, k, w, slot, value):
    """int(value) clamped into the signal's range (a non-finite count reads as the minimum)."""
    f = etab.sig_f[k, w, slot]
    if value != value:
        return f[E_MIN]
    return min(f[E_MAX], max(f[E_MIN], np.trunc(value)))


@njit
def _next_counter(etab, es, roll, k, w, slot):
    c = (es.rolling[roll, w] + 1) & ((np.int64(1) << etab.sig_i[k, w, slot, E_LENGTH]) - 1)
    es.rolling[roll, w] = c
    return c


@njit
def _clear(etab, k, w, data_row):
    for j in range(data_row.shape[0]):
        data_row[j] = 0
    return etab.ids[k, w]


# ================================================================ the frames
@njit
def encode_speed(etab, es, w, speed, radius, quality, data_row):
    """WHEEL_SPEED_<w>; returns (arbitration id, the Quality sent)."""
    aid = _clear(etab, MSG_SPEED, w, data_row)
    v, bad1, na1 = _saturate(etab, es, MSG_SPEED, w, S_SPEED, SAT_SPEED, speed)
    lin = radius * abs(speed) if np.isfinite(speed) else np.nan
    lv, bad2, na2 = _saturate(etab, es, MSG_SPEED, w, S_LINEAR_SPEED, SAT_LINEAR_SPEED, lin)
    q = quality
    if (bad1 or bad2) and quality == QUALITY_VALID:
        q = QUALITY_DEGRADED
    if na1 and q < QUALITY_INVALID:
        q = QUALITY_INVALID
    _put_saturated(etab, MSG_SPEED, w, S_SPEED, v, na1, data_row)
    _put_saturated(etab, MSG_SPEED, w, S_LINEAR_SPEED, lv, na2, data_row)
    _put_value(etab, MSG_SPEED, w, S_QUALITY, q, data_row)
    _put(etab, MSG_SPEED, w, S_COUNTER, _next_counter(etab, es, ROLL_SPEED, MSG_SPEED, w, S_COUNTER), data_row)
    return aid, q


@njit
def encode_accel(etab, es, w, accel, quality, data_row):
    """WHEEL_ACCEL_<w> (its Quality: ``accel_quality``); returns the arbitration id."""
    aid = _clear(etab, MSG_ACCEL, w, data_row)
    a, bad, na = _saturate(etab, es, MSG_ACCEL, w, A_ACCEL, SAT_ACCEL, accel)
    _put_saturated(etab, MSG_ACCEL, w, A_ACCEL, a, na, data_row)
    _put_value(etab, MSG_ACCEL, w, A_QUALITY, accel_quality(bad, na, quality), data_row)
    _put(etab, MSG_ACCEL, w, A_COUNTER, _next_counter(etab, es, ROLL_ACCEL, MSG_ACCEL, w, A_COUNTER), data_row)
    return aid


@njit
def accel_quality(bad, na, quality):
    """Quality of WHEEL_ACCEL: DEGRADED for a clipped/missing valid value, INVALID when NotAvailable."""
    q = QUALITY_DEGRADED if bad and quality == QUALITY_VALID else quality
    if na and q < QUALITY_INVALID:
        q = QUALITY_INVALID
    return q


@njit
def encode_lock(etab, es, w, locked, slip_percent, locked_time_ms, data_row):
    """WHEEL_LOCK_<w>; returns the arbitration id."""
    aid = _clear(etab, MSG_LOCK, w, data_row)
    s, _, na = _saturate(etab, es, MSG_LOCK, w, L_SLIP, SAT_SLIP, slip_percent)
    _put(etab, MSG_LOCK, w, L_LOCKED, 1 if locked else 0, data_row)
    _put_saturated(etab, MSG_LOCK, w, L_SLIP, np.rint(s), na, data_row)      # whole percent, ties to even
    _put_value(etab, MSG_LOCK, w, L_LOCKED_TIME, _clamped_int(etab, MSG_LOCK, w, L_LOCKED_TIME, locked_time_ms),
               data_row)
    _put(etab, MSG_LOCK, w, L_COUNTER, _next_counter(etab, es, ROLL_LOCK, MSG_LOCK, w, L_COUNTER), data_row)
    return aid


@njit
def encode_diag(etab, es, w, model, fault_code, data_row):
    """WHEEL_DIAG_<w> from ``model`` (float64, DIAG_FIELDS order, NaN = missing); returns the arbitration id."""
    aid = _clear(etab, MSG_DIAG, w, data_row)
    _put_value(etab, MSG_DIAG, w, D_FAULT_CODE, _clamped_int(etab, MSG_DIAG, w, D_FAULT_CODE, fault_code),
               data_row)
    for j in range(len(DIAG_FIELDS)):
        v, _, na = _saturate(etab, es, MSG_DIAG, w, j, SAT_DIAG + j, model[j])
        _put_saturated(etab, MSG_DIAG, w, j, v, na, data_row)
    return aid


@njit
def encode_status(etab, es, uptime_s, faults, received, rejected, lost, bus_load_percent, data_row):
    """GATEWAY_STATUS (``faults``: fault class per wheel, 3 for an unconfigured one); returns the arbitration id."""
    aid = _clear(etab, MSG_STATUS, 0, data_row)
    _put_value(etab, MSG_STATUS, 0, ST_UPTIME, _clamped_int(etab, MSG_STATUS, 0, ST_UPTIME, uptime_s), data_row)
    _put_value(etab, MSG_STATUS, 0, ST_RECEIVED, _clamped_int(etab, MSG_STATUS, 0, ST_RECEIVED, received), data_row)
    _put_value(etab, MSG_STATUS, 0, ST_REJECTED, _clamped_int(etab, MSG_STATUS, 0, ST_REJECTED, rejected), data_row)
    _put_value(etab, MSG_STATUS, 0, ST_LOST, _clamped_int(etab, MSG_STATUS, 0, ST_LOST, lost), data_row)
    f = etab.sig_f[MSG_STATUS, 0, ST_BUS_LOAD]
    load = np.rint(bus_load_percent / f[E_SCALE]) * f[E_SCALE]             # the signal's resolution
    load = min(f[E_MAX], max(f[E_MIN], load)) if np.isfinite(load) else f[E_MIN]
    _put_value(etab, MSG_STATUS, 0, ST_BUS_LOAD, load, data_row)
    for w in range(faults.shape[0]):
        _put_value(etab, MSG_STATUS, 0, ST_FAULT + w, float(faults[w]), data_row)
    return aid


# ================================================================ tables from cantools
def build_encoder(db=None, wheels: tuple = WHEELS) -> EncoderTables:
    """The output tables from cantools' database; ValueError naming a signal the compiled encoder cannot send."""
    db = db or load_dbc()
    nw = len(wheels)
    slots = max(max(len(names) for names in SLOT_NAMES[:MSG_STATUS]), len(SLOT_NAMES[MSG_STATUS]) + nw)
    ids = np.full((N_MSG, nw), -1, np.int64)
    lengths = np.zeros((N_MSG, nw), np.int64)
    sig_i = np.zeros((N_MSG, nw, slots, 6), np.int64)
    sig_f = np.zeros((N_MSG, nw, slots, 4))
    sig_f[..., E_SCALE] = 1.0
    for k, base in enumerate(MESSAGE_NAMES):
        names = SLOT_NAMES[k] + (tuple(f"Fault{w}" for w in wheels) if k == MSG_STATUS else ())
        for w, wheel in enumerate(wheels if k != MSG_STATUS else wheels[:1]):
            name = base if k == MSG_STATUS else f"{base}_{wheel}"
            try:
                m = db.get_message_by_name(name)
            except KeyError:
                raise ValueError(f"DBC has no message {name}") from None
            if m.is_multiplexed() or m.length > FRAME_BYTES or m.is_extended_frame:
                raise ValueError(f"message {name}: the compiled encoder sends plain classic frames only")
            ids[k, w], lengths[k, w] = m.frame_id, m.length
            for slot, sname in enumerate(names):
                try:
                    s = m.get_signal_by_name(sname)
                except KeyError:
                    raise ValueError(f"message {name} has no signal {sname}") from None
                if s.minimum is None or s.maximum is None:
                    raise ValueError(f"{name}.{sname}: the signal needs a range [minimum|maximum] to saturate into")
                ti, tf = signal_row(s, name)
                lo_raw, hi_raw = (round((v - s.offset) / s.scale) for v in (s.minimum, s.maximum))
                lim = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
                if min(lo_raw, hi_raw) < lim[0] or max(lo_raw, hi_raw) > lim[1]:
                    raise ValueError(f"{name}.{sname}: range [{s.minimum}|{s.maximum}] does not fit its "
                                     f"{s.length} bits")
                sig_i[k, w, slot] = ti
                sig_f[k, w, slot] = tf + [float(s.minimum), float(s.maximum)]
    return EncoderTables(ids, lengths, sig_i, sig_f)


def new_state(tables: EncoderTables) -> EncoderState:
    nw = tables.ids.shape[1]
    return EncoderState(np.full((3, nw), -1, np.int64), np.zeros((nw, len(SAT_NAMES)), np.int64))


def saturated_total(state: EncoderState) -> int:
    return int(state.saturated.sum())


def saturated_counts(state: EncoderState, wheels: tuple = WHEELS) -> Counter:
    """``OutputEncoder.saturated``: {(wheel, signal): count}."""
    return Counter({(wheels[w], SAT_NAMES[j]): int(state.saturated[w, j])
                    for w, j in zip(*np.nonzero(state.saturated))})


# ================================================================ convenience for tests and the lead
class Encoder:
    """``codec.OutputEncoder``'s interface over the compiled stage: can.Message frames."""

    def __init__(self, db=None, wheels: tuple = WHEELS):
        self.wheels = tuple(wheels)
        self.tables = build_encoder(db, self.wheels)
        self.state = new_state(self.tables)
        self._row = np.zeros(FRAME_BYTES, np.uint8)

    @property
    def saturated(self) -> Counter:
        return saturated_counts(self.state, self.wheels)

    def _message(self, k, w, aid, t):
        return can.Message(timestamp=t, arbitration_id=int(aid), is_extended_id=False, is_rx=False,
                           data=self._row[:self.tables.lengths[k, w]].tobytes())

    @staticmethod
    def _float(x):
        return np.nan if x is None else float(x)

    def speed(self, wheel, t, speed, radius, quality):
        w = self.wheels.index(wheel)
        aid, q = encode_speed(self.tables, self.state, w, self._float(speed), float(radius), int(quality), self._row)
        return self._message(MSG_SPEED, w, aid, t), int(q)

    def accel(self, wheel, t, accel, quality):
        w = self.wheels.index(wheel)
        aid = encode_accel(self.tables, self.state, w, self._float(accel), int(quality), self._row)
        s = self.tables.sig_i[MSG_ACCEL, w, A_QUALITY]
        q = decode_signal_raw(self._row, s[E_START], s[E_LENGTH], s[E_BIG] != 0, s[E_SIGNED] != 0)   # as sent
        return self._message(MSG_ACCEL, w, aid, t), int(q)

    def lock(self, wheel, t, locked: bool, slip_percent, locked_time_ms):
        w = self.wheels.index(wheel)
        aid = encode_lock(self.tables, self.state, w, bool(locked), self._float(slip_percent),
                          float(locked_time_ms), self._row)
        return self._message(MSG_LOCK, w, aid, t)

    def diag(self, wheel, t, model: dict, fault_code: int):
        w = self.wheels.index(wheel)
        values = np.array([self._float(model.get(name)) for name in DIAG_FIELDS])
        aid = encode_diag(self.tables, self.state, w, values, float(fault_code), self._row)
        return self._message(MSG_DIAG, w, aid, t)

    def status(self, t, uptime_s, faults: dict, received, rejected, lost, bus_load_percent):
        f = np.array([faults.get(w, 3) for w in self.wheels], np.int64)
        aid = encode_status(self.tables, self.state, float(uptime_s), f, float(received), float(rejected),
                            float(lost), float(bus_load_percent), self._row)
        return self._message(MSG_STATUS, 0, aid, t)
