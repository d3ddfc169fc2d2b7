"""One wheel's step: calibration -> estimator kernels -> health -> fault latch -> lock, compiled.

Pure: no bus, no clock. The engine's driver (``gateway.engine.run``) hands it decoded frames and asks it
for the output at each tick. The state of a wheel is two arrays, ``wf`` (float64, slots ``WF_*``) and
``wi`` (int64, slots ``WI_*``); its estimators' and corrections' states are the kernels' own arrays.

Time bases: estimators work on the ECU's own clock (Sin-Cos sample index / 1 kHz, the tone-wheel ECU's
1 MHz counter). Each stream's offset to the bus clock is tracked as the lower envelope of (arrival - ECU
time), the usual one-way clock estimate: transport delay only ever adds, so the minimum is the best
bound; it may rise by 100 ppm of elapsed time to follow ECU clock drift.

Output selection: the configured primary estimator first, the other sensor as cross-check and fallback;
``fused`` is a policy over the wheel's two (calibrated) estimators - Sin-Cos while it is healthy (finite,
radius at least the loss-of-signal level, samples still arriving), else the tone wheel.
"""
from __future__ import annotations

import math

import numpy as np

from ..calibration import correct_encoder, correct_sincos_at
from ..sincos_model import ellipse_fit_ring
from ..estimators.dispatch_encoder import encoder_reset, encoder_update
from ..estimators.dispatch_sincos import sincos_estimate, sincos_push, sincos_reset
from ..estimators.fused import (P_SC_OK, P_SOURCE, POLICY_SIZE, SRC_ENCODER, SRC_NONE, SRC_SINCOS,
                               fused_on_encoder, fused_on_sincos)
from ..estimators.kinds import EST_ACCEL, EST_RADIUS, EST_SIZE, EST_SPEED, EST_STALE, EST_T
from ..faults import (DISAGREE_ABS, DISAGREE_MAX_LAG, DISAGREE_REL, DISAGREE_TIME, HOLD_S, LOS_RADIUS,
                      MAX_PLAUSIBLE_ACCEL, MAX_PLAUSIBLE_SPEED, RADIUS_BAND)
from ._jit import njit_noalloc as njit
from .learn import LF_SIZE, LI_ENABLED, LI_SIZE, learn_init, learn_sincos
from .learn_pitch import PF_SIZE, PI_ENABLED, PI_SIZE, learn_pitch, pitch_init

ADC_RAIL = 5.115          # V: within one LSB of the 12-bit rails (+5.1175 / -5.12)
DRIFT_ALLOWANCE = 100e-6  # s/s the clock offset may rise (ECU crystal tolerance)
DIAG_WINDOW = 100         # samples (100 ms) for the online sensor model
SINCOS_RATE = 1000.0      # Hz, nominal ECU sample rate
STARTUP_ALLOWANCE = 1.0   # s after start before a sensor that never spoke is stale
FUSED_STALE_FRAMES = 2    # ENC frames without a Sin-Cos sample before the fused policy stops trusting it
TWO_PI = 2.0 * math.pi
RAD_LO, RAD_HI = RADIUS_BAND

QUALITY_VALID, QUALITY_DEGRADED, QUALITY_INVALID, QUALITY_INITIALISING = 0, 1, 2, 3
MODE_SINCOS, MODE_ENCODER, MODE_FUSED = 0, 1, 2

# fault codes (gateway.faults.Fault) as plain ints for the compiled code
F_LOS, F_DEGRADED, F_CLIPPING, F_STALE, F_GAP, F_SUPPLY, F_IMPLAUSIBLE, F_DIVERGENCE, F_DISAGREE, F_SENSOR_CHANGED, \
    F_SECOND = range(1, 12)
N_FAULTS = 12
SEVERITY = np.array([F_LOS, F_STALE, F_SECOND, F_DIVERGENCE, F_SUPPLY, F_CLIPPING, F_IMPLAUSIBLE, F_DEGRADED,
                     F_DISAGREE, F_GAP, F_SENSOR_CHANGED], np.int64)

