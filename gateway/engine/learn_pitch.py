"""Online tone-wheel calibration: the per-tooth angle error table (pitch errors + eccentricity) learned while driving.

Each ENC frame gives one (edge count, time of the last counted edge) pair. The tooth of that edge is kept by
this module (``PI_POS``: the boundary index of the newest edge, advanced by the frame's edges in the wheel's
direction - the Sin-Cos speed's sign where the wheel has one; a non-directional pick-up counts up either way,
and the first edge after a reversal crosses the boundary crossed last), so it survives stops, reversals,
lost frames and the 16-bit counter's wrap (65536 is not a multiple of ppr: ``decode`` unwraps the count).

Smooth motion = the time-stamping algorithm's local polynomial (Aguado-Rojas et al. 2020, eq. (1)-(2), m = 2):
``theta(t) = p2 t^2 + p1 t + p0`` fitted by least squares to the pairs of three whole consecutive
revolutions, angle = nominal tooth angle + the table learned so far. Three whole revolutions, and the residual
taken in the middle one only: every tooth is in the window the same number of times, so the table's own
errors barely leak into the fit (what leaks is removed by the iteration: the fit is always made with the
current table, its fixed point is the true table), and a constant acceleration is followed exactly. The
residual ``rho = theta_fit(t_j) - (n_j pitch + e_k)`` is the remaining angle error of tooth k; ``e_k + rho``
is one measurement of it. Why not the paper's normalised RLS of Fourier coefficients (eq. (11)-(13)) on the
speed: that needs a high-pass filter that real speed changes leak through, and M harmonics cannot describe
random pitch errors of 48 teeth (M = 24 would be needed); the per-tooth table is what ``correct_encoder``
applies anyway.

Per tooth, an exponentially weighted mean of its measurements (scalar RLS with forgetting ``LAMBDA`` per
measurement) and their weighted scatter; its sigma = sqrt(scatter / W^2) (conservative under forgetting).
After each revolution the table's mean is removed (the pitch errors of a revolution sum to zero; a common
angle is a time shift, not an error).

Gates: a revolution lasting at most ``MAX_REV_TIME`` (a well-posed fit: wheel moving) with at least
``MIN_REV_PAIRS`` pairs, a fitted speed at most ``MAX_SPEED`` (1 us edge-time quantisation times the speed
under half ``MIN_EFFECT``), the window's fit residual RMS at most ``MAX_RESIDUAL`` (real motion the
quadratic cannot follow - a torsional oscillation, ABS cycling - shows in both sensors and is not learned:
the window is dropped), no fault active other than SENSOR_CHANGED, contiguous frames, no reversal inside.

Edge count jumps not explained by the speed (an ECU restart, frames lost beyond ``JUMP_EDGES`` + 25 %) lose
the tooth phase: the table is not applied, residuals against no table are collected for ``SEARCH_REVS``
revolutions and the phase is re-found by circular correlation with the learned table; an ambiguous
correlation (best below ``MIN_CORRELATION`` or within ``CORRELATION_MARGIN`` of the second best) restarts
learning.

Applied only when significant: every tooth measured ``MIN_W`` times, chi^2 = sum (e_k / sigma_k)^2 above
ppr + ``K_CHI`` sqrt(2 ppr), and the table's RMS above ``MIN_EFFECT``. Through the offline calibration's
kernel (``calibration.correct_encoder``), on the calibrated edge time: this module's ``pf[PF_ENC:]`` /
``pi[PI_ENC:]`` are a correction state of that kernel (scale 1, the learned table).

Safety, as ``gateway.engine.learn``: the learned table is first a candidate. Per frame, the speed over the
last two pairs without it and with it (the "beside" estimates); per revolution their mean square disagreement
with the Sin-Cos speed decides (where the wheel has a valid one), else their smoothness (squared first
differences: real motion adds to both alike). Applied after ``PROVE_REVS`` revolutions in a row better;
``WORSE_REVS`` in a row worse than none by ``WORSE_MARGIN`` withdraw it (counter ``withdrawn``), learning
restarts and nothing is applied for ``HOLDOFF_REVS`` (doubled with each further withdrawal). A sensor change:
once the table is significant, a revolution whose residuals are on average more than ``K_JUMP`` of their
expected scatter (plus ``JUMP_FLOOR``), ``JUMP_REVS`` in a row, restarts learning (counter ``restarts``) and
the wheel step raises SENSOR_CHANGED for ``ALARM_REVS`` revolutions.

Limit: near a whole number of edges per frame (52 rad/s at 48 ppr: 1.99), or generally where the frames'
sampling aliases a harmonic of the table to a constant (112 rad/s: the 11th), that harmonic is unobservable
for as long as the speed stays there and converges only slowly (2-4e-4 rad after 50 revolutions, beyond the
sigmas); the estimator at that speed samples the teeth the same way and barely sees it either (the speed error
between frames is still more than 90 % removed: tests/test_learning_tonewheel.py, the property test).

State: the wheel's ``wf[WF_PITCH:]`` (``PF_*``) and ``wi[WI_PITCH:]`` (``PI_*``); the slots below
``PF_SAVED_END`` / ``PI_SAVED_END`` are persisted by ``gateway.learning_state``. Learning needs
8 <= ppr <= ``PPR_MAX``. Per ENC frame with a new edge: about 30 flops; once per revolution a fit over the
window's pairs (3 revolutions). Allocation-free.
"""
from __future__ import annotations

