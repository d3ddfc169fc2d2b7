"""The engine's driver: a chunk of frames in, due output frames out, compiled.

``process_frames`` takes frames in arrival order (any number: one, a socket drain, a whole log) and, for
each, applies the quiet-bus timer rule, decodes it, steps its wheel and emits every output that has
fallen due - the same sequence whatever the chunking, so a live run and the replay of its record give
identical outputs. ``timer_outputs`` is the quiet-bus timer of the daemon: the outputs whose tick
passed more than ``GRACE`` ago with no frame.

Output ticks sit on fixed grids on the bus clock: tick k of a rate-r grid is at ``k / r + phase`` (an
integer index, so runs started at different instants share every tick: a running sum of periods drifts
~20 us a minute at today's epoch). Each output is emitted when the first frame at or after its tick has
been processed, so it carries the freshest data, stamped with that frame's arrival time; the timer
stamps its outputs at tick + GRACE.
"""
from __future__ import annotations

import math

import numpy as np

from .. import calibration as C
from . import decode as D
from . import encode as E
from . import learn as L
from . import wheel as W
from ._jit import njit_noalloc as njit

N_WHEELS = 4
GRACE = 0.05          # s: a tick is emitted by the timer only after this long without frames (a quiet bus);
                      # long enough that a loaded machine delivering frames late does not race it
LOCK_RATE = 10.0      # Hz, WHEEL_LOCK periodic repeat
DIAG_RATE = 10.0      # Hz, WHEEL_DIAG
STATUS_RATE = 1.0     # Hz, GATEWAY_STATUS
STATUS_PERIOD = 1.0 / STATUS_RATE
DIAG_PHASE = np.zeros(N_WHEELS)
                      # s: each wheel's WHEEL_DIAG grid phase. On the speed ticks: the compiled ellipse fits cost
                      # ~0.1 ms for all four, while every tick of its own costs the daemon a wake-up (~40/s)
REF_TIMEOUT = 0.1     # s: VEHICLE_REF older than this is not used
MAX_CATCH_UP = 10.0   # s: longer silences (a pause in a log) skip ticks instead of filling them
#: room an output buffer must have left before the driver takes another frame: everything one frame
#: can make due (MAX_CATCH_UP s of every grid at the highest output rate) plus its lock frame
ROOM_PER_FRAME = int(MAX_CATCH_UP * N_WHEELS * (2 * 500 + LOCK_RATE + DIAG_RATE) + MAX_CATCH_UP * STATUS_RATE) + 16

# output kinds, in the order outputs of one instant go out
K_SPEED, K_LOCK, K_DIAG, K_STATUS = 0, 1, 2, 3

# ---------------------------------------------------------------- global float / int slots
GF_START = 0             # NaN before the first frame
GF_LAST_TIME = 1
GF_LAST_TIMER_OUTPUT = 2
GF_DUE_AT = 3
GF_REF_T = 4
GF_REF_SPEED = 5         # m/s, NaN = not available
GF_PERIOD_BITS = 6
GF_SIZE = 7
GI_RECEIVED = 0
GI_ACCEPTED = 1
GI_IGNORED = 2
GI_SKIPPED_TICKS = 3
GI_TIMER_OUTPUTS = 4
GI_LATE_FRAMES = 5
GI_PERIOD_RECEIVED = 6
GI_PERIOD_REJECTED = 7
GI_LOST_MARK = 8
GI_KERNEL_DROPS = 9
GI_REF_SEEN = 10
GI_NEXT_STATUS = 11
GI_SENT = 12                       # 5 slots: WHEEL_SPEED, WHEEL_ACCEL, WHEEL_LOCK, WHEEL_DIAG, GATEWAY_STATUS
SENT_NAMES = ("WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG", "GATEWAY_STATUS")
GI_NEXT_TICK = GI_SENT + 5         # N_WHEELS slots each: next index of the speed, lock and diag grids
GI_NEXT_LOCK = GI_NEXT_TICK + N_WHEELS
GI_NEXT_DIAG = GI_NEXT_LOCK + N_WHEELS
GI_CONFIGURED = GI_NEXT_DIAG + N_WHEELS
GI_LAST_FAULT = GI_CONFIGURED + N_WHEELS
GI_NEVENTS = GI_LAST_FAULT + N_WHEELS   # events in the log buffer
GI_FAULTS = GI_NEVENTS + 1              # N_WHEELS slots: scratch for GATEWAY_STATUS's fault classes
GI_PERIOD_FOREIGN = GI_FAULTS + N_WHEELS   # frames with our output ids from another node in this status period
GI_FOREIGN_EPISODE = GI_PERIOD_FOREIGN + 1  # frames of the foreign-sender episode under way (0 = none)
GI_RECORDING_FAILING = GI_FOREIGN_EPISODE + 1   # set by the shell (--record cannot write): GATEWAY_STATUS
GI_SIZE = GI_RECORDING_FAILING + 1