# ---------------------------------------------------------------- float slots of a wheel
WF_RADIUS = 0
WF_STALE_TIMEOUT = 1
WF_LOCK_SPEED = 2
WF_RELEASE_SPEED = 3
WF_MOVING_SPEED = 4
WF_SLIP_MIN = 5
WF_SENSOR_LAG = 6       # s, calibrated Sin-Cos lag behind the tone wheel (cross-check only)
WF_SC_SCALE = 7         # Sin-Cos ECU clock-rate factor (1 + ppm 1e-6): speed x f, accel x f^2
WF_OUTPUT_RATE = 8
WF_START = 9            # bus time the gateway started (NaN before)
WF_SC_ARRIVAL = 10      # NaN = never
WF_EN_ARRIVAL = 11
WF_SC_OFF = 12          # clock offsets ECU -> bus (NaN = none yet) and when last updated
WF_SC_OFF_T = 13
WF_EN_OFF = 14
WF_EN_OFF_T = 15
WF_SC_EST = 16          # EST_SIZE slots each: the newest Sin-Cos, encoder and fused estimates
WF_EN_EST = WF_SC_EST + EST_SIZE
WF_FU_EST = WF_EN_EST + EST_SIZE
WF_DIS_SINCE = WF_FU_EST + EST_SIZE   # disagreement persistence (NaN = agreeing)
WF_DIS_LAST = WF_DIS_SINCE + 1
WF_PREV_LAST = WF_DIS_LAST + 1        # previous accepted ENC frame: last edge and frame times (ECU s)
WF_PREV_FRAME = WF_PREV_LAST + 1
WF_LOCK_SINCE = WF_PREV_FRAME + 1
WF_SLIP = WF_LOCK_SINCE + 1
WF_EDGE_AGE = WF_SLIP + 1             # frame time - last edge time of the newest ENC frame (ECU s)
WF_EN_OMEGA = WF_EDGE_AGE + 1         # previous encoder speed, for the tooth-pitch correction (NaN = none)
WF_SC_SECOND = WF_EN_OMEGA + 1        # last time the decoder saw a second sender on SINCOS_<W> / ENC_<W> (NaN never)
WF_EN_SECOND = WF_SC_SECOND + 1
WF_FAULT_LAST = WF_EN_SECOND + 1      # N_FAULTS slots: last time each fault's condition was seen (NaN never)
WF_FAULT_NEWEST = WF_FAULT_LAST + N_FAULTS
WF_DIAG_SIN = WF_FAULT_NEWEST + 1
WF_DIAG_COS = WF_DIAG_SIN + DIAG_WINDOW
WF_LEARN = WF_DIAG_COS + DIAG_WINDOW   # LF_SIZE slots: online Sin-Cos calibration (gateway.engine.learn)
WF_PITCH = WF_LEARN + LF_SIZE       # PF_SIZE slots: online tone-wheel calibration (gateway.engine.learn_pitch)
WF_SIZE = WF_PITCH + PF_SIZE

# ---------------------------------------------------------------- int slots of a wheel
WI_HAS_SC = 0
WI_HAS_EN = 1
WI_MODE = 2
WI_SC_KIND = 3
WI_EN_KIND = 4
WI_PPR = 5
WI_SC_VALID = 6
WI_EN_VALID = 7
WI_FUSED = 8            # POLICY_SIZE slots: the fused policy's state (gateway.estimators.fused)
WI_SC_OK = WI_FUSED + P_SC_OK
WI_FU_SRC = WI_FUSED + P_SOURCE          # SRC_* of the fused estimate (SRC_NONE = none)
WI_DIS_N = WI_FUSED + POLICY_SIZE
WI_PREV_VALID = WI_DIS_N + 1
WI_PREV_COUNT = WI_PREV_VALID + 1
WI_LOCKED = WI_PREV_COUNT + 1
WI_DIAG_N = WI_LOCKED + 1
WI_DIAG_POS = WI_DIAG_N + 1
WI_EN_NEW = WI_DIAG_POS + 1        # the newest ENC frame brought a new estimate (a calculation frame)
WI_CNT = WI_EN_NEW + 1            # counters, in the order of COUNTER_NAMES
COUNTER_NAMES = ("sincos_frames", "encoder_frames", "estimates", "restarts", "bridged_gaps",
                 "implausible_encoder_frames")
C_SINCOS_FRAMES, C_ENCODER_FRAMES, C_ESTIMATES, C_RESTARTS, C_BRIDGED, C_IMPLAUSIBLE = range(6)
WI_RAISED = WI_CNT + len(COUNTER_NAMES)   # N_FAULTS slots: rising edges of each fault
WI_LEARN = WI_RAISED + N_FAULTS        # LI_SIZE slots: its int state
WI_PITCH = WI_LEARN + LI_SIZE        # PI_SIZE slots: its int state
WI_SIZE = WI_PITCH + PI_SIZE

