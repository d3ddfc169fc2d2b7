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

from ..codec import QUALITY_DEGRADED, QUALITY_INVALID, QUALITY_VALID, WHEELS, load_dbc
from ._jit import njit_noalloc as njit
from ._jit import njit_noalloc_inline as njit_inline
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
D_LEARN_STATE = D_FAULT_CODE + 1                # optional: a DBC without it (before issue 13) sends without it
OPTIONAL_SIGNALS = {"WHEEL_DIAG": ("LearnState",),                       # a DBC from before them sends without
                    "GATEWAY_STATUS": ("ForeignSender", "RecordingFailing")}
ST_UPTIME, ST_RECEIVED, ST_REJECTED, ST_LOST, ST_BUS_LOAD, ST_FOREIGN, ST_RECORDING, ST_FAULT = range(8)  # + wheel
SLOT_NAMES = (("Speed", "LinearSpeed", "Quality", "Counter"), ("Accel", "Quality", "Counter"),
              ("Locked", "Slip", "LockedTime", "Counter"), DIAG_FIELDS + ("FaultCode", "LearnState"),
              ("Uptime", "FramesReceived", "FramesRejected", "FramesLost", "BusLoad", "ForeignSender",
               "RecordingFailing"))   # + Fault<W> per wheel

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
    n_signals: np.ndarray  # int64 (N_MSG,): signal slots in use
    sig_i: np.ndarray      # int64 (N_MSG, n_wheels, slots, 6): start, length, big-endian, signed, has NA, NA raw
    sig_f: np.ndarray      # float64 (N_MSG, n_wheels, slots, 4): scale, offset, minimum, maximum


class EncoderState(NamedTuple):
    rolling: np.ndarray    # int64 (3, n_wheels): last counter sent, -1 before the first frame
    saturated: np.ndarray  # int64 (n_wheels, len(SAT_NAMES))
    raws: np.ndarray       # int64 (slots,): scratch, the raw values of the frame being packed


# ================================================================ bit packing
@njit_inline
def scaled_to_raw(value, scale, offset):
    """cantools' numeric_scaled_to_raw of an integer signal: round((value - offset) / scale), ties to even."""
    return np.int64(np.rint((value - offset) / scale))


@njit_inline
def _byte_of(v, e):
    """Bits e .. e+7 of ``v`` (e may be negative: the byte starts below the value's bit 0)."""
    if e >= 0:
        return (v >> e) & 0xFF
    return ((v & 0xFF) << -e) & 0xFF


@njit_inline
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


@njit_inline
def _pack(etab, k, w, raws, data_row):
    """The payload of message kind ``k`` of wheel ``w`` from the raw value of each signal slot; its id."""
    for j in range(data_row.shape[0]):
        data_row[j] = 0                                  # padding=False: unused bits are 0
    for slot in range(etab.n_signals[k]):
        s = etab.sig_i[k, w, slot]
        encode_signal_raw(data_row, s[E_START], s[E_LENGTH], s[E_BIG] != 0, raws[slot])
    return etab.ids[k, w]


@njit_inline
def _raw(etab, k, w, slot, value):
    f = etab.sig_f[k, w, slot]
    return scaled_to_raw(value, f[E_SCALE], f[E_OFFSET])


@njit_inline
def _saturated_raw(etab, es, k, w, slot, sat, value, whole):
    """OutputEncoder._value, as a raw: (raw, clipped or missing, NotAvailable); ``whole`` rounds the value first."""
    f = etab.sig_f[k, w, slot]
    bad = True
    if not np.isfinite(value):
        if etab.sig_i[k, w, slot, E_HAS_NA] != 0:
            return etab.sig_i[k, w, slot, E_NA_RAW], True, True
        v = f[E_MIN]
    elif value < f[E_MIN] or value > f[E_MAX]:
        es.saturated[w, sat] += 1
        v = f[E_MIN] if value < f[E_MIN] else f[E_MAX]
    else:
        v = value
        bad = False
    if whole:
        v = np.rint(v)
    return scaled_to_raw(v, f[E_SCALE], f[E_OFFSET]), bad, False