# log events the Python layer turns into log lines: (time, kind, wheel, value)
EV_LOCK, EV_FAULT, EV_LATE, EV_FOREIGN, EV_FOREIGN_END = 0, 1, 2, 3, 4
EVENTS_CAP = 4096


def new_global_state():
    gf = np.zeros(GF_SIZE)
    gf[GF_START] = np.nan
    gf[GF_LAST_TIMER_OUTPUT] = -np.inf
    gf[GF_DUE_AT] = np.inf
    gf[GF_REF_SPEED] = np.nan
    gi = np.zeros(GI_SIZE, np.int64)
    return gf, gi


# ---------------------------------------------------------------- time
@njit
def _two_product(a, b):
    """a * b as an exact sum hi + lo (Dekker/Veltkamp: no FMA needed)."""
    p = a * b
    c = 134217729.0 * a            # 2^27 + 1
    a_hi = c - (c - a)
    a_lo = a - a_hi
    c = 134217729.0 * b
    b_hi = c - (c - b)
    b_lo = b - b_hi
    return p, ((a_hi * b_hi - p) + a_hi * b_lo + a_lo * b_hi) + a_lo * b_lo


@njit
def to_microseconds(t: float) -> float:
    """Bus time at 1 us, exactly as a log writer stores it (``f"{t:f}"``: correctly rounded, ties to even).

    SocketCAN stamps in ns; ``floor(t * 1e6 + 0.5)`` rounds the product first and disagrees with the log's
    decimal on 1 frame in 8 near a half microsecond, so the live core and the replay of its own record
    would see different times. The product t * 1e6 is taken exactly (as hi + lo) and compared with the
    half-way point."""
    hi, lo = _two_product(t, 1e6)
    if not abs(hi) < 4503599627370496.0:   # 2^52: no fraction left to round (or not finite)
        return t
    n = math.floor(hi)
    d = ((hi - n) - 0.5) + lo              # both terms exact: the sign of the true fraction minus one half
    if d > 0.0 or (d == 0.0 and n % 2.0 == 1.0):
        n += 1.0
    return n / 1e6


@njit
def tick_time(k, rate, phase):
    """Instant of tick ``k`` of a ``rate`` Hz grid on the bus clock: a fixed expression of an integer."""
    return k / rate + phase


@njit
def first_tick(t, rate, phase) -> int:
    """Index of the first tick after bus time ``t`` (the grid's first tick at or before ``t`` is skipped)."""
    return int(math.floor((t - phase) * rate)) + 1


@njit
def frame_bits(dlc) -> int:
    """Worst-case bits of a classic 11-bit frame incl. stuffing and interframe space."""
    return 8 * dlc + 44 + (34 + 8 * dlc - 1) // 4 + 3


# ---------------------------------------------------------------- reference
@njit
def reference_speed(gf, gi, wf, wi, now, exclude, out) -> float:
    """VEHICLE_REF when fresh, else the fastest other wheel (the usual ABS reference while braking); NaN none."""
    if gi[GI_REF_SEEN] == 1 and now - gf[GF_REF_T] <= REF_TIMEOUT and gf[GF_REF_SPEED] == gf[GF_REF_SPEED]:
        return gf[GF_REF_SPEED]
    best = np.nan
    for w in range(N_WHEELS):
        if w == exclude or gi[GI_CONFIGURED + w] == 0:
            continue
        v = W.linear_speed(wf[w], wi[w], now, out)
        if v == v and not (best >= v):
            best = v
    return best