# ---------------------------------------------------------------- one output (float64[OUT_SIZE])
O_SPEED, O_ACCEL, O_QUALITY, O_SOURCE, O_T, O_HELD = range(6)
OUT_SIZE = 6


def new_wheel_state() -> tuple[np.ndarray, np.ndarray]:
    """A wheel's arrays in their reset state (configuration slots still to be filled by the builder)."""
    wf = np.full(WF_SIZE, np.nan)
    wi = np.zeros(WI_SIZE, np.int64)
    wf[WF_SC_SCALE] = 1.0
    wf[WF_SENSOR_LAG] = 0.0
    learn_init(wf[WF_LEARN:], wi[WI_LEARN:])
    pitch_init(wf[WF_PITCH:], wi[WI_PITCH:])
    return wf, wi


@njit
def _copy(est, wf, base):
    """An estimate into its slots (element by element: a slice-to-slice copy needs numba's runtime)."""
    for k in range(EST_SIZE):
        wf[base + k] = est[k]


# ---------------------------------------------------------------- fault latch
@njit
def raise_fault(wf, wi, code, t):
    """The condition of fault ``code`` is seen at ``t``; it stays active HOLD_S after the last sighting."""
    last = wf[WF_FAULT_LAST + code]
    if not (last == last and t - last <= HOLD_S):
        wi[WI_RAISED + code] += 1
    wf[WF_FAULT_LAST + code] = t
    newest = wf[WF_FAULT_NEWEST]
    if not (newest == newest) or t > newest:
        wf[WF_FAULT_NEWEST] = t


@njit
def fault_active(wf, code, t) -> bool:
    last = wf[WF_FAULT_LAST + code]
    return last == last and t - last <= HOLD_S


@njit
def any_fault(wf, t) -> bool:
    newest = wf[WF_FAULT_NEWEST]
    return newest == newest and t - newest <= HOLD_S


@njit
def fault_code(wf, t) -> int:
    """The most severe active fault (0 = none): WHEEL_DIAG.FaultCode."""
    if not any_fault(wf, t):
        return 0
    for k in range(SEVERITY.shape[0]):
        if fault_active(wf, SEVERITY[k], t):
            return SEVERITY[k]
    return 0


@njit
def fault_class(wf, t) -> int:
    """GATEWAY_STATUS.Fault<W>: 0 ok, 1 degraded, 2 an invalidating fault."""
    if not any_fault(wf, t):
        return 0
    if fault_active(wf, F_LOS, t) or fault_active(wf, F_STALE, t) or fault_active(wf, F_DIVERGENCE, t) or \
            fault_active(wf, F_SECOND, t):
        return 2
    for k in range(1, N_FAULTS):
        if fault_active(wf, k, t):
            return 1
    return 0


# ---------------------------------------------------------------- clocks
@njit
def _clock_update(wf, slot, arrival, ecu_time):
    off = arrival - ecu_time
    cur = wf[slot]
    if not (cur == cur):
        wf[slot] = off
    else:
        wf[slot] = min(cur + DRIFT_ALLOWANCE * max(0.0, arrival - wf[slot + 1]), off)
    wf[slot + 1] = arrival


@njit
def _to_bus(wf, slot, ecu_time):
    off = wf[slot]
    return ecu_time + (off if off == off else 0.0)


# ---------------------------------------------------------------- a second sender on one of the wheel's input ids
@njit
def second_sender(wf, wi, sincos, t):
    """The decoder's second-sender detector fired on this wheel's SINCOS (``sincos``) or ENC id at ``t``."""
    wf[WF_SC_SECOND if sincos else WF_EN_SECOND] = t
    raise_fault(wf, wi, F_SECOND, t)


@njit
def _second_active(wf, slot, t) -> bool:
    last = wf[slot]
    return last == last and t - last <= HOLD_S


# ---------------------------------------------------------------- inputs
@njit
def _diverged(wf, wi, base, t) -> bool:
    s, a = wf[base + EST_SPEED], wf[base + EST_ACCEL]
    if not math.isfinite(s) or abs(s) > MAX_PLAUSIBLE_SPEED or (math.isfinite(a) and abs(a) > MAX_PLAUSIBLE_ACCEL):
        raise_fault(wf, wi, F_DIVERGENCE, t)
        return True
    return False