import math

from ..calibration import correct_encoder
from ._jit import njit_noalloc as njit

TWO_PI = 2.0 * math.pi
PPR_MAX = 128
PPR_MIN = 8
CAP = 3 * PPR_MAX + 4          # pairs of 3 revolutions when every edge is one frame's (slow wheel)
LAMBDA = 0.97                  # forgetting per measurement of a tooth: about its last 30 measurements
MAX_REV_TIME = 2.0             # s: slower revolutions are not used (wheel below pi rad/s)
MIN_REV_PAIRS = 6              # pairs per revolution for a well-posed fit (about 200 rad/s at 5 ms frames)
MAX_SPEED = 250.0              # rad/s: 1 us quantisation x speed < MIN_EFFECT / 2
MAX_RESIDUAL = 0.008           # rad RMS of the window's fit: more is real motion (or a table far larger)
MIN_EFFECT = 2e-4              # rad RMS of the table: below, its speed error is under the estimators' noise
MIN_W = 2.0                    # measurements per tooth before the table is judged (at 100 rad/s: ~8 revolutions)
K_CHI = 5.0
CONVERGED_SIGMA = 3e-4         # rad: every tooth's sigma below it = state "converged"
K_JUMP = 3.0
JUMP_FLOOR = 5e-4              # rad: what the model does not describe
JUMP_REVS = 2
ALARM_REVS = 5
WORSE_MARGIN = 0.05
WORSE_REVS = 2
PROVE_REVS = 2
HOLDOFF_REVS = 10
MIN_COMPARISONS = 4            # pairs per revolution for a verdict
DECISIVE = 0.25                # a revolution is judged only where the table changes the speeds by at least
                               # this (squared) of their disagreement without it: else the reference's own
                               # error (its instant, strong acceleration, a reversal) would decide by chance
COUNT_MODULUS = 65536              # ICD: EdgeCount is 16 bit, FrameTime 24 bit of 1 us
TIME_MODULUS = 16.777216
JUMP_EDGES = 3                 # edges a frame may bring beyond 1.25 x what the speed explains
SEARCH_REVS = 4
MIN_CORRELATION = 0.6
CORRELATION_MARGIN = 0.2
STATE_NAMES = ("learning", "converged", "withdrawn", "resynchronising")
STATE_LEARNING, STATE_CONVERGED, STATE_WITHDRAWN, STATE_SEARCH = 0, 1, 2, 3