@njit
def _event(gi, events, t, kind, wheel, value):
    n = gi[GI_NEVENTS]
    if n < events.shape[0]:
        events[n, 0], events[n, 1], events[n, 2], events[n, 3] = t, kind, wheel, value
    gi[GI_NEVENTS] = n + 1


# ---------------------------------------------------------------- outputs
@njit
def _put(out_ts, out_id, n, stamp, arb_id):
    out_ts[n] = stamp
    out_id[n] = arb_id
    return n + 1


@njit
def _lock_frame(gi, wf, wi, last_out, etab, es, w, t_state, stamp, periodic, out_ts, out_id, out_data, n):
    gi[GI_SENT + 2] += 1
    slip = wf[w, W.WF_SLIP]
    if periodic and not (last_out[w, W.O_QUALITY] <= W.QUALITY_DEGRADED):
        slip = np.nan   # the repeat of a wheel whose speed is not available now (stale, lost): nor is its slip
    aid = E.encode_lock(etab, es, w, wi[w, W.WI_LOCKED] == 1, slip, W.locked_time_ms(wf[w], wi[w], t_state),
                        out_data[n])
    return _put(out_ts, out_id, n, stamp, aid)


@njit
def _speed_frames(gi, wf, wi, last_out, etab, es, w, T, stamp, out_ts, out_id, out_data, n):
    o = last_out[w]
    W.output(wf[w], wi[w], T, o)
    aid, q = E.encode_speed(etab, es, w, o[W.O_SPEED], wf[w, W.WF_RADIUS], int(o[W.O_QUALITY]), out_data[n])
    n = _put(out_ts, out_id, n, stamp, aid)
    aid = E.encode_accel(etab, es, w, o[W.O_ACCEL], q, out_data[n])
    n = _put(out_ts, out_id, n, stamp, aid)
    gi[GI_SENT + 0] += 1
    gi[GI_SENT + 1] += 1
    return n


@njit
def _diag_frame(gi, wf, wi, calf, etab, es, events, model, work, w, T, stamp, out_ts, out_id, out_data, n):
    code = W.fault_code(wf[w], T)
    if code != gi[GI_LAST_FAULT + w]:
        _event(gi, events, T, EV_FAULT, w, code)
        gi[GI_LAST_FAULT + w] = code
    gi[GI_SENT + 3] += 1
    W.sensor_model(wf[w], wi[w], model, work)
    if model[0] == model[0]:             # samples in the window: the learned model, where there is one
        learned_sensor_model(calf, wf[w], wi[w], model)
    aid = E.encode_diag(etab, es, w, model, code, learn_state(wi[w]), out_data[n])
    return _put(out_ts, out_id, n, stamp, aid)


LEARN_OFF, LEARN_LEARNING, LEARN_APPLIED, LEARN_WITHDRAWN = range(4)   # WHEEL_DIAG.LearnState (the DBC's VAL_)


@njit
def learn_state(wi) -> int:
    """WHEEL_DIAG.LearnState of a wheel from its online Sin-Cos calibration's state (gateway.engine.learn)."""
    b = W.WI_LEARN
    if wi[b + L.LI_ENABLED] == 0 or wi[W.WI_HAS_SC] == 0:
        return LEARN_OFF                  # switched off, or no Sin-Cos sensor to learn
    if wi[b + L.LI_ALARM] != 0 or wi[b + L.LI_STATE] == L.STATE_WITHDRAWN:
        return LEARN_WITHDRAWN            # hold-off after a withdrawal, or re-learning after SENSOR_CHANGED
    if wi[b + L.LI_PROVEN] != 0 and wi[b + L.LI_APPLYING] != 0:
        return LEARN_APPLIED              # the verdict found the correction better: it is in the output
    return LEARN_LEARNING