@njit
def _fused_on_sincos(wf, wi):
    fused_on_sincos(wi[WI_FUSED:WI_FUSED + POLICY_SIZE], wf[WF_FU_EST:WF_FU_EST + EST_SIZE], wi[WI_SC_VALID] == 1,
                    wf[WF_SC_EST:WF_SC_EST + EST_SIZE], wi[WI_EN_VALID] == 1, wf[WF_EN_EST:WF_EN_EST + EST_SIZE],
                    LOS_RADIUS)


@njit
def on_sincos(wf, wi, scf, sci, calf, cali, est, t, index, s0, c0, s1, c1, status, gap, resync):
    """One SINCOS frame (two samples) of this wheel, arrived at bus time ``t``."""
    wi[WI_CNT + C_SINCOS_FRAMES] += 1
    if _second_active(wf, WF_SC_SECOND, t):
        # two senders on this id: nothing of it is believed (never an estimate from two sources) until HOLD_S
        # after their last contradiction; the stream is not stale, it is faulted
        sincos_reset(wi[WI_SC_KIND], scf, sci)
        wi[WI_SC_VALID] = 0
        wi[WI_SC_OK] = 0
        wi[WI_DIAG_N] = 0
        wi[WI_DIAG_POS] = 0
        wf[WF_SC_ARRIVAL] = t
        if wi[WI_MODE] == MODE_FUSED:
            _fused_on_sincos(wf, wi)
        _check_agreement(wf, wi, t)
        return
    if resync:
        wf[WF_SC_OFF] = np.nan     # a restarted ECU has a new time base
    if gap != 0 or resync:
        # Missing samples break the equal spacing the polynomial fit needs: restart, say so.
        raise_fault(wf, wi, F_GAP, t)
        wi[WI_CNT + C_RESTARTS] += 1
        sincos_reset(wi[WI_SC_KIND], scf, sci)
        wi[WI_SC_VALID] = 0
        wi[WI_SC_OK] = 0
        wi[WI_DIAG_N] = 0
        wi[WI_DIAG_POS] = 0
    if (status & 1) != 0 or max(max(abs(s0), abs(c0)), max(abs(s1), abs(c1))) >= ADC_RAIL:
        raise_fault(wf, wi, F_CLIPPING, t)
    if (status & 2) != 0:
        raise_fault(wf, wi, F_SUPPLY, t)
    t0 = index / SINCOS_RATE
    # the samples' ECU times: a drifting offset is a function of them; the expected radius (r / g) too
    s0, c0 = correct_sincos_at(calf, cali, t0, s0, c0)
    s1, c1 = correct_sincos_at(calf, cali, t0 + 1.0 / SINCOS_RATE, s1, c1)
    fc = fault_code(wf, t)   # online calibration: learns while no other fault is active, corrects when it pays
    s0, c0, s1, c1, changed = learn_sincos(wf[WF_LEARN:], wi[WI_LEARN:], t0, s0, c0, s1, c1,
                                           fc != 0 and fc != F_SENSOR_CHANGED, wf[WF_EN_EST + EST_SPEED] if
                                           wi[WI_EN_VALID] == 1 else np.nan, wf[WF_EN_EST + EST_T])
    if changed:
        raise_fault(wf, wi, F_SENSOR_CHANGED, t)
    _clock_update(wf, WF_SC_OFF, t, t0 + 1.0 / SINCOS_RATE)
    kind = wi[WI_SC_KIND]
    # both samples in, one estimate out: nothing downstream looks at the first sample's estimate
    sincos_push(kind, scf, sci, t0, s0, c0)
    sincos_push(kind, scf, sci, t0 + 1.0 / SINCOS_RATE, s1, c1)
    if sincos_estimate(kind, scf, sci, est):
        k = wf[WF_SC_SCALE]
        est[EST_SPEED] *= k
        est[EST_ACCEL] *= k * k
        _copy(est, wf, WF_SC_EST)
        wi[WI_SC_VALID] = 1
        wi[WI_CNT + C_ESTIMATES] += 1
    # the online sensor model sees the corrected samples (what the estimator sees)
    p = wi[WI_DIAG_POS]
    wf[WF_DIAG_SIN + p], wf[WF_DIAG_COS + p] = s0, c0
    p = (p + 1) % DIAG_WINDOW
    wf[WF_DIAG_SIN + p], wf[WF_DIAG_COS + p] = s1, c1
    wi[WI_DIAG_POS] = (p + 1) % DIAG_WINDOW
    wi[WI_DIAG_N] = min(DIAG_WINDOW, wi[WI_DIAG_N] + 2)
    wf[WF_SC_ARRIVAL] = t
    if wi[WI_SC_VALID] == 1:
        # with a radius_revolution calibration this is r / g: the correction divided both channels by the
        # expected once-per-revolution amplitude g, so an eccentric magnet is judged against its own radius
        r = wf[WF_SC_EST + EST_RADIUS]
        if r < LOS_RADIUS:
            raise_fault(wf, wi, F_LOS, t)
        elif not (RAD_LO <= r <= RAD_HI):
            raise_fault(wf, wi, F_DEGRADED, t)
        if _diverged(wf, wi, WF_SC_EST, t):
            # recovery rule: a diverged estimator restarts from fresh samples (its state is not trusted)
            sincos_reset(kind, scf, sci)
            wi[WI_SC_VALID] = 0
            wi[WI_CNT + C_RESTARTS] += 1
    if wi[WI_MODE] == MODE_FUSED:
        _fused_on_sincos(wf, wi)
    _check_agreement(wf, wi, t)