# ---------------------------------------------------------------- float slots
PF_ENC = 0                        # correct_encoder's state: scale 1, then the learned table (ppr slots)
PF_TABLE = PF_ENC + 1
PF_W = PF_TABLE + PPR_MAX         # per tooth: weight (sum of forgetting weights)
PF_S = PF_W + PPR_MAX             # per tooth: weighted scatter of its measurements
PF_SAVED_END = PF_S + PPR_MAX
PF_ZS = PF_SAVED_END              # phase search: residual sums and counts per (new) tooth index
PF_ZN = PF_ZS + PPR_MAX
PF_TMP = PF_ZN + PPR_MAX          # rotation scratch
PF_RING_T = PF_TMP + PPR_MAX      # CAP: edge times of the window's pairs
PF_PREV_FT = PF_RING_T + CAP      # previous frame time (ECU s)
PF_E_RAW, PF_E_COR = PF_PREV_FT + 1, PF_PREV_FT + 2        # verdict sums (without, with the table)
PF_W_RAW, PF_W_COR = PF_PREV_FT + 3, PF_PREV_FT + 4        # previous beside speeds (smoothness)
PF_RMS, PF_ECC, PF_CHI2, PF_SIGMA_MAX, PF_FIT_RMS = range(PF_PREV_FT + 5, PF_PREV_FT + 10)   # report
PF_OMEGA = PF_PREV_FT + 10        # speed over the newest two pairs (rad/s; NaN: none)
PF_OUT_LE = PF_PREV_FT + 11       # the edge time handed to the estimator at the previous frame
PF_E_D = PF_PREV_FT + 12          # verdict: sum of the squared differences the table makes
PF_K_JUMP = PF_PREV_FT + 13       # thresholds (inf: the rule is off, which only the tests do)
PF_WORSE_MARGIN = PF_K_JUMP + 1
PF_SIZE = PF_WORSE_MARGIN + 1

# ---------------------------------------------------------------- int slots
PI_ENC = 0                        # correct_encoder's state: ppr, 1 while the table is applied
PI_APPLY = PI_ENC + 1
PI_STATE = 2
PI_PROVEN = 3
PI_REVS = 4                       # revolutions learned since the last restart
PI_NWD = 5                        # withdrawals so far (hold-off doubling)
PI_SAVED_END = 6
PI_PREV_VALID = 6
PI_PREV_COUNT = 7
PI_POS = 8                        # boundary index of the newest edge (tooth = POS mod ppr)
PI_DIR = 9                        # +1 / -1
PI_R0 = 10                        # ring: first pair, count
PI_RN = 11
PI_B0 = 12                        # boundary index where the window's first revolution starts
PI_SEARCH = 13                    # revolutions collected for the phase search
PI_WORSE, PI_BETTER, PI_JUMP, PI_ALARM, PI_HOLDOFF = 14, 15, 16, 17, 18
PI_V_N, PI_V_EDGES, PI_V_SC = 19, 20, 21     # verdict: comparisons, edges since the last one, 1: vs Sin-Cos
PI_W_VALID = 22                   # previous beside speeds valid
PI_ENABLED = 23
PI_OUT_COUNT = 24                 # the edge count handed to the estimator at the previous frame
PI_CNT = 25
COUNTER_NAMES = ("revolutions_learned", "revolutions_rejected", "compared", "withdrawn", "restarts",
                 "resynchronised", "resync_failed")
C_LEARNED, C_REJECTED, C_COMPARED, C_WITHDRAWN, C_RESTARTS, C_RESYNCED, C_RESYNC_FAILED = range(7)
PI_RING_POS = PI_CNT + len(COUNTER_NAMES)    # CAP: boundary indices of the window's pairs
PI_SIZE = PI_RING_POS + CAP


def pitch_arrays(engine, pos: str):
    """(pf, pi): views of the wheel's tone-wheel learning slots in the engine's state arrays."""
    from ..codec import WHEELS
    from . import wheel as W
    w = WHEELS.index(pos)
    return engine.wf[w, W.WF_PITCH:W.WF_PITCH + PF_SIZE], engine.wi[w, W.WI_PITCH:W.WI_PITCH + PI_SIZE]


def pitch_report(engine, pos: str) -> dict:
    """The tone wheel's tooth table: state, whether it is applied, its RMS and first harmonic (eccentricity),
    the largest tooth sigma (rad; None before every tooth is measured: JSON has no inf) and the counters."""
    pf, pi = pitch_arrays(engine, pos)
    smax = float(pf[PF_SIGMA_MAX])
    return {
        "state": STATE_NAMES[int(pi[PI_STATE])], "revolutions": int(pi[PI_REVS]),
        "applied": bool(pi[PI_APPLY]), "table_rms_rad": float(pf[PF_RMS]),
        "eccentricity_rad": float(pf[PF_ECC]), "sigma_max_rad": smax if math.isfinite(smax) else None,
        "counters": {n: int(pi[PI_CNT + j]) for j, n in enumerate(COUNTER_NAMES)},
    }