@njit_inline
def _clamped_raw(etab, k, w, slot, value):
    """int(value) clamped into the signal's range, as a raw (a NaN count reads as the minimum)."""
    f = etab.sig_f[k, w, slot]
    v = f[E_MIN] if value != value else min(f[E_MAX], max(f[E_MIN], np.trunc(value)))
    return scaled_to_raw(v, f[E_SCALE], f[E_OFFSET])


@njit_inline
def _next_counter(etab, es, roll, k, w, slot):
    c = (es.rolling[roll, w] + 1) & ((np.int64(1) << etab.sig_i[k, w, slot, E_LENGTH]) - 1)
    es.rolling[roll, w] = c
    return c


# ================================================================ the frames
@njit
def encode_speed(etab, es, w, speed, radius, quality, data_row):
    """WHEEL_SPEED_<w>; returns (arbitration id, the Quality sent)."""
    r = es.raws
    raw, bad1, na1 = _saturated_raw(etab, es, MSG_SPEED, w, S_SPEED, SAT_SPEED, speed, False)
    r[S_SPEED] = raw
    lin = radius * abs(speed) if np.isfinite(speed) else np.nan
    raw, bad2, _ = _saturated_raw(etab, es, MSG_SPEED, w, S_LINEAR_SPEED, SAT_LINEAR_SPEED, lin, False)
    r[S_LINEAR_SPEED] = raw
    q = quality
    if (bad1 or bad2) and quality == QUALITY_VALID:
        q = QUALITY_DEGRADED
    if na1 and q < QUALITY_INVALID:
        q = QUALITY_INVALID
    r[S_QUALITY] = _raw(etab, MSG_SPEED, w, S_QUALITY, float(q))
    r[S_COUNTER] = _next_counter(etab, es, ROLL_SPEED, MSG_SPEED, w, S_COUNTER)
    return _pack(etab, MSG_SPEED, w, r, data_row), q


@njit_inline
def accel_quality(bad, na, quality):
    """Quality of WHEEL_ACCEL: DEGRADED for a clipped/missing valid value, INVALID when NotAvailable."""
    q = QUALITY_DEGRADED if bad and quality == QUALITY_VALID else quality
    if na and q < QUALITY_INVALID:
        q = QUALITY_INVALID
    return q


@njit
def encode_accel(etab, es, w, accel, quality, data_row):
    """WHEEL_ACCEL_<w> (its Quality: ``accel_quality``); returns the arbitration id."""
    r = es.raws
    raw, bad, na = _saturated_raw(etab, es, MSG_ACCEL, w, A_ACCEL, SAT_ACCEL, accel, False)
    r[A_ACCEL] = raw
    r[A_QUALITY] = _raw(etab, MSG_ACCEL, w, A_QUALITY, float(accel_quality(bad, na, quality)))
    r[A_COUNTER] = _next_counter(etab, es, ROLL_ACCEL, MSG_ACCEL, w, A_COUNTER)
    return _pack(etab, MSG_ACCEL, w, r, data_row)


@njit
def encode_lock(etab, es, w, locked, slip_percent, locked_time_ms, data_row):
    """WHEEL_LOCK_<w>; returns the arbitration id."""
    r = es.raws
    r[L_LOCKED] = 1 if locked else 0
    raw, _, _ = _saturated_raw(etab, es, MSG_LOCK, w, L_SLIP, SAT_SLIP, slip_percent, True)  # whole percent
    r[L_SLIP] = raw
    r[L_LOCKED_TIME] = _clamped_raw(etab, MSG_LOCK, w, L_LOCKED_TIME, float(locked_time_ms))
    r[L_COUNTER] = _next_counter(etab, es, ROLL_LOCK, MSG_LOCK, w, L_COUNTER)
    return _pack(etab, MSG_LOCK, w, r, data_row)