@njit
def on_encoder(wf, wi, enf, eni, calf, cali, est, t, edge_count, last_edge_time, frame_time, gap, resync):
    """One ENC frame of this wheel (unwrapped count, ECU times in s), arrived at bus time ``t``."""
    wi[WI_CNT + C_ENCODER_FRAMES] += 1
    kind = wi[WI_EN_KIND]
    if _second_active(wf, WF_EN_SECOND, t):
        # two senders on this id (see on_sincos): the tone wheel's history is void until it ends
        encoder_reset(kind, enf, eni)
        wi[WI_EN_VALID] = 0
        wi[WI_PREV_VALID] = 0
        wf[WF_EN_OMEGA] = np.nan
        wf[WF_EN_ARRIVAL] = t
        _check_agreement(wf, wi, t)
        return
    if resync:
        # a restarted ECU: new time base, and its edge count says nothing about the old one
        wf[WF_EN_OFF] = np.nan
        encoder_reset(kind, enf, eni)
        wi[WI_EN_VALID] = 0
        wi[WI_PREV_VALID] = 0
        wf[WF_EN_OMEGA] = np.nan
        raise_fault(wf, wi, F_GAP, t)
        wi[WI_CNT + C_RESTARTS] += 1
    if wi[WI_PREV_VALID] == 1:
        edges = edge_count - wi[WI_PREV_COUNT]
        span = frame_time - wf[WF_PREV_FRAME]
        max_edges = MAX_PLAUSIBLE_SPEED * wi[WI_PPR] / TWO_PI * span + 2
        if edges > max_edges or last_edge_time < wf[WF_PREV_LAST] or last_edge_time > frame_time:
            # Faster than any wheel turns, or edge time running backwards: do not believe it.
            raise_fault(wf, wi, F_IMPLAUSIBLE, t)
            wi[WI_CNT + C_IMPLAUSIBLE] += 1
            encoder_reset(kind, enf, eni)
            wi[WI_EN_VALID] = 0
            wf[WF_EN_OMEGA] = np.nan
            wi[WI_PREV_COUNT], wf[WF_PREV_LAST], wf[WF_PREV_FRAME] = edge_count, last_edge_time, frame_time
            wf[WF_EN_ARRIVAL] = t
            return
    if gap != 0:
        # MT and TSA work on edge counts and times, so a lost ENC frame only widens one window: bridged.
        raise_fault(wf, wi, F_GAP, t)
        wi[WI_CNT + C_BRIDGED] += 1
    wi[WI_PREV_VALID] = 1
    wi[WI_PREV_COUNT], wf[WF_PREV_LAST], wf[WF_PREV_FRAME] = edge_count, last_edge_time, frame_time
    wf[WF_EDGE_AGE] = frame_time - last_edge_time
    _clock_update(wf, WF_EN_OFF, t, frame_time)
    le, ft = correct_encoder(calf, cali, edge_count, last_edge_time, frame_time, wf[WF_EN_OMEGA])
    # online tone-wheel calibration: learns from the calibrated edge times, corrects them once it pays; it
    # follows the Sin-Cos calibration's switch (one switch for the online calibration)
    fc = fault_code(wf, t)
    wi[WI_PITCH + PI_ENABLED] = wi[WI_LEARN + LI_ENABLED]
    le, ft, n, changed = learn_pitch(wf[WF_PITCH:], wi[WI_PITCH:], wi[WI_PPR], edge_count, le, ft, wf[WF_EN_OMEGA],
                                     fc != 0 and fc != F_SENSOR_CHANGED, wf[WF_SC_EST + EST_SPEED] if
                                     wi[WI_SC_VALID] == 1 else np.nan, resync)
    if changed:
        raise_fault(wf, wi, F_SENSOR_CHANGED, t)
    new = encoder_update(kind, enf, eni, n, le, ft, est)
    wi[WI_EN_NEW] = 1 if new else 0
    if new:
        _copy(est, wf, WF_EN_EST)
        wi[WI_EN_VALID] = 1
        if math.isfinite(est[EST_SPEED]):
            wf[WF_EN_OMEGA] = est[EST_SPEED]
        if est[EST_STALE] == 0.0:
            wi[WI_CNT + C_ESTIMATES] += 1
            _diverged(wf, wi, WF_EN_EST, t)
    wf[WF_EN_ARRIVAL] = t
    if wi[WI_MODE] == MODE_FUSED:
        fused_on_encoder(wi[WI_FUSED:WI_FUSED + POLICY_SIZE], wf[WF_FU_EST:WF_FU_EST + EST_SIZE], new,
                         wf[WF_EN_EST:WF_EN_EST + EST_SIZE], FUSED_STALE_FRAMES)
    _check_agreement(wf, wi, t)