@njit
def learned_sensor_model(calf, wf, wi, model) -> bool:
    """WHEEL_DIAG's OffsetSin .. QuadratureError (model slots 1-5) from the online calibration's learned model
    (of the calibrated samples) composed with the calibration ``calf`` as it stands at the newest sample
    (offsets with their drift, channel gains, quadrature with its delay part): the sensor as the gateway
    corrects it, once MIN_REVS revolutions are learned; False (model untouched: the window fit) before, or
    with learning off."""
    if wi[W.WI_LEARN + L.LI_ENABLED] == 0 or wi[W.WI_LEARN + L.LI_REVS] < L.MIN_REVS:
        return False
    p = W.WF_LEARN + L.LF_P               # offset_sin, offset_cos (V), gain_sin, gain_cos (1), quadrature (rad)
    for k in range(5):
        if not math.isfinite(wf[p + k]):
            return False
    o_s, o_c, g_s, g_c, q = wf[p], wf[p + 1], wf[p + 2], wf[p + 3], wf[p + 4]
    elapsed = calf[C.SC_T_LAST] - calf[C.SC_T_BASE] - calf[C.SC_T_REF]
    if not math.isfinite(elapsed):
        elapsed = 0.0                      # no sample yet: the offsets as given
    c_s = calf[C.SC_OFFSET_SIN] + calf[C.SC_RATE_SIN] * elapsed
    c_c = calf[C.SC_OFFSET_COS] + calf[C.SC_RATE_COS] * elapsed
    k_s, k_c = calf[C.SC_GAIN_SIN], calf[C.SC_GAIN_COS]
    q_c = calf[C.SC_QUADRATURE] + calf[C.SC_CHANNEL_DELAY] * calf[C.SC_OMEGA]
    if k_s > 0.0 and k_c > 0.0 and (k_s != 1.0 or k_c != 1.0 or q_c != 0.0 or c_s != 0.0 or c_c != 0.0):
        # undo the calibration's steps on the learned model: s = s_cal / k_s + o_s, and the cosine channel
        # before its quadrature step c_cal cos q_c - s_cal sin q_c (to first order in the two quadratures)
        o_c = c_c + (o_c * math.cos(q_c) - o_s * math.sin(q_c)) / k_c
        o_s = c_s + o_s / k_s
        a_s, a_c = (1.0 + g_s) / k_s, (1.0 + g_c) / k_c
        mean = 0.5 * (a_s + a_c)
        g_s, g_c = a_s / mean - 1.0, a_c / mean - 1.0
        q += q_c
    model[1], model[2] = o_s, o_c
    model[3], model[4] = 100.0 * g_s, 100.0 * g_c     # %
    model[5] = math.degrees(q)
    return True


@njit
def _status_frame(gf, gi, wf, counts, etab, es, events, faults, T, stamp, out_ts, out_id, out_data, n):
    for w in range(N_WHEELS):
        faults[w] = W.fault_class(wf[w], T) if gi[GI_CONFIGURED + w] == 1 else 3
    lost = counts[D.C_LOST] + gi[GI_KERNEL_DROPS]
    lost_period = lost - gi[GI_LOST_MARK]
    gi[GI_LOST_MARK] = lost
    foreign = gi[GI_PERIOD_FOREIGN] > 0
    if not foreign and gi[GI_FOREIGN_EPISODE] > 0:
        # a whole status period without a foreign frame on our ids: the episode is over (one log line each way)
        _event(gi, events, T, EV_FOREIGN_END, -1, gi[GI_FOREIGN_EPISODE])
        gi[GI_FOREIGN_EPISODE] = 0
    aid = E.encode_status(etab, es, T - gf[GF_START], faults, gi[GI_PERIOD_RECEIVED], gi[GI_PERIOD_REJECTED],
                          lost_period, 100.0 * gf[GF_PERIOD_BITS] / STATUS_PERIOD / 1e6, foreign,
                          gi[GI_RECORDING_FAILING] != 0, out_data[n])
    gi[GI_PERIOD_FOREIGN] = 0
    gi[GI_PERIOD_RECEIVED] = 0
    gi[GI_PERIOD_REJECTED] = 0
    gf[GF_PERIOD_BITS] = 0.0
    gi[GI_SENT + 4] += 1
    return _put(out_ts, out_id, n, stamp, aid)


@njit
def _grid(kind, w, rates):
    """(slot of the grid's next index, rate, phase)."""
    if kind == K_SPEED:
        return GI_NEXT_TICK + w, rates[w], 0.0
    if kind == K_LOCK:
        return GI_NEXT_LOCK + w, LOCK_RATE, 0.0
    if kind == K_DIAG:
        return GI_NEXT_DIAG + w, DIAG_RATE, DIAG_PHASE[w]
    return GI_NEXT_STATUS, STATUS_RATE, 0.0


