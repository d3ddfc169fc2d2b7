"""The engine's input stage: classify a frame, bit-decode it from tables, unwrap its counters and time stamps.

A compiled port of ``gateway.codec.InputDecoder`` (every rule, reject reason and counter of it).
cantools stays the one reader of the DBC: ``build_decoder`` turns its ``Signal`` objects into integer and
float tables (start bit, length, byte order, signedness, scale, offset) and an id -> (kind, wheel) map over
the 11-bit identifier space; the njit ``decode_frame`` works on those tables and on state arrays only, so
the layout of the DBC is data, not code.

Bit numbering is cantools': a little-endian (Intel) signal occupies bits ``start ..`` of the payload read as
one little-endian integer; a big-endian (Motorola) signal's ``start`` is its most significant bit in the
"sawtooth" numbering, i.e. network bit ``8*(start//8) + 7 - start%8`` counted from the MSB of byte 0.

Counters of one decoder (``counts``): the frames rejected, by reason code (``REJECT_REASONS``, the two the
core adds included), then accepted / ignored / lost frames and the flagged oddities (``FLAGGED_NAMES``).
"""
from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import numpy as np

from ..codec import (INPUT_ID_BASE, INPUT_ID_MASK, RESYNC_AFTER, SILENCE_RESYNC, SINCOS_RATE, WHEELS,
                     EncoderFrame, RefSpeedFrame, Rejected, SinCosFrame, load_dbc)
from ._jit import njit_noalloc as njit
from ._jit import njit_noalloc_inline as njit_inline

# ---------------------------------------------------------------- frame flags (the ``flags`` argument)
FLAG_EXTENDED = 1
FLAG_REMOTE = 2
FLAG_ERROR = 4
FLAG_FD = 8
FLAG_TX = 16     # the gateway's own frame (a record's "T" line, an interface looping its sends back): not foreign

# ---------------------------------------------------------------- kind codes returned by decode_frame
IGNORED = 0      # a foreign frame outside the gateway's input range
REJECTED = 1     # rec[REC_REASON] = reason code, rec[REC_REJECT_WHEEL] = wheel or -1
SINCOS = 2
ENC = 3
REF = 4
FOREIGN = 5      # a data frame with one of the gateway's own output ids, sent by another node (also counted ignored)

# ---------------------------------------------------------------- reject reason codes
REJECT_REASONS = ("error_frame", "extended_id", "remote_frame", "fd_frame", "wrong_dlc", "bad_timestamp",
                  "unknown_input_id", "odd_counter", "duplicate", "reordered",
                  # the two the core adds once it knows the configuration (counted in the same array)
                  "unconfigured_wheel", "unconfigured_sensor")
R_ERROR_FRAME, R_EXTENDED_ID, R_REMOTE_FRAME, R_FD_FRAME, R_WRONG_DLC, R_BAD_TIMESTAMP, R_UNKNOWN_INPUT_ID, \
    R_ODD_COUNTER, R_DUPLICATE, R_REORDERED, R_UNCONFIGURED_WHEEL, R_UNCONFIGURED_SENSOR = range(len(REJECT_REASONS))
FLAGGED_NAMES = ("status_reserved_bits", "ecu_restart")

# ---------------------------------------------------------------- counters (int64 array of N_COUNTS)
C_ACCEPTED = len(REJECT_REASONS)
C_IGNORED = C_ACCEPTED + 1
C_LOST = C_ACCEPTED + 2            # input frames inferred lost from counter gaps
C_FLAG_STATUS_RESERVED = C_ACCEPTED + 3
C_FLAG_ECU_RESTART = C_ACCEPTED + 4
C_FOREIGN = C_ACCEPTED + 5         # frames with the gateway's own output ids from another node
C_OUT_OF_SEQUENCE = C_ACCEPTED + 6  # frames of an input stream one ECU cannot have sent (second-sender evidence)
C_SECOND_SENDER = C_ACCEPTED + 7    # of those, the frames at which the detector said "two senders on this id"
N_COUNTS = C_ACCEPTED + 8

# ---------------------------------------------------------------- slots of ``rec`` (float64, REC_SIZE)
REC_REASON, REC_REJECT_WHEEL = 0, 1                      # REJECTED
REC_WHEEL = 0                                            # SINCOS and ENC
REC_INDEX, REC_SIN0, REC_COS0, REC_SIN1, REC_COS1, REC_STATUS, REC_GAP, REC_RESYNC = range(1, 9)   # SINCOS
REC_EDGE_COUNT, REC_LAST_EDGE_TIME, REC_FRAME_TIME, REC_ENC_GAP, REC_ENC_RESYNC = range(1, 6)      # ENC
REC_REF_SPEED, REC_REF_COUNTER = 0, 1                    # REF: speed m/s (NaN = not available), counter
REC_FOREIGN_ID = 0                                       # FOREIGN: the arbitration id
REC_SECOND = 9       # SINCOS, ENC and their rejects (wheel >= 0): 1.0 when the second-sender detector fired
REC_SIZE = 10