@njit
def pitch_restart(pf, pi):
    """Forget the learned table (not the counters, the tooth tracking or the hold-off)."""
    for k in range(PPR_MAX):
        pf[PF_TABLE + k] = 0.0
        pf[PF_W + k] = 0.0
        pf[PF_S + k] = 0.0
    pi[PI_APPLY] = 0
    pi[PI_PROVEN] = 0
    pi[PI_REVS] = 0
    pi[PI_WORSE] = 0
    pi[PI_BETTER] = 0
    pi[PI_JUMP] = 0
    pi[PI_SEARCH] = -1
    if pi[PI_STATE] != STATE_WITHDRAWN:
        pi[PI_STATE] = STATE_LEARNING
    pf[PF_RMS] = 0.0
    pf[PF_ECC] = 0.0
    pf[PF_CHI2] = 0.0
    pf[PF_SIGMA_MAX] = math.inf


def pitch_init(pf, pi):
    """A cold start (Python: the wheel's arrays are built once)."""
    pf[:] = 0.0
    pi[:] = 0
    pf[PF_ENC] = 1.0
    pf[PF_PREV_FT] = math.nan
    pf[PF_FIT_RMS] = math.nan
    pf[PF_OMEGA] = math.nan
    pf[PF_K_JUMP] = K_JUMP
    pf[PF_WORSE_MARGIN] = WORSE_MARGIN
    pi[PI_DIR] = 1
    pi[PI_ENABLED] = 1
    pi[PI_OUT_COUNT] = -1
    pitch_restart(pf, pi)


@njit
def _clear_window(pi):
    pi[PI_RN] = 0
    pi[PI_R0] = 0
    pi[PI_W_VALID] = 0


@njit
def _table_stats(pf, pi, ppr) -> bool:
    """Mean removal, report values; True when the table is significant."""
    m = 0.0
    for k in range(ppr):
        m += pf[PF_TABLE + k]
    m /= ppr
    ss = chi2 = smax = c1 = s1 = 0.0
    all_seen = True
    for k in range(ppr):
        pf[PF_TABLE + k] -= m
        e = pf[PF_TABLE + k]
        w = pf[PF_W + k]
        ss += e * e
        if w < MIN_W:
            all_seen = False
            smax = math.inf
        else:
            var = pf[PF_S + k] / (w * w) + 1e-14
            chi2 += e * e / var
            smax = max(smax, math.sqrt(var))
        c1 += e * math.cos(TWO_PI * k / ppr)
        s1 += e * math.sin(TWO_PI * k / ppr)
    rms = math.sqrt(ss / ppr)
    pf[PF_RMS] = rms
    pf[PF_ECC] = 2.0 / ppr * math.sqrt(c1 * c1 + s1 * s1)   # first harmonic amplitude: the eccentricity
    pf[PF_CHI2] = chi2
    pf[PF_SIGMA_MAX] = smax
    if pi[PI_STATE] != STATE_WITHDRAWN and pi[PI_STATE] != STATE_SEARCH:
        pi[PI_STATE] = STATE_CONVERGED if smax < CONVERGED_SIGMA else STATE_LEARNING
    return all_seen and chi2 > ppr + K_CHI * math.sqrt(2.0 * ppr) and rms > MIN_EFFECT


@njit
def _significant(pf, pi, ppr) -> bool:
    return pf[PF_SIGMA_MAX] < math.inf and pf[PF_CHI2] > ppr + K_CHI * math.sqrt(2.0 * ppr) and \
        pf[PF_RMS] > MIN_EFFECT and pi[PI_SEARCH] < 0