@njit
def _set_due_at(gf, gi, rates):
    due = tick_time(gi[GI_NEXT_STATUS], STATUS_RATE, 0.0)
    for w in range(N_WHEELS):
        if gi[GI_CONFIGURED + w] == 0:
            continue
        due = min(due, tick_time(gi[GI_NEXT_TICK + w], rates[w], 0.0),
                  tick_time(gi[GI_NEXT_LOCK + w], LOCK_RATE, 0.0),
                  tick_time(gi[GI_NEXT_DIAG + w], DIAG_RATE, DIAG_PHASE[w]))
    gf[GF_DUE_AT] = due


@njit
def begin(gf, gi, wf, rates, t):
    """Start the output grids at bus time ``t`` (the first frame, or the daemon's start)."""
    gf[GF_START] = t
    for w in range(N_WHEELS):
        wf[w, W.WF_START] = t
        gi[GI_NEXT_TICK + w] = first_tick(t, rates[w], 0.0)
        gi[GI_NEXT_LOCK + w] = first_tick(t, LOCK_RATE, 0.0)
        gi[GI_NEXT_DIAG + w] = first_tick(t, DIAG_RATE, DIAG_PHASE[w])
    gi[GI_NEXT_STATUS] = first_tick(t, STATUS_RATE, 0.0)
    _set_due_at(gf, gi, rates)


@njit
def due(gf, gi, wf, wi, last_out, rates, counts, etab, es, events, scratch, est_f, est_off, limit, stamp_delay,
        out_ts, out_id, out_data, n):
    """Every output with its tick <= limit, in (tick, kind, wheel) order, stamped at the tick + stamp_delay
    (timer, stamp_delay >= 0) or at ``limit`` (a frame, stamp_delay < 0). Returns the new output count."""
    if limit < gf[GF_DUE_AT]:
        return n   # the common case on the per-frame path: nothing due yet
    # a silence longer than MAX_CATCH_UP skips ticks instead of filling them
    for kind in range(4):
        for w in range(N_WHEELS if kind != K_STATUS else 1):
            if kind != K_STATUS and gi[GI_CONFIGURED + w] == 0:
                continue
            slot, rate, phase = _grid(kind, w, rates)
            behind = limit - tick_time(gi[slot], rate, phase)
            if behind > MAX_CATCH_UP:
                skipped = int(behind * rate)
                if kind == K_SPEED:
                    gi[GI_SKIPPED_TICKS] += skipped
                gi[slot] += skipped
    faults = gi[GI_FAULTS:GI_FAULTS + N_WHEELS]
    model = scratch[N_WHEELS:N_WHEELS + 7]
    work = scratch[32:32 + 35]     # the ellipse fit's work array (sincos_model.WORK_SIZE)
    while True:
        # the earliest pending tick over all grids; ties in (kind, wheel) order
        best_T, best_kind, best_w = np.inf, -1, -1
        for kind in range(4):
            for w in range(N_WHEELS if kind != K_STATUS else 1):
                if kind != K_STATUS and gi[GI_CONFIGURED + w] == 0:
                    continue
                slot, rate, phase = _grid(kind, w, rates)
                T = tick_time(gi[slot], rate, phase)
                if T < best_T:
                    best_T, best_kind, best_w = T, kind, w
        if not (best_T <= limit):
            break
        slot, rate, phase = _grid(best_kind, best_w, rates)
        gi[slot] += 1
        T = best_T
        stamp = T + stamp_delay if stamp_delay >= 0.0 else limit
        if best_kind == K_SPEED:
            n = _speed_frames(gi, wf, wi, last_out, etab, es, best_w, T, stamp, out_ts, out_id, out_data, n)
        elif best_kind == K_LOCK:
            n = _lock_frame(gi, wf, wi, last_out, etab, es, best_w, T, stamp, True, out_ts, out_id, out_data, n)
        elif best_kind == K_DIAG:
            calf = est_f[est_off[best_w, 8]:est_off[best_w, 9]]
            n = _diag_frame(gi, wf, wi, calf, etab, es, events, model, work, best_w, T, stamp, out_ts, out_id,
                            out_data, n)
        else:
            n = _status_frame(gf, gi, wf, counts, etab, es, events, faults, T, stamp, out_ts, out_id, out_data, n)
    _set_due_at(gf, gi, rates)
    return n