# ---------------------------------------------------------------- the id map: ids[arb_id, ID_KIND / ID_WHEEL]
ID_OUTSIDE, ID_UNKNOWN, ID_SINCOS, ID_ENC, ID_REF, ID_OWN = -1, 0, 1, 2, 3, 4    # ID_OWN: a gateway output
OWN_OUTPUTS = ("WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG")            # _<W>, and GATEWAY_STATUS
ID_KIND, ID_WHEEL = 0, 1
ID_SPACE = 0x800                   # the 11-bit identifier space

# ---------------------------------------------------------------- signal table rows and columns
SC_COUNTER, SC_SIN0, SC_COS0, SC_SIN1, SC_COS1, SC_STATUS = range(6)     # row w*WHEEL_ROWS + slot
ENC_EDGE_COUNT, ENC_LAST_EDGE_TIME, ENC_FRAME_TIME = 6, 7, 8             # row w*WHEEL_ROWS + slot
WHEEL_ROWS = 9
REF_SPEED, REF_COUNTER = 0, 1                                            # row n_wheels*WHEEL_ROWS + slot
SIG_START, SIG_LENGTH, SIG_BIG, SIG_SIGNED, SIG_HAS_NA, SIG_NA_RAW = range(6)    # sig_i columns
SIG_SCALE, SIG_OFFSET = 0, 1                                                     # sig_f columns

SINCOS_SIGNALS = ("Counter", "Sin0", "Cos0", "Sin1", "Cos1", "Status")
ENC_SIGNALS = ("EdgeCount", "LastEdgeTime", "FrameTime")
REF_SIGNALS = ("RefSpeed", "Counter")
FRAME_BYTES = 8                    # classic CAN: every input frame carries 8 bytes
SINCOS_STEP = 2                    # samples per Sin-Cos frame: the counter advances by 2
SINCOS_STATUS_BITS = 0x03          # Status bits the ICD defines; others are flagged, the frame still used
ENC_CLOCK_HZ = 1e6                 # the tone-wheel ECU's free-running counter
ENC_TICK_S = 1e-6                  # one tick of it, s
ENC_PERIOD_US = 5000.0             # ENC frames every 5 ms (gap counting)
MAX_SIGNAL_BITS = 62               # raw values and their sign handling stay inside int64

# ---------------------------------------------------------------- state (st_i int64, st_f float64, (n_wheels + 1, .))
ST_SC_VALID, ST_SC_INDEX, ST_SC_BACK, ST_ENC_VALID, ST_ENC_FRAME_US, ST_ENC_COUNT, ST_ENC_BACK = range(7)
ST_SC_WORD, ST_ENC_WORD, ST_ENC_LAST_US, ST_SC_ODD, ST_ENC_ODD = range(7, 12)   # second-sender detector
ST_SC_T, ST_ENC_T, ST_SC_ODD_T, ST_ENC_ODD_T = range(4)
ST_REF_VALID, ST_REF_COUNTER = 0, 1        # in row n_wheels
ST_REF_T = 0                               # in row n_wheels
ST_I_COLS, ST_F_COLS = 12, 4

# ---------------------------------------------------------------- second sender on one input id
#: Frames one ECU cannot have sent after the last accepted one: a counter / FrameTime behind it
#: (reordered), the same counter with another payload, an odd Sin-Cos counter, an edge count or edge
#: time of the tone wheel going back. A lost frame (a gap) is never one: it only moves forward. One
#: ECU's glitch or restart gives at most RESYNC_AFTER - 1 of them in a row; two ECUs interleaved on one
#: id give one every other frame. SECOND_SENDER_RUN of them, each within SECOND_SENDER_WINDOW of the
#: previous, say "two senders": the wheel step then holds that sensor faulted (Fault.SECOND_SENDER).
SECOND_SENDER_RUN = 4
SECOND_SENDER_WINDOW = 0.05   # s


# ================================================================ bit extraction
@njit_inline
def payload_words(data_row):
    """The first 8 bytes as one little-endian and one big-endian 64-bit integer (int64, wrapping)."""
    le = np.int64(0)
    be = np.int64(0)
    for k in range(FRAME_BYTES):
        b = np.int64(data_row[k])
        le |= b << (8 * k)
        be |= b << (8 * (FRAME_BYTES - 1 - k))
    return le, be