@njit
def _phase_search(pf, pi, ppr):
    """Circular correlation of the residuals collected since the phase was lost with the learned table."""
    best, second, best_s = -2.0, -2.0, 0
    for s in range(ppr):
        num = na = nb = 0.0
        for k in range(ppr):
            n = pf[PF_ZN + k]
            if n > 0.0:
                z = pf[PF_ZS + k] / n
                e = pf[PF_TABLE + (k + s) % ppr]
                num += z * e
                na += z * z
                nb += e * e
        c = num / math.sqrt(na * nb) if na > 0.0 and nb > 0.0 else -1.0
        if c > best:
            second, best, best_s = best, c, s
        elif c > second:
            second = c
    pi[PI_SEARCH] = -1
    if best >= MIN_CORRELATION and best - second >= CORRELATION_MARGIN:
        for base in (PF_TABLE, PF_W, PF_S):      # new index k is old index k + s
            for k in range(ppr):
                pf[PF_TMP + k] = pf[base + (k + best_s) % ppr]
            for k in range(ppr):
                pf[base + k] = pf[PF_TMP + k]
        pi[PI_CNT + C_RESYNCED] += 1
        pi[PI_STATE] = STATE_LEARNING
    else:
        pi[PI_CNT + C_RESYNC_FAILED] += 1
        pi[PI_STATE] = STATE_LEARNING
        pitch_restart(pf, pi)


@njit
def _lose_phase(pf, pi, ppr):
    """The tooth phase is uncertain: re-find it by correlation with a significant table, else learn anew."""
    _clear_window(pi)
    if pi[PI_SEARCH] >= 0 or _significant(pf, pi, ppr):
        pi[PI_SEARCH] = 0
        pi[PI_STATE] = STATE_SEARCH
        for k in range(ppr):
            pf[PF_ZS + k] = 0.0
            pf[PF_ZN + k] = 0.0
    else:
        pitch_restart(pf, pi)