@njit
def _reject(gi, counts, code):
    counts[code] += 1
    gi[GI_PERIOD_REJECTED] += 1


@njit
def process_frames(gf, gi, wf, wi, last_out, rates,
                   est_f, est_i, est_off,
                   ids, sig_i, sig_f, st_i, st_f, counts, etab, es, events, scratch, rec, est,
                   ts, arb_id, flags, dlc, dlen, data, start, stop,
                   out_ts, out_id, out_data, n_out):
    """Frames ``start``..``stop`` of the columns, in arrival order: timer rule, decode, wheel step, due outputs.

    Returns (index of the first frame not taken, new output count): the driver stops early when the output
    buffer has less than ROOM_PER_FRAME rows left, and the caller continues with a fresh buffer."""
    o = scratch[16:16 + W.OUT_SIZE]
    cap = out_ts.shape[0]
    j = start
    while j < stop:
        if cap - n_out < ROOM_PER_FRAME:
            break
        t = ts[j]
        # the quiet-bus timer rule, as the daemon's timer would have applied it before this frame arrived
        if gf[GF_START] == gf[GF_START] and math.isfinite(t):
            n0 = n_out
            n_out = due(gf, gi, wf, wi, last_out, rates, counts, etab, es, events, scratch, est_f, est_off,
                        to_microseconds(t) - GRACE, GRACE, out_ts, out_id, out_data, n_out)
            if n_out > n0:
                gi[GI_TIMER_OUTPUTS] += n_out - n0
                gf[GF_LAST_TIMER_OUTPUT] = out_ts[n_out - 1]
        n_out = on_frame(gf, gi, wf, wi, last_out, rates, est_f, est_i, est_off,
                         ids, sig_i, sig_f, st_i, st_f, counts, etab, es, events, scratch, rec, est, o,
                         t, arb_id[j], flags[j], dlc[j], dlen[j], data[j], out_ts, out_id, out_data, n_out)
        j += 1
    return j, n_out


@njit
def timer_outputs(gf, gi, wf, wi, last_out, rates, counts, etab, es, events, scratch, est_f, est_off, now,
                  out_ts, out_id, out_data, n_out):
    """The quiet-bus timer at bus time ``now``: outputs whose tick passed more than GRACE ago."""
    if not (gf[GF_START] == gf[GF_START]) or not math.isfinite(now):
        return n_out
    n0 = n_out
    n_out = due(gf, gi, wf, wi, last_out, rates, counts, etab, es, events, scratch, est_f, est_off,
                to_microseconds(now) - GRACE, GRACE, out_ts, out_id, out_data, n_out)
    if n_out > n0:
        gi[GI_TIMER_OUTPUTS] += n_out - n0
        gf[GF_LAST_TIMER_OUTPUT] = out_ts[n_out - 1]
    return n_out