@njit
def encode_diag(etab, es, w, model, fault_code, learn_state, data_row):
    """WHEEL_DIAG_<w> from ``model`` (float64, DIAG_FIELDS order, NaN = missing) and the online calibration's
    ``learn_state`` (0 off, 1 learning, 2 applied, 3 withdrawn); returns the arbitration id."""
    r = es.raws
    for j in range(len(DIAG_FIELDS)):
        raw, _, _ = _saturated_raw(etab, es, MSG_DIAG, w, j, SAT_DIAG + j, model[j], False)
        r[j] = raw
    r[D_FAULT_CODE] = _clamped_raw(etab, MSG_DIAG, w, D_FAULT_CODE, float(fault_code))
    r[D_LEARN_STATE] = _clamped_raw(etab, MSG_DIAG, w, D_LEARN_STATE, float(learn_state))
    return _pack(etab, MSG_DIAG, w, r, data_row)


@njit
def encode_status(etab, es, uptime_s, faults, received, rejected, lost, bus_load_percent, foreign, recording_failing,
                  data_row):
    """GATEWAY_STATUS (``faults``: fault class per wheel, 3 for an unconfigured one; ``foreign``: a frame with one
    of the gateway's output ids came from another node in the period; ``recording_failing``: --record cannot
    write); returns the arbitration id."""
    r = es.raws
    r[ST_FOREIGN] = _clamped_raw(etab, MSG_STATUS, 0, ST_FOREIGN, 1.0 if foreign else 0.0)
    r[ST_RECORDING] = _clamped_raw(etab, MSG_STATUS, 0, ST_RECORDING, 1.0 if recording_failing else 0.0)
    r[ST_UPTIME] = _clamped_raw(etab, MSG_STATUS, 0, ST_UPTIME, float(uptime_s))
    r[ST_RECEIVED] = _clamped_raw(etab, MSG_STATUS, 0, ST_RECEIVED, float(received))
    r[ST_REJECTED] = _clamped_raw(etab, MSG_STATUS, 0, ST_REJECTED, float(rejected))
    r[ST_LOST] = _clamped_raw(etab, MSG_STATUS, 0, ST_LOST, float(lost))
    f = etab.sig_f[MSG_STATUS, 0, ST_BUS_LOAD]
    load = np.rint(bus_load_percent / f[E_SCALE]) * f[E_SCALE]             # the signal's resolution
    load = min(f[E_MAX], max(f[E_MIN], load)) if np.isfinite(load) else f[E_MIN]
    r[ST_BUS_LOAD] = _raw(etab, MSG_STATUS, 0, ST_BUS_LOAD, load)
    for w in range(etab.ids.shape[1]):
        r[ST_FAULT + w] = _raw(etab, MSG_STATUS, 0, ST_FAULT + w, float(faults[w]))
    return _pack(etab, MSG_STATUS, 0, r, data_row)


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
                    if sname in OPTIONAL_SIGNALS.get(base, ()):
                        continue             # length 0 (the zeroed row): packs nothing, range [0, 0]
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
    n_signals = np.array([len(names) for names in SLOT_NAMES[:MSG_STATUS]] + [len(SLOT_NAMES[MSG_STATUS]) + nw],
                         np.int64)
    return EncoderTables(ids, lengths, n_signals, sig_i, sig_f)


def new_state(tables: EncoderTables) -> EncoderState:
    nw = tables.ids.shape[1]
    return EncoderState(np.full((3, nw), -1, np.int64), np.zeros((nw, len(SAT_NAMES)), np.int64),
                        np.zeros(tables.sig_i.shape[2], np.int64))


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

    def diag(self, wheel, t, model: dict, fault_code: int, learn_state: int = 0):
        w = self.wheels.index(wheel)
        values = np.array([self._float(model.get(name)) for name in DIAG_FIELDS])
        aid = encode_diag(self.tables, self.state, w, values, float(fault_code), int(learn_state), self._row)
        return self._message(MSG_DIAG, w, aid, t)

    def status(self, t, uptime_s, faults: dict, received, rejected, lost, bus_load_percent, foreign=False,
               recording_failing=False):
        f = np.array([faults.get(w, 3) for w in self.wheels], np.int64)
        aid = encode_status(self.tables, self.state, float(uptime_s), f, float(received), float(rejected),
                            float(lost), float(bus_load_percent), bool(foreign), bool(recording_failing), self._row)
        return self._message(MSG_STATUS, 0, aid, t)