@njit
def _process_window(pf, pi, ppr, pitch):
    """The window holds three whole revolutions: fit, learn the middle one's teeth, judge a sensor change."""
    r0, n = pi[PI_R0], pi[PI_RN]
    b0, d = pi[PI_B0], pi[PI_DIR]
    searching = pi[PI_SEARCH] >= 0
    t_first = pf[PF_RING_T + r0]
    t_last = pf[PF_RING_T + (r0 + n - 1) % CAP]
    tm, h = 0.5 * (t_first + t_last), 0.5 * (t_last - t_first)
    # revolutions' pair counts and durations
    ok = h > 0.0
    for rev in range(3):
        cnt, ta, tb = 0, math.inf, -math.inf
        for j in range(n):
            q = (r0 + j) % CAP
            if (pi[PI_RING_POS + q] - b0) * d // ppr == rev:
                cnt += 1
                ta = min(ta, pf[PF_RING_T + q])
                tb = max(tb, pf[PF_RING_T + q])
        if cnt < MIN_REV_PAIRS or tb - ta > MAX_REV_TIME:
            ok = False
    if not ok:
        pi[PI_CNT + C_REJECTED] += 1
        return
    s0 = s1 = s2 = s3 = s4 = y0 = y1 = y2 = 0.0
    for j in range(n):
        q = (r0 + j) % CAP
        p = pi[PI_RING_POS + q]
        tau = (pf[PF_RING_T + q] - tm) / h
        y = (p - b0) * pitch + (0.0 if searching else pf[PF_TABLE + p % ppr])
        t2 = tau * tau
        s0 += 1.0
        s1 += tau
        s2 += t2
        s3 += t2 * tau
        s4 += t2 * t2
        y0 += y
        y1 += tau * y
        y2 += t2 * y
    # normal equations [s0 s1 s2; s1 s2 s3; s2 s3 s4] x = [y0 y1 y2], Cramer's rule
    det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2)
    if not (abs(det) > 1e-12 * s0 * s0 * s0):
        pi[PI_CNT + C_REJECTED] += 1
        return
    a0 = (y0 * (s2 * s4 - s3 * s3) - s1 * (y1 * s4 - s3 * y2) + s2 * (y1 * s3 - s2 * y2)) / det
    a1 = (s0 * (y1 * s4 - y2 * s3) - y0 * (s1 * s4 - s3 * s2) + s2 * (s1 * y2 - y1 * s2)) / det
    a2 = (s0 * (s2 * y2 - s3 * y1) - s1 * (s1 * y2 - y1 * s2) + y0 * (s1 * s3 - s2 * s2)) / det
    rr = 0.0
    for j in range(n):
        q = (r0 + j) % CAP
        p = pi[PI_RING_POS + q]
        tau = (pf[PF_RING_T + q] - tm) / h
        y = (p - b0) * pitch + (0.0 if searching else pf[PF_TABLE + p % ppr])
        rho = a0 + tau * (a1 + tau * a2) - y
        rr += rho * rho
    fit_rms = math.sqrt(rr / max(1.0, n - 3.0))
    pf[PF_FIT_RMS] = fit_rms
    omega = abs(a1 / h)
    if fit_rms > MAX_RESIDUAL or omega > MAX_SPEED:
        pi[PI_CNT + C_REJECTED] += 1    # real motion the polynomial cannot follow, or too fast: not learned
        return
    significant = _significant(pf, pi, ppr)
    # the middle revolution: measurements of its teeth
    jump_sum, jump_n = 0.0, 0
    for j in range(n):
        q = (r0 + j) % CAP
        p = pi[PI_RING_POS + q]
        if (p - b0) * d // ppr != 1:
            continue
        k = p % ppr
        tau = (pf[PF_RING_T + q] - tm) / h
        if searching:
            rho = a0 + tau * (a1 + tau * a2) - (p - b0) * pitch
            pf[PF_ZS + k] += rho
            pf[PF_ZN + k] += 1.0
            continue
        y = (p - b0) * pitch + pf[PF_TABLE + k]
        rho = a0 + tau * (a1 + tau * a2) - y
        w = pf[PF_W + k]
        if significant and w >= MIN_W:
            jump_sum += rho * rho / (pf[PF_S + k] / w + JUMP_FLOOR * JUMP_FLOOR)
            jump_n += 1
        # exponentially weighted mean and scatter of this tooth's measurements z = e_k + rho (West's update)
        w_new = LAMBDA * w + 1.0
        e_old = pf[PF_TABLE + k]
        z = e_old + rho
        e_new = e_old + (z - e_old) / w_new
        pf[PF_S + k] = LAMBDA * pf[PF_S + k] + (z - e_old) * (z - e_new)
        pf[PF_TABLE + k] = e_new
        pf[PF_W + k] = w_new
    if searching:
        pi[PI_SEARCH] += 1
        if pi[PI_SEARCH] >= SEARCH_REVS:
            _phase_search(pf, pi, ppr)
            for k in range(ppr):
                pf[PF_ZS + k] = 0.0
                pf[PF_ZN + k] = 0.0
        return
    pi[PI_REVS] += 1
    pi[PI_CNT + C_LEARNED] += 1
    if pi[PI_ALARM] > 0:
        pi[PI_ALARM] -= 1
    if jump_n >= MIN_REV_PAIRS and jump_sum / jump_n > pf[PF_K_JUMP] * pf[PF_K_JUMP]:
        pi[PI_JUMP] += 1
        if pi[PI_JUMP] >= JUMP_REVS:   # a changed sensor: learn it from nothing, say so
            pi[PI_CNT + C_RESTARTS] += 1
            pi[PI_ALARM] = ALARM_REVS
            pitch_restart(pf, pi)
    else:
        pi[PI_JUMP] = 0
    _table_stats(pf, pi, ppr)