@njit_inline
def raw_from_words(le, be, start, length, big_endian, signed):
    """cantools' raw integer of one signal from the payload words (``payload_words``)."""
    if big_endian:
        network = 8 * (start // 8) + 7 - start % 8
        raw = (be >> (64 - network - length)) & ((np.int64(1) << length) - 1)
    else:
        raw = (le >> start) & ((np.int64(1) << length) - 1)
    if signed and raw >= (np.int64(1) << (length - 1)):
        raw -= np.int64(1) << length
    return raw


@njit
def decode_signal_raw(data_row, start, length, big_endian, signed):
    """Raw integer of any Intel/Motorola signal of a classic 8-byte frame, as cantools decodes it (scaling=False)."""
    le, be = payload_words(data_row)
    return raw_from_words(le, be, start, length, big_endian, signed)


@njit_inline
def _raw(sig_i, row, le, be):
    return raw_from_words(le, be, sig_i[row, SIG_START], sig_i[row, SIG_LENGTH], sig_i[row, SIG_BIG] != 0,
                          sig_i[row, SIG_SIGNED] != 0)


@njit_inline
def nearest_congruent(raw, modulus, expected):
    """The integer congruent to ``raw`` modulo ``modulus`` nearest to ``expected`` (ties to even, like round)."""
    return raw + modulus * np.int64(np.rint((expected - raw) / modulus))


# ================================================================ the stage
@njit_inline
def _reject(counts, rec, reason, wheel):
    counts[reason] += 1
    rec[REC_REASON] = reason
    rec[REC_REJECT_WHEEL] = wheel
    return REJECTED


@njit
def decode_frame(ids, sig_i, sig_f, st_i, st_f, counts, t, arb_id, flags, dlc, dlen, data_row, rec):
    """Decode one frame (arrival time ``t``): returns IGNORED, REJECTED, SINCOS, ENC or REF, fields in ``rec``.

    The order of the checks is ``codec.InputDecoder.decode``'s, so a frame wrong in two ways gets its reason."""
    if flags & FLAG_ERROR:
        return _reject(counts, rec, R_ERROR_FRAME, -1)
    id_kind = ids[arb_id & (ID_SPACE - 1), ID_KIND]
    in_range = id_kind != ID_OUTSIDE and id_kind != ID_OWN     # the mask test looks at bits 4-10 only
    if flags & FLAG_EXTENDED:
        # an extended id never belongs to the gateway; count those that alias its range
        if 0 <= arb_id < ID_SPACE and in_range:
            return _reject(counts, rec, R_EXTENDED_ID, -1)
        counts[C_IGNORED] += 1
        return IGNORED
    if not in_range:
        counts[C_IGNORED] += 1
        if id_kind == ID_OWN and (flags & (FLAG_TX | FLAG_REMOTE)) == 0:
            # one of the gateway's own output ids, and not its own frame: another node sends it
            counts[C_FOREIGN] += 1
            rec[REC_FOREIGN_ID] = arb_id
            return FOREIGN
        return IGNORED
    if flags & FLAG_REMOTE:
        return _reject(counts, rec, R_REMOTE_FRAME, -1)
    if flags & FLAG_FD:
        return _reject(counts, rec, R_FD_FRAME, -1)
    if dlc != FRAME_BYTES or dlen != FRAME_BYTES:
        return _reject(counts, rec, R_WRONG_DLC, -1)
    if not np.isfinite(t):
        return _reject(counts, rec, R_BAD_TIMESTAMP, -1)
    kind = ids[arb_id, ID_KIND] if 0 <= arb_id < ID_SPACE else ID_UNKNOWN
    if kind == ID_SINCOS:
        return _decode_sincos(sig_i, sig_f, st_i, st_f, counts, ids[arb_id, ID_WHEEL], t, data_row, rec)
    if kind == ID_ENC:
        return _decode_enc(sig_i, st_i, st_f, counts, ids[arb_id, ID_WHEEL], t, data_row, rec)
    if kind == ID_REF:
        return _decode_ref(sig_i, sig_f, st_i, st_f, counts, t, data_row, rec)
    return _reject(counts, rec, R_UNKNOWN_INPUT_ID, -1)


# outcomes of unwrapping an ECU counter against the last accepted frame
U_FIRST, U_AHEAD, U_RESYNC, U_DUPLICATE, U_REORDERED = range(5)


@njit_inline
def _unwrap(st_i, st_f, counts, w, valid_col, value_col, back_col, t_col, raw, modulus, rate, t):
    """(unwrapped value, outcome) of a counter ``raw`` (mod ``modulus``, advancing ``rate`` per second).

    Beyond SILENCE_RESYNC of quiet the raw value starts a new epoch; a value not ahead of the last is a
    duplicate / reordered frame, unless RESYNC_AFTER of them in a row say the ECU restarted (a new epoch too)."""
    if st_i[w, valid_col] == 0:
        return raw, U_FIRST
    if t - st_f[w, t_col] > SILENCE_RESYNC:
        return raw, U_RESYNC
    last = st_i[w, value_col]
    value = nearest_congruent(raw, modulus, last + max(0.0, t - st_f[w, t_col]) * rate)
    if value > last:
        return value, U_AHEAD
    st_i[w, back_col] += 1
    if st_i[w, back_col] < RESYNC_AFTER:
        return value, U_DUPLICATE if value == last else U_REORDERED
    counts[C_FLAG_ECU_RESTART] += 1   # the frame is accepted: it opens the ECU's new epoch
    return raw, U_RESYNC


@njit_inline
def _out_of_sequence(st_i, st_f, counts, rec, w, run_col, t_col, t):
    """One frame of wheel ``w``'s stream that its one ECU cannot have sent: the second-sender detector's
    evidence (SECOND_SENDER_RUN of them close together fire it: ``rec[REC_SECOND]`` = 1)."""
    counts[C_OUT_OF_SEQUENCE] += 1
    if st_i[w, run_col] > 0 and t - st_f[w, t_col] <= SECOND_SENDER_WINDOW:
        st_i[w, run_col] += 1
    else:
        st_i[w, run_col] = 1
    st_f[w, t_col] = t
    if st_i[w, run_col] >= SECOND_SENDER_RUN:
        counts[C_SECOND_SENDER] += 1
        rec[REC_SECOND] = 1.0


@njit_inline
def _decode_sincos(sig_i, sig_f, st_i, st_f, counts, w, t, data_row, rec):
    le, be = payload_words(data_row)
    base = w * WHEEL_ROWS
    rec[REC_SECOND] = 0.0
    raw = _raw(sig_i, base + SC_COUNTER, le, be)
    if raw & 1:
        _out_of_sequence(st_i, st_f, counts, rec, w, ST_SC_ODD, ST_SC_ODD_T, t)
        return _reject(counts, rec, R_ODD_COUNTER, w)
    modulus = np.int64(1) << sig_i[base + SC_COUNTER, SIG_LENGTH]
    index, how = _unwrap(st_i, st_f, counts, w, ST_SC_VALID, ST_SC_INDEX, ST_SC_BACK, ST_SC_T, raw, modulus,
                         SINCOS_RATE, t)
    if how == U_DUPLICATE or how == U_REORDERED:
        if how == U_REORDERED or le != st_i[w, ST_SC_WORD]:     # a true duplicate repeats the payload too
            _out_of_sequence(st_i, st_f, counts, rec, w, ST_SC_ODD, ST_SC_ODD_T, t)
        return _reject(counts, rec, R_DUPLICATE if how == U_DUPLICATE else R_REORDERED, w)
    gap = index - st_i[w, ST_SC_INDEX] - SINCOS_STEP if how == U_AHEAD else 0
    st_i[w, ST_SC_VALID] = 1
    st_i[w, ST_SC_INDEX] = index
    st_i[w, ST_SC_BACK] = 0
    st_i[w, ST_SC_WORD] = le
    st_f[w, ST_SC_T] = t
    status = _raw(sig_i, base + SC_STATUS, le, be)
    if status & ~SINCOS_STATUS_BITS:
        counts[C_FLAG_STATUS_RESERVED] += 1
    if gap:
        counts[C_LOST] += gap // SINCOS_STEP
    counts[C_ACCEPTED] += 1
    k = sig_f[base + SC_SIN0, SIG_SCALE]       # one scaling, zero offset for all four (build_decoder checks)
    rec[REC_WHEEL] = w
    rec[REC_INDEX] = index
    rec[REC_SIN0] = _raw(sig_i, base + SC_SIN0, le, be) * k
    rec[REC_COS0] = _raw(sig_i, base + SC_COS0, le, be) * k
    rec[REC_SIN1] = _raw(sig_i, base + SC_SIN1, le, be) * k
    rec[REC_COS1] = _raw(sig_i, base + SC_COS1, le, be) * k
    rec[REC_STATUS] = status
    rec[REC_GAP] = gap
    rec[REC_RESYNC] = 1.0 if how == U_RESYNC else 0.0
    return SINCOS


@njit_inline
def _decode_enc(sig_i, st_i, st_f, counts, w, t, data_row, rec):
    le, be = payload_words(data_row)
    base = w * WHEEL_ROWS
    rec[REC_SECOND] = 0.0
    frame_raw = _raw(sig_i, base + ENC_FRAME_TIME, le, be)
    last_raw = _raw(sig_i, base + ENC_LAST_EDGE_TIME, le, be)
    count_raw = _raw(sig_i, base + ENC_EDGE_COUNT, le, be)
    time_modulus = np.int64(1) << sig_i[base + ENC_FRAME_TIME, SIG_LENGTH]
    count_modulus = np.int64(1) << sig_i[base + ENC_EDGE_COUNT, SIG_LENGTH]
    frame_us, how = _unwrap(st_i, st_f, counts, w, ST_ENC_VALID, ST_ENC_FRAME_US, ST_ENC_BACK, ST_ENC_T, frame_raw,
                            time_modulus, ENC_CLOCK_HZ, t)
    if how == U_DUPLICATE or how == U_REORDERED:
        if how == U_REORDERED or le != st_i[w, ST_ENC_WORD]:    # a true duplicate repeats the payload too
            _out_of_sequence(st_i, st_f, counts, rec, w, ST_ENC_ODD, ST_ENC_ODD_T, t)
        return _reject(counts, rec, R_DUPLICATE if how == U_DUPLICATE else R_REORDERED, w)
    count = count_raw
    gap = 0
    last_us = frame_us - (frame_raw - last_raw) % time_modulus
    if how == U_AHEAD:
        step = (count_raw - st_i[w, ST_ENC_COUNT]) % count_modulus
        count = st_i[w, ST_ENC_COUNT] + step   # edges never go back
        gap = max(0, np.int64(np.rint((frame_us - st_i[w, ST_ENC_FRAME_US]) / ENC_PERIOD_US)) - 1)
        if step >= count_modulus // 2 or last_us < st_i[w, ST_ENC_LAST_US]:
            # the edge count or the newest edge's time went back: not one tone wheel's ECU (the wheel step
            # judges the frame itself: IMPLAUSIBLE_ENCODER)
            _out_of_sequence(st_i, st_f, counts, rec, w, ST_ENC_ODD, ST_ENC_ODD_T, t)
    st_i[w, ST_ENC_VALID] = 1
    st_i[w, ST_ENC_FRAME_US] = frame_us
    st_i[w, ST_ENC_COUNT] = count
    st_i[w, ST_ENC_BACK] = 0
    st_i[w, ST_ENC_WORD] = le
    st_i[w, ST_ENC_LAST_US] = last_us
    st_f[w, ST_ENC_T] = t
    if gap:
        counts[C_LOST] += gap
    counts[C_ACCEPTED] += 1
    rec[REC_WHEEL] = w
    rec[REC_EDGE_COUNT] = count
    rec[REC_LAST_EDGE_TIME] = last_us * ENC_TICK_S
    rec[REC_FRAME_TIME] = frame_us * ENC_TICK_S
    rec[REC_ENC_GAP] = gap
    rec[REC_ENC_RESYNC] = 1.0 if how == U_RESYNC else 0.0
    return ENC


@njit_inline
def _decode_ref(sig_i, sig_f, st_i, st_f, counts, t, data_row, rec):
    le, be = payload_words(data_row)
    r = st_i.shape[0] - 1
    base = r * WHEEL_ROWS
    counter = _raw(sig_i, base + REF_COUNTER, le, be)
    modulus = np.int64(1) << sig_i[base + REF_COUNTER, SIG_LENGTH]
    if st_i[r, ST_REF_VALID] != 0 and t - st_f[r, ST_REF_T] <= SILENCE_RESYNC:
        step = (counter - st_i[r, ST_REF_COUNTER]) % modulus
        if step == 0:
            return _reject(counts, rec, R_DUPLICATE, -1)
        if step < modulus // 2:                 # a larger step is a counter that went back, not frames lost
            counts[C_LOST] += step - 1
    st_i[r, ST_REF_VALID] = 1
    st_i[r, ST_REF_COUNTER] = counter
    st_f[r, ST_REF_T] = t
    counts[C_ACCEPTED] += 1
    raw = _raw(sig_i, base + REF_SPEED, le, be)
    if sig_i[base + REF_SPEED, SIG_HAS_NA] != 0 and raw == sig_i[base + REF_SPEED, SIG_NA_RAW]:
        rec[REC_REF_SPEED] = np.nan
    else:
        rec[REC_REF_SPEED] = raw * sig_f[base + REF_SPEED, SIG_SCALE] + sig_f[base + REF_SPEED, SIG_OFFSET]
    rec[REC_REF_COUNTER] = counter
    return REF


@njit
def reset_wheel(st_i, st_f, w):
    """Forget wheel ``w``'s unwrap history (its next frame starts afresh, like a first frame)."""
    st_i[w, :] = 0
    st_f[w, :] = 0.0


@njit
def decode_frames(ids, sig_i, sig_f, st_i, st_f, counts, ts, arb_id, flags, dlc, dlen, data, kinds, recs):
    """decode_frame over a chunk of frames (rows of the columns), kind codes into ``kinds``, fields into ``recs``."""
    for n in range(ts.shape[0]):
        kinds[n] = decode_frame(ids, sig_i, sig_f, st_i, st_f, counts, ts[n], arb_id[n], flags[n], dlc[n],
                                dlen[n], data[n], recs[n])


# ================================================================ tables from cantools
class DecoderTables(NamedTuple):
    ids: np.ndarray        # int64 (ID_SPACE, 2): kind code, wheel
    sig_i: np.ndarray      # int64 (rows, 6): start, length, big-endian, signed, has NotAvailable, its raw
    sig_f: np.ndarray      # float64 (rows, 2): scale, offset
    wheels: tuple


def signal_row(sig, owner: str = "") -> tuple[list[int], list[float]]:
    """One signal's table entries; ValueError naming it (``owner.signal``) for a layout the compiled codec
    cannot handle."""
    where = f"{owner}.{sig.name}" if owner else sig.name
    if sig.conversion.is_float:
        raise ValueError(f"signal {where}: IEEE float signals are not supported by the compiled codec")
    if not 1 <= sig.length <= MAX_SIGNAL_BITS:
        raise ValueError(f"signal {where}: length {sig.length} bits, the compiled codec handles 1..{MAX_SIGNAL_BITS}")
    big = sig.byte_order == "big_endian"
    first = 8 * (sig.start // 8) + 7 - sig.start % 8 if big else sig.start
    if first + sig.length > 8 * FRAME_BYTES:
        raise ValueError(f"signal {where}: outside the {FRAME_BYTES}-byte payload")
    na = [int(k) for k, v in (sig.choices or {}).items() if str(v) == "NotAvailable"]
    return ([sig.start, sig.length, int(big), int(bool(sig.is_signed)), int(bool(na)), na[0] if na else 0],
            [float(sig.scale), float(sig.offset)])


def _message(db, name):
    try:
        m = db.get_message_by_name(name)
    except KeyError:
        raise ValueError(f"DBC has no message {name}") from None
    if m.is_multiplexed() or m.length != FRAME_BYTES:
        raise ValueError(f"message {name}: the compiled decoder handles plain {FRAME_BYTES}-byte messages only")
    return m


def _signal(m, name):
    try:
        return m.get_signal_by_name(name)
    except KeyError:
        raise ValueError(f"message {m.name} has no signal {name}") from None


def _tick_count(m, name):
    """A counter or clock signal: unwrapped modulo 2**length, so it must be plain unsigned ticks."""
    s = _signal(m, name)
    if s.is_signed or (s.scale, s.offset) != (1, 0):
        raise ValueError(f"{m.name}.{name}: a counter must be unsigned with scale 1, offset 0")
    return s


def build_decoder(db=None, wheels: tuple = WHEELS, id_base: int = INPUT_ID_BASE,
                  id_mask: int = INPUT_ID_MASK) -> DecoderTables:
    """The decoder's tables from cantools' database: SINCOS_<W>, ENC_<W> for every wheel, VEHICLE_REF."""
    db = db or load_dbc()
    nw = len(wheels)
    rows_i = [[0] * 6 for _ in range((nw + 1) * WHEEL_ROWS)]
    rows_f = [[1.0, 0.0] for _ in range((nw + 1) * WHEEL_ROWS)]
    ids = np.full((ID_SPACE, 2), (ID_OUTSIDE, -1), np.int64)
    space = np.arange(ID_SPACE)
    ids[(space & id_mask) == id_base, ID_KIND] = ID_UNKNOWN

    def place(m, kind, wheel):
        if not (0 <= m.frame_id < ID_SPACE and not m.is_extended_frame and (m.frame_id & id_mask) == id_base):
            raise ValueError(f"message {m.name}: id 0x{m.frame_id:X} is outside the input range "
                             f"0x{id_base:03X}/0x{id_mask:03X}")
        ids[m.frame_id] = (kind, wheel)

    def fill(row, sig, owner):
        rows_i[row], rows_f[row] = signal_row(sig, owner)

    for w, wheel in enumerate(wheels):
        m = _message(db, f"SINCOS_{wheel}")
        place(m, ID_SINCOS, w)
        k = _signal(m, "Sin0")
        if k.offset != 0:
            raise ValueError(f"SINCOS_{wheel}.Sin0: Sin-Cos samples with a non-zero offset are not supported")
        for slot, name in enumerate(SINCOS_SIGNALS):
            s = _tick_count(m, name) if name == "Counter" else _signal(m, name)
            if slot in (SC_SIN0, SC_COS0, SC_SIN1, SC_COS1) and (s.scale, s.offset) != (k.scale, 0):
                raise ValueError(f"SINCOS_{wheel}.{name}: all Sin-Cos samples must share one scaling")
            fill(w * WHEEL_ROWS + slot, s, m.name)
        m = _message(db, f"ENC_{wheel}")
        place(m, ID_ENC, w)
        for slot, name in zip((ENC_EDGE_COUNT, ENC_LAST_EDGE_TIME, ENC_FRAME_TIME), ENC_SIGNALS):
            fill(w * WHEEL_ROWS + slot, _tick_count(m, name), m.name)
        if _signal(m, "LastEdgeTime").length != _signal(m, "FrameTime").length:
            raise ValueError(f"ENC_{wheel}.LastEdgeTime: must count on the FrameTime clock (same length)")
    m = _message(db, "VEHICLE_REF")
    place(m, ID_REF, -1)
    fill(nw * WHEEL_ROWS + REF_SPEED, _signal(m, "RefSpeed"), m.name)
    fill(nw * WHEEL_ROWS + REF_COUNTER, _tick_count(m, "Counter"), m.name)
    for name in [f"{base}_{w}" for base in OWN_OUTPUTS for w in WHEELS] + ["GATEWAY_STATUS"]:
        try:
            out = db.get_message_by_name(name)
        except KeyError:
            continue
        if 0 <= out.frame_id < ID_SPACE and not out.is_extended_frame and ids[out.frame_id, ID_KIND] == ID_OUTSIDE:
            ids[out.frame_id] = (ID_OWN, -1)      # a frame with it from another node: FOREIGN
    return DecoderTables(ids, np.array(rows_i, np.int64), np.array(rows_f, np.float64), tuple(wheels))


class DecoderState(NamedTuple):
    st_i: np.ndarray       # int64 (n_wheels + 1, ST_I_COLS): unwrap state per wheel, REF state in the last row
    st_f: np.ndarray       # float64 (n_wheels + 1, ST_F_COLS): arrival time of the last accepted frame
    counts: np.ndarray     # int64 (N_COUNTS,)


def new_state(n_wheels: int) -> DecoderState:
    return DecoderState(np.zeros((n_wheels + 1, ST_I_COLS), np.int64), np.zeros((n_wheels + 1, ST_F_COLS)),
                        np.zeros(N_COUNTS, np.int64))


def message_flags(msg) -> int:
    return (FLAG_EXTENDED * bool(msg.is_extended_id) | FLAG_REMOTE * bool(msg.is_remote_frame)
            | FLAG_ERROR * bool(msg.is_error_frame) | FLAG_FD * bool(getattr(msg, "is_fd", False))
            | FLAG_TX * (getattr(msg, "is_rx", True) is False))


def rejected_counts(counts, decoder_view: bool = False) -> Counter:
    """The rejects by reason (reasons never seen left out): the frames the engine rejected, as GatewayCore
    counted them; ``decoder_view``: as ``codec.InputDecoder.rejected``, which also counted as "reordered" the
    older-looking frame that, accepted, opened an ECU restart's epoch (one per ``ecu_restart`` flag)."""
    c = Counter({name: int(counts[i]) for i, name in enumerate(REJECT_REASONS) if counts[i]})
    if decoder_view and counts[C_FLAG_ECU_RESTART]:
        c["reordered"] += int(counts[C_FLAG_ECU_RESTART])
    return c


def flagged_counts(counts) -> Counter:
    return Counter({name: int(counts[C_FLAG_STATUS_RESERVED + i]) for i, name in enumerate(FLAGGED_NAMES)
                    if counts[C_FLAG_STATUS_RESERVED + i]})


# ================================================================ convenience for tests and the lead
class Decoder:
    """``codec.InputDecoder``'s interface over the compiled stage: typed frames, ``Rejected`` or None."""

    def __init__(self, db=None, wheels: tuple = WHEELS):
        self.tables = build_decoder(db, wheels)
        self.state = new_state(len(wheels))
        self._rec = np.zeros(REC_SIZE)
        self._row = np.zeros(FRAME_BYTES, np.uint8)

    @property
    def rejected(self) -> Counter:
        return rejected_counts(self.state.counts, decoder_view=True)

    @property
    def flagged(self) -> Counter:
        return flagged_counts(self.state.counts)

    accepted = property(lambda self: int(self.state.counts[C_ACCEPTED]))
    ignored = property(lambda self: int(self.state.counts[C_IGNORED]))
    lost_frames = property(lambda self: int(self.state.counts[C_LOST]))

    def reset_wheel(self, wheel: str) -> None:
        reset_wheel(self.state.st_i, self.state.st_f, self.tables.wheels.index(wheel))

    def decode(self, msg, t: float | None = None):
        data = bytes(msg.data)
        self._row[:] = 0
        self._row[:min(len(data), FRAME_BYTES)] = np.frombuffer(data[:FRAME_BYTES], np.uint8)
        tab, st, rec = self.tables, self.state, self._rec
        kind = decode_frame(tab.ids, tab.sig_i, tab.sig_f, st.st_i, st.st_f, st.counts,
                            float(msg.timestamp if t is None else t), int(msg.arbitration_id), message_flags(msg),
                            int(msg.dlc), len(data), self._row, rec)
        return record_to_frame(kind, rec, float(msg.timestamp if t is None else t), tab.wheels)


def record_to_frame(kind: int, rec, t: float, wheels: tuple):
    """The typed object of ``codec`` for one decoded record."""
    if kind == IGNORED or kind == FOREIGN:
        return None
    if kind == REJECTED:
        w = int(rec[REC_REJECT_WHEEL])
        return Rejected(REJECT_REASONS[int(rec[REC_REASON])], wheels[w] if w >= 0 else None)
    if kind == SINCOS:
        return SinCosFrame(wheels[int(rec[REC_WHEEL])], t, int(rec[REC_INDEX]), float(rec[REC_SIN0]),
                           float(rec[REC_COS0]), float(rec[REC_SIN1]), float(rec[REC_COS1]), int(rec[REC_STATUS]),
                           int(rec[REC_GAP]), bool(rec[REC_RESYNC]))
    if kind == ENC:
        return EncoderFrame(wheels[int(rec[REC_WHEEL])], t, int(rec[REC_EDGE_COUNT]), float(rec[REC_LAST_EDGE_TIME]),
                            float(rec[REC_FRAME_TIME]), int(rec[REC_ENC_GAP]), bool(rec[REC_ENC_RESYNC]))
    speed = float(rec[REC_REF_SPEED])
    return RefSpeedFrame(t, None if speed != speed else speed, int(rec[REC_REF_COUNTER]))


# ================================================================ the kernel's can_frame records, as the socket gave them
CAN_MTU, CANFD_MTU = 16, 72
_CAN_EFF, _CAN_RTR, _CAN_ERR = 0x80000000, 0x40000000, 0x20000000
_FD_LENGTH = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 12, 12, 12, 16, 16, 16, 16, 20, 20, 20, 20, 24, 24, 24, 24]
                      + [32] * 8 + [48] * 16 + [64] * 16, np.int64)   # payload length -> next valid CAN FD length