@njit
def _check_agreement(wf, wi, t):
    if wi[WI_SC_VALID] == 0 or wi[WI_EN_VALID] == 0 or not math.isfinite(wf[WF_SC_EST + EST_SPEED]) or \
            not math.isfinite(wf[WF_EN_EST + EST_SPEED]):
        wf[WF_DIS_SINCE] = np.nan
        return
    if wf[WF_EN_EST + EST_STALE] != 0.0 or wi[WI_EN_NEW] == 0:
        # the tone wheel holds an old value, or its newest frame said nothing new (between calculations):
        # nothing to compare, keep the verdict running
        return
    # Compare at the encoder estimate's instant (bus clock), extrapolating the Sin-Cos value.
    t_sc = _to_bus(wf, WF_SC_OFF, wf[WF_SC_EST + EST_T]) - wf[WF_SENSOR_LAG]
    t_en = _to_bus(wf, WF_EN_OFF, wf[WF_EN_EST + EST_T])
    if abs(t_en - t_sc) > DISAGREE_MAX_LAG:
        return  # the encoder value averages over a long window (slow wheel): not comparable to an instant
    a = wf[WF_SC_EST + EST_ACCEL]
    a = a if math.isfinite(a) else 0.0
    predicted = abs(wf[WF_SC_EST + EST_SPEED] + a * (t_en - t_sc))
    en = wf[WF_EN_EST + EST_SPEED]
    if abs(predicted - en) > max(DISAGREE_ABS, DISAGREE_REL * max(predicted, en)):
        if not (wf[WF_DIS_SINCE] == wf[WF_DIS_SINCE]):
            wf[WF_DIS_SINCE] = t
            wi[WI_DIS_N] = 0
        en_t = wf[WF_EN_EST + EST_T]
        if en_t != wf[WF_DIS_LAST]:
            wi[WI_DIS_N] += 1
        wf[WF_DIS_LAST] = en_t
        # persistent over time *and* over several independent encoder updates, not one noisy pair
        if t - wf[WF_DIS_SINCE] >= DISAGREE_TIME and wi[WI_DIS_N] >= 4:
            raise_fault(wf, wi, F_DISAGREE, t)
    else:
        wf[WF_DIS_SINCE] = np.nan