@njit
def _verdict(pf, pi, ppr):
    """Once per revolution of comparisons: the candidate table against none (module docstring)."""
    n = pi[PI_V_N]
    e_raw, e_cor, e_d = pf[PF_E_RAW], pf[PF_E_COR], pf[PF_E_D]
    pi[PI_V_N] = 0
    pi[PI_V_EDGES] = 0
    pf[PF_E_RAW] = 0.0
    pf[PF_E_COR] = 0.0
    pf[PF_E_D] = 0.0
    if pi[PI_HOLDOFF] > 0:
        pi[PI_HOLDOFF] -= 1
        if pi[PI_HOLDOFF] == 0 and pi[PI_STATE] == STATE_WITHDRAWN:
            pi[PI_STATE] = STATE_LEARNING
        return
    if n < MIN_COMPARISONS or not _significant(pf, pi, ppr) or e_d < DECISIVE * e_raw:
        return
    pi[PI_CNT + C_COMPARED] += 1
    if e_cor > (1.0 + pf[PF_WORSE_MARGIN]) * e_raw:
        pi[PI_BETTER] = 0
        pi[PI_WORSE] += 1
        if pi[PI_WORSE] >= WORSE_REVS:
            pi[PI_CNT + C_WITHDRAWN] += 1
            pi[PI_HOLDOFF] = HOLDOFF_REVS * (1 << min(pi[PI_NWD], 6))
            pi[PI_NWD] += 1
            pi[PI_STATE] = STATE_WITHDRAWN
            pitch_restart(pf, pi)
    else:
        pi[PI_WORSE] = 0
        if e_cor < e_raw:
            pi[PI_BETTER] += 1
            if pi[PI_BETTER] >= PROVE_REVS:
                pi[PI_PROVEN] = 1
        else:
            pi[PI_BETTER] = 0