@njit
def dissect_records(rec, can_id, size, msg_flags, ctl_len, ctl_level, ctl_type, ctl_ts, stamp_len, sol_socket,
                    scm_timestampns, dontroute, n, ts, ints, bools, data8, data64):
    """Received ``struct can_frame`` / ``canfd_frame`` records as the columns python-can's ``capture_message``
    would make of them (``dissect_can_frame``: payload length rounded up to a CAN FD length, ``len8_dlc`` kept
    for classic frames, FD flags only on FD frames; ``is_rx`` from MSG_DONTROUTE; the SO_TIMESTAMPNS stamp of
    each record's ancillary data, NaN where it has none).

    In: ``rec`` (N, 72) bytes as the kernel wrote them, ``can_id`` their first word, ``size`` the bytes of each
    record, ``msg_flags``, the ancillary data's length, level, type and timespec (sec, nsec) per record. Out,
    for the first ``n``: ``ts``; ``ints`` rows arbitration id, DLC, payload length; ``bools`` rows extended,
    remote, error, FD, BRS, ESI, rx; payloads in ``data8`` and, when any record is FD, ``data64`` (zero padded
    beyond the payload). Returns (records converted: up to the first empty one, a closed peer; any FD)."""
    any_fd = False
    m = n
    for k in range(n):
        if size[k] == 0:
            m = k
            break
        if size[k] == CANFD_MTU:
            any_fd = True
    for k in range(m):
        cid = np.int64(can_id[k])
        fd = size[k] == CANFD_MTU
        ln = _FD_LENGTH[min(np.int64(rec[k, 4]), 64)]
        len8 = np.int64(rec[k, 7])
        d = len8 if (not fd and ln == 8 and 8 < len8 <= 15) else ln
        hold = 64 if fd else max(min(np.int64(size[k]) - 8, 8), 0)      # the bytes the record really holds
        nb = min(ln, hold)
        ext = (cid & _CAN_EFF) != 0
        ints[0, k] = cid & 0x1FFFFFFF if ext else cid & 0x7FF
        ints[1, k] = d
        ints[2, k] = nb
        bools[0, k] = ext
        bools[1, k] = (cid & _CAN_RTR) != 0
        bools[2, k] = (cid & _CAN_ERR) != 0
        bools[3, k] = fd
        bools[4, k] = fd and (rec[k, 5] & 0x01) != 0
        bools[5, k] = fd and (rec[k, 5] & 0x02) != 0
        bools[6, k] = (msg_flags[k] & dontroute) == 0
        if ctl_len[k] >= stamp_len and ctl_level[k] == sol_socket and ctl_type[k] == scm_timestampns:
            ts[k] = np.float64(ctl_ts[k, 0]) + np.float64(ctl_ts[k, 1]) * 1e-9   # python-can's own sum
        else:
            ts[k] = np.nan
        for j in range(8):
            data8[k, j] = rec[k, 8 + j] if j < nb else 0
        if any_fd:
            for j in range(64):
                data64[k, j] = rec[k, 8 + j] if j < nb else 0
    return m, any_fd