@njit
def on_frame(gf, gi, wf, wi, last_out, rates, est_f, est_i, est_off,
             ids, sig_i, sig_f, st_i, st_f, counts, etab, es, events, scratch, rec, est, o,
             t, aid, flg, dl, dln, row, out_ts, out_id, out_data, n_out):
    """One received frame (arrival time ``t``): decode, its wheel's step, a lock change at once, due outputs."""
    if not math.isfinite(t):
        gi[GI_RECEIVED] += 1
        _reject(gi, counts, D.R_BAD_TIMESTAMP)
        return n_out
    t = to_microseconds(t)
    if not (gf[GF_START] == gf[GF_START]):
        begin(gf, gi, wf, rates, t)
    if t < gf[GF_LAST_TIMER_OUTPUT] - 1e-7:
        # delivered after the quiet-bus timer spoke for its tick (a frame held up between its kernel time
        # stamp and the socket): that tick went out without it, where a replay would include it
        gi[GI_LATE_FRAMES] += 1
        _event(gi, events, t, EV_LATE, -1, gf[GF_LAST_TIMER_OUTPUT])
    gf[GF_LAST_TIME] = t
    gi[GI_RECEIVED] += 1
    gi[GI_PERIOD_RECEIVED] += 1
    gf[GF_PERIOD_BITS] += frame_bits(min(dl, 8))
    kind = D.decode_frame(ids, sig_i, sig_f, st_i, st_f, counts, t, aid, flg, dl, dln, row, rec)
    if (kind == D.SINCOS or kind == D.ENC or (kind == D.REJECTED and rec[D.REC_REJECT_WHEEL] >= 0.0)) and \
            rec[D.REC_SECOND] != 0.0:
        # two senders on one input id: that sensor of that wheel is faulted before its frame is stepped
        w2 = int(rec[D.REC_WHEEL] if kind != D.REJECTED else rec[D.REC_REJECT_WHEEL])
        if gi[GI_CONFIGURED + w2] == 1:
            W.second_sender(wf[w2], wi[w2], ids[aid, D.ID_KIND] == D.ID_SINCOS, t)
    if kind == D.IGNORED:
        gi[GI_IGNORED] += 1
    elif kind == D.FOREIGN:
        gi[GI_IGNORED] += 1             # not an input; counted (counts[C_FOREIGN]) and said in GATEWAY_STATUS
        gi[GI_PERIOD_FOREIGN] += 1
        if gi[GI_FOREIGN_EPISODE] == 0:
            _event(gi, events, t, EV_FOREIGN, -1, rec[D.REC_FOREIGN_ID])
        gi[GI_FOREIGN_EPISODE] += 1
    elif kind == D.REJECTED:
        gi[GI_PERIOD_REJECTED] += 1     # the decoder counted it by reason
    elif kind == D.REF:
        gi[GI_ACCEPTED] += 1
        gi[GI_REF_SEEN] = 1
        gf[GF_REF_T] = t
        gf[GF_REF_SPEED] = rec[D.REC_REF_SPEED]
    else:
        w = int(rec[D.REC_WHEEL])
        if gi[GI_CONFIGURED + w] == 0:
            _reject(gi, counts, D.R_UNCONFIGURED_WHEEL)
        elif (kind == D.SINCOS and wi[w, W.WI_HAS_SC] == 0) or (kind == D.ENC and wi[w, W.WI_HAS_EN] == 0):
            _reject(gi, counts, D.R_UNCONFIGURED_SENSOR)
        else:
            gi[GI_ACCEPTED] += 1
            if kind == D.SINCOS:
                a, b, c, d = est_off[w, 0], est_off[w, 1], est_off[w, 2], est_off[w, 3]
                W.on_sincos(wf[w], wi[w], est_f[a:b], est_i[c:d], est_f[est_off[w, 8]:est_off[w, 9]],
                            est_i[est_off[w, 10]:est_off[w, 11]], est, t, int(rec[D.REC_INDEX]),
                            rec[D.REC_SIN0], rec[D.REC_COS0], rec[D.REC_SIN1], rec[D.REC_COS1], int(rec[D.REC_STATUS]),
                            int(rec[D.REC_GAP]), rec[D.REC_RESYNC] != 0.0)
            else:
                a, b, c, d = est_off[w, 4], est_off[w, 5], est_off[w, 6], est_off[w, 7]
                W.on_encoder(wf[w], wi[w], est_f[a:b], est_i[c:d], est_f[est_off[w, 12]:est_off[w, 13]],
                             est_i[est_off[w, 14]:est_off[w, 15]], est, t, int(rec[D.REC_EDGE_COUNT]),
                             rec[D.REC_LAST_EDGE_TIME], rec[D.REC_FRAME_TIME], int(rec[D.REC_ENC_GAP]),
                             rec[D.REC_ENC_RESYNC] != 0.0)
            ref = reference_speed(gf, gi, wf, wi, t, w, o)
            if W.update_lock(wf[w], wi[w], t, ref, o):
                _event(gi, events, t, EV_LOCK, w, wi[w, W.WI_LOCKED])
                n_out = _lock_frame(gi, wf, wi, last_out, etab, es, w, t, t, False, out_ts, out_id, out_data, n_out)
    return due(gf, gi, wf, wi, last_out, rates, counts, etab, es, events, scratch, est_f, est_off, t, -1.0,
               out_ts, out_id, out_data, n_out)