@njit
def learn_pitch(pf, pi, ppr, edge_count, last_edge_time, frame_time, omega, blocked, sc_speed, resync):
    """One ENC frame (unwrapped count, calibrated ECU times): learn, and correct the edge time by the table
    when it is applied. ``omega`` = the encoder's previous speed (NaN: none), ``blocked`` = a fault other
    than SENSOR_CHANGED is active, ``sc_speed`` = the wheel's valid Sin-Cos speed (NaN: none), ``resync`` =
    the sensor ECU restarted (its edge count says nothing about the old one).
    Returns (last_edge_time, frame_time, edge_count, alarm) for the estimator: an edge whose ideal instant is
    after the frame is not counted yet (the previous one is handed on); alarm = raise SENSOR_CHANGED."""
    if pi[PI_ENABLED] == 0 or ppr < PPR_MIN or ppr > PPR_MAX:
        return last_edge_time, frame_time, edge_count, False
    pitch = TWO_PI / ppr
    pi[PI_ENC] = ppr
    edges = 1 if pi[PI_RN] == 0 else 0
    jump = False
    if pi[PI_PREV_VALID] == 1:
        edges = edge_count - pi[PI_PREV_COUNT]
        span = frame_time - pf[PF_PREV_FT]
        if resync:
            # a new epoch of the decoder (a silence, or an ECU restart): count and time start from their raw
            # values; a pick-up that kept counting is congruent with the old count and time
            edges = (edge_count - pi[PI_PREV_COUNT]) % COUNT_MODULUS
            span = (frame_time - pf[PF_PREV_FT]) % TIME_MODULUS
        w = omega if math.isfinite(omega) else pf[PF_OMEGA]
        expected = abs(w) * span / pitch if math.isfinite(w) else math.nan
        jump = edges < 0 or span < 0.0 or (edges > ppr if not math.isfinite(expected) else
                                            edges > 1.25 * expected + JUMP_EDGES)
    if jump:
        # the tooth phase is lost (ECU restart, frames lost beyond what the speed explains): re-find it
        _lose_phase(pf, pi, ppr)
        edges = 1
    pi[PI_PREV_VALID] = 1
    pi[PI_PREV_COUNT] = edge_count
    pf[PF_PREV_FT] = frame_time
    if blocked:
        _clear_window(pi)
    if edges > 0:
        d = pi[PI_DIR]
        if sc_speed == sc_speed and abs(sc_speed) > 0.5:
            d = 1 if sc_speed > 0.0 else -1
        if d != pi[PI_DIR]:
            # the first edge after a reversal is the boundary crossed last - but the Sin-Cos sign comes late at
            # the turning point, where the edges that decide it are: the phase is checked again
            pi[PI_POS] += d * (edges - 1)
            pi[PI_DIR] = d
            _lose_phase(pf, pi, ppr)
        else:
            pi[PI_POS] += d * edges
        pos = pi[PI_POS]
        k = pos % ppr
        r0, n = pi[PI_R0], pi[PI_RN]
        if n > 0:
            q = (r0 + n - 1) % CAP
            if last_edge_time > pf[PF_RING_T + q]:
                pf[PF_OMEGA] = abs((pos - pi[PI_RING_POS + q]) * pitch / (last_edge_time - pf[PF_RING_T + q]))
        if n > 0:
            q = (r0 + n - 1) % CAP
            if last_edge_time - pf[PF_RING_T + q] > MAX_REV_TIME:
                _clear_window(pi)
                n = 0
        if n > 0 and not blocked:
            # the beside speeds over the last two pairs, without and with the table
            q = (r0 + n - 1) % CAP
            p0 = pi[PI_RING_POS + q]
            dt = last_edge_time - pf[PF_RING_T + q]
            if dt > 0.0 and _significant(pf, pi, ppr):
                w_raw = abs((pos - p0) * pitch / dt)
                w_cor = abs(((pos - p0) * pitch + pf[PF_TABLE + k] - pf[PF_TABLE + p0 % ppr]) / dt)
                sc = abs(sc_speed) if sc_speed == sc_speed else math.nan
                if sc == sc:
                    pf[PF_E_RAW] += (w_raw - sc) ** 2
                    pf[PF_E_COR] += (w_cor - sc) ** 2
                    pf[PF_E_D] += (w_cor - w_raw) ** 2
                    pi[PI_V_N] += 1
                elif pi[PI_W_VALID] == 1:
                    pf[PF_E_RAW] += (w_raw - pf[PF_W_RAW]) ** 2
                    pf[PF_E_COR] += (w_cor - pf[PF_W_COR]) ** 2
                    pf[PF_E_D] += (w_cor - w_raw - pf[PF_W_COR] + pf[PF_W_RAW]) ** 2
                    pi[PI_V_N] += 1
                pf[PF_W_RAW], pf[PF_W_COR] = w_raw, w_cor
                pi[PI_W_VALID] = 1
            pi[PI_V_EDGES] += abs(pos - p0)
            if pi[PI_V_EDGES] >= ppr:
                _verdict(pf, pi, ppr)
        if not blocked:
            if n == 0:
                pi[PI_B0] = pos
            elif (pos - pi[PI_B0]) * d // ppr >= 3:
                _process_window(pf, pi, ppr, pitch)
                # drop the first revolution (and anything before the new first one)
                b1 = pi[PI_B0] + d * ppr
                while n > 0 and (pi[PI_RING_POS + r0] - b1) * d < 0:
                    r0 = (r0 + 1) % CAP
                    n -= 1
                pi[PI_B0] = b1
                if (pos - b1) * d // ppr >= 3:     # a frame brought more than a revolution of edges
                    n = 0
                    pi[PI_B0] = pos
            if n >= CAP:
                n = 0
                pi[PI_B0] = pos
            q = (r0 + n) % CAP
            pf[PF_RING_T + q] = last_edge_time
            pi[PI_RING_POS + q] = pos
            pi[PI_R0], pi[PI_RN] = r0, n + 1
    pi[PI_APPLY] = 1 if pi[PI_PROVEN] == 1 and _significant(pf, pi, ppr) else 0
    count_out = edge_count
    le, ft = correct_encoder(pf[PF_ENC:], pi[PI_ENC:], pi[PI_POS] % ppr, last_edge_time, frame_time, omega)
    if pi[PI_APPLY] == 1 and le >= ft and edges >= 1 and math.isfinite(omega) and \
            last_edge_time - pf[PF_TABLE + pi[PI_POS] % ppr] / abs(omega) > ft:
        # the ideal edge comes after the frame (correct_encoder clamped it to the frame time, a speed spike):
        # hand on what the ideal wheel gives - the edge before, at its time if known, else one pitch earlier
        ideal = last_edge_time - pf[PF_TABLE + pi[PI_POS] % ppr] / abs(omega)
        before = pf[PF_OUT_LE] if pi[PI_OUT_COUNT] == edge_count - 1 else ideal - pitch / abs(omega)
        if pi[PI_OUT_COUNT] == edge_count - 1 or (pi[PI_OUT_COUNT] < edge_count - 1 and before > pf[PF_OUT_LE]):
            count_out, le = edge_count - 1, before
    pi[PI_OUT_COUNT] = count_out
    pf[PF_OUT_LE] = le
    return le, ft, count_out, pi[PI_ALARM] > 0