@njit
def fold_flags(is_ext, is_remote, is_error, is_fd, is_rx, out):
    """A frame table's boolean columns as the engine's per-frame flag word (``FLAG_*``, as ``message_flags``):
    one pass, where numpy takes eleven array operations."""
    for k in range(len(out)):
        f = 0
        if not is_rx[k]:
            f |= FLAG_TX
        if is_ext[k]:
            f |= FLAG_EXTENDED
        if is_remote[k]:
            f |= FLAG_REMOTE
        if is_error[k]:
            f |= FLAG_ERROR
        if is_fd[k]:
            f |= FLAG_FD
        out[k] = f


@njit
def pack_can_frames(arb_id, length, data, n, rec, can_id):
    """The first ``n`` output frames as classic ``struct can_frame`` records in ``rec`` (N, CAN_MTU): can_id
    (standard ids, no flags; written through ``can_id``, the uint32 view of each record's first word, so in
    the host's byte order as the kernel reads it), len, three pad bytes, the payload zero padded beyond
    ``length``."""
    for k in range(n):
        can_id[k] = arb_id[k]
        ln = length[k]
        rec[k, 4] = ln
        rec[k, 5] = 0
        rec[k, 6] = 0
        rec[k, 7] = 0
        for j in range(8):
            rec[k, 8 + j] = data[k, j] if j < ln else 0