# ---------------------------------------------------------------- outputs
@njit
def _candidate(wf, wi, name, sc_fresh, en_fresh):
    """(estimate slot base or -1, fresh, clock slot) of one candidate in the selection order."""
    if name == SRC_SINCOS:
        return (WF_SC_EST if wi[WI_SC_VALID] == 1 else -1), sc_fresh, WF_SC_OFF, SRC_SINCOS
    if name == SRC_ENCODER:
        return (WF_EN_EST if wi[WI_EN_VALID] == 1 else -1), en_fresh, WF_EN_OFF, SRC_ENCODER
    src = wi[WI_FU_SRC]   # fused: fresh by the stream its value came from
    if src == SRC_SINCOS:
        return WF_FU_EST, sc_fresh, WF_SC_OFF, SRC_SINCOS
    if src == SRC_ENCODER:
        return WF_FU_EST, en_fresh, WF_EN_OFF, SRC_ENCODER
    return -1, False, WF_SC_OFF, SRC_NONE


@njit
def output(wf, wi, now, out):
    """The value to send at bus time ``now`` and its Quality, into ``out`` (O_* slots)."""
    timeout = wf[WF_STALE_TIMEOUT]
    sc_arr, en_arr = wf[WF_SC_ARRIVAL], wf[WF_EN_ARRIVAL]
    has_sc, has_en = wi[WI_HAS_SC] == 1, wi[WI_HAS_EN] == 1
    sc_fresh = sc_arr == sc_arr and now - sc_arr <= timeout
    en_fresh = en_arr == en_arr and now - en_arr <= timeout
    started = wf[WF_START] if wf[WF_START] == wf[WF_START] else now
    if (has_sc and not sc_fresh and (sc_arr == sc_arr or now - started > STARTUP_ALLOWANCE)) or \
            (has_en and not en_fresh and (en_arr == en_arr or now - started > STARTUP_ALLOWANCE)):
        raise_fault(wf, wi, F_STALE, now)
    active = any_fault(wf, now)
    sincos_bad = active and (fault_active(wf, F_LOS, now) or fault_active(wf, F_DIVERGENCE, now)
                             or _second_active(wf, WF_SC_SECOND, now))
    encoder_bad = _second_active(wf, WF_EN_SECOND, now)
    mode = wi[WI_MODE]
    for rank in range(3):
        if mode == MODE_SINCOS:
            name = SRC_SINCOS if rank == 0 else SRC_ENCODER
        elif mode == MODE_ENCODER:
            name = SRC_ENCODER if rank == 0 else SRC_SINCOS
        else:
            name = SRC_NONE if rank == 0 else (SRC_SINCOS if rank == 1 else SRC_ENCODER)
        if rank == 2 and mode != MODE_FUSED:
            break
        base, fresh, clock, src = _candidate(wf, wi, name, sc_fresh, en_fresh)
        if base < 0 or not fresh or not math.isfinite(wf[base + EST_SPEED]):
            continue
        if (sincos_bad and src == SRC_SINCOS) or (encoder_bad and src == SRC_ENCODER):
            continue  # that sensor's signal is not believable: fall back to the other sensor
        held = wf[base + EST_STALE] != 0.0
        q = QUALITY_VALID if rank == 0 and not active and not held else QUALITY_DEGRADED
        out[O_SPEED], out[O_ACCEL], out[O_QUALITY] = wf[base + EST_SPEED], wf[base + EST_ACCEL], q
        out[O_SOURCE], out[O_T], out[O_HELD] = src, _to_bus(wf, clock, wf[base + EST_T]), 1.0 if held else 0.0
        return
    warming = (has_sc and sc_fresh and wi[WI_SC_VALID] == 0) or (has_en and en_fresh and wi[WI_EN_VALID] == 0)
    if sincos_bad or encoder_bad or fault_active(wf, F_STALE, now):
        q = QUALITY_INVALID
    elif warming or now - started <= STARTUP_ALLOWANCE:
        q = QUALITY_INITIALISING   # first samples, or re-filling the window after a restart
    else:
        q = QUALITY_INVALID
    out[O_SPEED], out[O_ACCEL], out[O_QUALITY] = np.nan, np.nan, q
    out[O_SOURCE], out[O_T], out[O_HELD] = SRC_NONE, np.nan, 0.0


@njit
def linear_speed(wf, wi, now, out) -> float:
    """|peripheral speed| of the best output in m/s, NaN when it is not valid or degraded."""
    output(wf, wi, now, out)
    if out[O_QUALITY] <= QUALITY_DEGRADED and math.isfinite(out[O_SPEED]):
        return wf[WF_RADIUS] * abs(out[O_SPEED])
    return np.nan


@njit
def lock_speed_input(wf, wi, now, out) -> float:
    """The wheel's signed peripheral speed for the lock detector, from every sensor the wheel has.

    The output's value when it is fresh information; else a fresh Sin-Cos estimate (an encoder primary
    holding its last value when edges stop - exactly when a wheel locks); else, with a tone wheel alone,
    the bound its silence gives: no edge for ``age`` s means |omega| < (2 pi / ppr) / age, so a wheel
    whose edges stop is below ``lock-speed`` after (2 pi / ppr) R / lock-speed (131 ms at 48 ppr,
    R 0.30 m, 0.3 m/s). NaN when nothing can be said."""
    output(wf, wi, now, out)
    q = out[O_QUALITY]
    if q <= QUALITY_DEGRADED and out[O_HELD] == 0.0:
        return wf[WF_RADIUS] * out[O_SPEED]
    sc_arr = wf[WF_SC_ARRIVAL]
    if wi[WI_SC_VALID] == 1 and sc_arr == sc_arr and now - sc_arr <= wf[WF_STALE_TIMEOUT] and \
            math.isfinite(wf[WF_SC_EST + EST_SPEED]) and not fault_active(wf, F_LOS, now) and \
            not fault_active(wf, F_DIVERGENCE, now):
        return wf[WF_RADIUS] * wf[WF_SC_EST + EST_SPEED]
    en_arr = wf[WF_EN_ARRIVAL]
    if q <= QUALITY_DEGRADED and out[O_HELD] != 0.0 and en_arr == en_arr and now - en_arr <= wf[WF_STALE_TIMEOUT]:
        # time since the newest edge, on the bus clock: its age at the newest frame plus the time since
        age = wf[WF_EDGE_AGE] + max(0.0, now - en_arr)
        if age > 0.0:
            bound = wf[WF_RADIUS] * (TWO_PI / wi[WI_PPR]) / age
            if bound < wf[WF_LOCK_SPEED]:
                return bound
    return np.nan


@njit
def update_lock(wf, wi, now, reference, out) -> bool:
    """Step the lock detector (``gateway.lock``'s rules) with the wheel's speed; True when Locked changed.

    ``reference`` is the vehicle's reference speed in m/s (NaN = none)."""
    lin = lock_speed_input(wf, wi, now, out)
    v = reference
    w = abs(lin) if math.isfinite(lin) else np.nan
    if math.isfinite(v) and v > wf[WF_SLIP_MIN] and math.isfinite(lin):
        wf[WF_SLIP] = 100.0 * (lin - v) / v
    else:
        wf[WF_SLIP] = np.nan
    was = wi[WI_LOCKED]
    if not math.isfinite(w) or not math.isfinite(v):
        pass  # nothing new to decide on: hold the state
    elif was == 0:
        if w < wf[WF_LOCK_SPEED] and v > wf[WF_MOVING_SPEED]:
            wi[WI_LOCKED] = 1
            wf[WF_LOCK_SINCE] = now
    elif w > wf[WF_RELEASE_SPEED] or v < wf[WF_MOVING_SPEED] - 0.5:
        wi[WI_LOCKED] = 0
        wf[WF_LOCK_SINCE] = np.nan
    return wi[WI_LOCKED] != was


@njit
def locked_time_ms(wf, wi, t) -> float:
    if wi[WI_LOCKED] == 0 or not (wf[WF_LOCK_SINCE] == wf[WF_LOCK_SINCE]):
        return 0.0
    return 1000.0 * max(0.0, t - wf[WF_LOCK_SINCE])


@njit
def sensor_model(wf, wi, model, work) -> None:
    """The online Sin-Cos ellipse fit over the last DIAG_WINDOW samples into ``model`` (NaN where none)."""
    n = wi[WI_DIAG_N]
    start = wi[WI_DIAG_POS] if n == DIAG_WINDOW else 0    # a full ring's oldest sample is where the next goes
    ellipse_fit_ring(wf[WF_DIAG_SIN:WF_DIAG_SIN + DIAG_WINDOW], wf[WF_DIAG_COS:WF_DIAG_COS + DIAG_WINDOW],
                     start, n, model, work)
