"""Online Sin-Cos calibration: offset, gain, quadrature, 3rd harmonic and channel delay learned while driving.

Model (the same as ``gateway.sincos_model``, Alcazar Vargas et al. 2021, Fig. 13, plus quadrature):
``Sin = A(1+g_s) sin(th) + o_s``, ``Cos = A(1+g_c) cos(th + q) + o_c``: the samples lie on an ellipse
whatever the wheel does. The tracker fits that ellipse as the conic ``a x^2 + b xy + c y^2 + d x + e y = 1``
(x = Cos, y = Sin, scaled by the nominal 4.5 V) by least squares with exponential forgetting *per electrical
revolution*: the normal equations of each complete revolution are summed first (the batch), and a batch that
passed the gates is folded in as ``N = lambda N + N_batch``. This is recursive least squares with forgetting
(RLS), batched so that every accepted piece of data covers the whole circle: a sample-wise RLS forgets the
far side of the circle while the wheel creeps and becomes ill-posed exactly then.

Why wheel motion is not learned: the ellipse is a property of the sensor, not of the motion - a torsional
oscillation, ABS cycling or any speed profile moves the samples *along* the ellipse, never off it. Only the
coverage can suffer (a revolution swept non-uniformly weighs arcs unequally, which leaves an unbiased fit
unbiased), and the gates keep that in hand:

- a batch is one electrical revolution, unwrapped angle swept by 2 pi, in 1/300 .. 5 s (electrical speed
  about 1.3 .. 300 rad/s; above it too few samples per revolution and the channel delay looks like quadrature);
- no engine fault active at any sample of it (other than this module's own SENSOR_CHANGED), contiguous
  samples (a gap or an ECU restart drops the batch).

Uncertainty: ``cov(x) ~ s^2 N^-1`` with ``s^2`` the weighted residual variance of the conic (conservative
under forgetting: the weights are <= 1), propagated to each physical parameter with a finite-difference
Jacobian of the conic -> (offsets, gains, quadrature) conversion (the conversion ``ellipse_fit_ring`` also
does for WHEEL_DIAG). A parameter is applied only when it is significant, ``|p| > K_SIG sigma`` and larger
than what matters for the speed (``MIN_EFFECT``), and only after ``MIN_HARMONIC_REVS`` accepted revolutions
(the harmonic must be known before the gains and the quadrature can be, and a partial candidate, the offsets
alone beside a large gain ripple, can be judged worse than none); the
applied correction moves to a new value over about half an electrical revolution (a step of the corrected
angle would be a speed spike in the estimator).

Safety (each rule has a test, tests/test_learning_safety.py):

- *beside*: the learned correction is first a *candidate*. The samples without it (the calibrated ones, what
  the gateway uses without learning) and the samples with it run through the same short-window speed
  estimate (angle difference over ``SPEED_WINDOW`` samples). Per revolution their disagreement with the tone
  wheel's speed (mean square, at each new tone-wheel estimate) decides; without a usable tone wheel, their
  smoothness (the speed's variance over the revolution: an angle error periodic in the electrical angle is
  a speed ripple, real motion adds to both alike). Not the radius: geometry alone cannot tell a 90 mV offset
  from a 2 % once-per-revolution amplitude (an eccentric magnet, P = 1), nor a gain mismatch from a 3rd
  harmonic (to first order both give the same curve; their angle errors differ in sign). The candidate is
  applied to the output only after ``PROVE_REVS`` revolutions in a row better than none; a revolution whose
  angle is more than ``ANGLE_CALM`` RMS from a smooth motion (ABS cycling) cannot prove it (the comparison
  then measures the motion), only find it worse. A candidate
  (applied or not) worse than none by ``WORSE_MARGIN`` for ``WORSE_REVS`` revolutions in a row is withdrawn
  at once (counter ``withdrawn``), learning restarts, and nothing is applied for ``HOLDOFF_REVS``
  revolutions (doubled with each further withdrawal).
- *sudden change*: each revolution is also fitted alone; when an offset or a gain of two consecutive
  revolutions differs from the learned one by more than ``K_JUMP`` combined sigmas (plus a floor for what the
  model does not describe; not the quadrature, which a channel delay makes follow the speed), the sensor has
  changed (replaced, magnet moved, connector): learning restarts from the
  newest revolution (counter ``restarts``) and the wheel step raises SENSOR_CHANGED until ``MIN_REVS``
  revolutions have been learned again. A single outlying revolution is dropped, not learned.

3rd harmonic (the simulator's and ``calibration.py``'s model: ``z = c + j s``, ``z += A H exp(3 j th)``,
``H = h_re + j h_im``): least squares on the *angle* per revolution, not an augmented conic. To first order
the harmonic draws the very curve of a gain mismatch and a quadrature error (radius ``1 + h_re cos 2th -
h_im sin 2th`` against ``1 - g cos 2th - (q/2) sin 2th``, ``g = (g_s - g_c)/2``), so no conic, augmented or
not, tells them apart from the samples' geometry; their angle errors differ in sign (``(g + h_re) sin 2th +
(h_im - q/2) cos 2th``). Each revolution's unwrapped angle is fitted as a smooth motion (``1, t, t^2``) plus
the errors ``sin phi, cos phi`` (offsets) and ``sin 2phi, cos 2phi`` (coefficients ``S2``, ``C2``); with that
revolution's ellipse (which reports ``g_e = g - h_re``, ``q_e = q + 2 h_im``): ``h_re = (S2 - g_e)/2``,
``h_im = (C2 + q_e/2)/2``. The learned harmonic is the forgetting-weighted mean of the revolutions' values;
its sigma the larger of the scatter of those values (which holds whatever the residual is: motion that is not
locked to the angle averages out and widens it) and their least-squares sigmas. Applied, it changes what
the gains and the quadrature are (``g = g_e + h_re``, ``q = q_e - 2 h_im``), each through the same gate.
Motion locked to twice the electrical angle (a 2-per-revolution speed ripple, P = 1) is not told apart
from a harmonic by the angle alone: the verdict against the tone wheel withdraws it.

Channel acquisition delay ``tau`` (the cosine sampled ``tau`` after the sine): a quadrature
``q_e = q0 + tau omega_e`` that follows the electrical speed. Each revolution's own quadrature against its
mean electrical speed: a weighted straight-line regression over the revolutions (weights 1/sigma^2 of each
revolution's quadrature, slower forgetting ``LAMBDA_DELAY``), with sigmas from the regression. Observable
only when the speed differs between revolutions (otherwise sigma(tau) is large and it is not applied; the
quadrature alone is corrected, at that speed). Applied when significant: the correction then uses ``q0`` and
``tau``. The quadrature, delay and harmonic corrections are the offline calibration's kernel
(``calibration.correct_quadrature_delay_harmonics``, with its electrical-speed tracker), on a correction
state held in these slots.

State: the wheel's ``wf[WF_LEARN:]`` (``LF_*`` slots) and ``wi[WI_LEARN:]`` (``LI_*``), so the engine's state
arrays hold it (and ``gateway.learning_state`` saves the ``LF_SAVED``/``LI_SAVED`` slots). Allocation-free.
"""
from __future__ import annotations

import math

from ..calibration import (SC_CHANNEL_DELAY, SC_COS_Q, SC_F, SC_HARM, SC_NHARM, SC_OMEGA, SC_ORDERS, SC_PREV,
                           SC_QUADRATURE, SC_SAMPLE_DT, SC_SIN_Q, correct_quadrature_delay_harmonics,
                           reset_sincos_correction)
from ._jit import njit_noalloc as njit

SCALE = 4.5                 # V, the nominal amplitude: conic coordinates are samples / SCALE (conditioning)
DT = 1e-3                   # s between samples
TWO_PI = 2.0 * math.pi
MIN_REV_TIME = TWO_PI / 300.0   # s: electrical revolutions faster than 300 rad/s are not used
MAX_REV_TIME = 5.0          # s: slower ones neither (and a creeping wheel restarts its batch)
MIN_REV_SAMPLES = 16
LAMBDA = 0.9                # forgetting per revolution: the learned model is about the last 10 revolutions
LAMBDA_DELAY = 0.97         # the delay regression's: about 30 revolutions (it needs speeds that differ)
K_SIG = 3.0                 # a parameter is applied when |p| > K_SIG sigma and |p| > MIN_EFFECT:
MIN_EFFECT = (0.001, 0.001, 0.0003, 0.0003, 0.0003)   # V, V, 1, 1, rad: below, the speed error it causes
                            # is < 0.01 rad/s per 100 rad/s, under the noise; a clean sensor is left alone
MIN_HARMONIC = 0.0005       # relative 3rd-harmonic amplitude (re, im): its angle error is about twice a gain's
MIN_DELAY = 1e-6            # s: 0.0003 rad of quadrature at 300 rad/s
MIN_REVS = 2                # revolutions learned before SENSOR_CHANGED clears and the state may be converged
MIN_HARMONIC_REVS = 4       # revolutions (effective ones for the harmonic) before anything is applied: the
                            # harmonic's scatter is a sigma then (the ellipse alone takes it for gains)
ANGLE_QUIET = 0.01          # rad: a revolution whose angle the smooth motion leaves more than this RMS (a torsional
                            # oscillation, ABS cycling) does not teach the harmonic (motion would leak into it)
ANGLE_CALM = 0.03           # rad: and above this it cannot prove a candidate better
MIN_DELAY_REVS = 4.0        # and before the delay regression is
K_JUMP = 6.0                # combined sigmas between one revolution's fit and the learned model: a change
JUMP_FLOOR = (0.004, 0.004, 0.003, 0.003, 0.003)   # V, V, 1, 1, rad: model error, not noise
JUMP_REVS = 2               # consecutive outlying revolutions that mean a changed sensor
WORSE_MARGIN = 0.05         # relative: a correction this much worse than none counts as worse
WORSE_REVS = 2
PROVE_REVS = 2              # revolutions in a row the candidate must be better before it is applied
HOLDOFF_REVS = 10           # after a withdrawal; doubled with each further one (up to 64x)
#: a correction: o_s, o_c, k_s, k_c, sin q, cos q, channel delay (s), 3rd harmonic re, im (V); none:
IDENTITY = (0.0, 0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0)
NCORR = len(IDENTITY)
CR_TAU, CR_HRE, CR_HIM = 6, 7, 8
SPEED_WINDOW = 10           # samples (10 ms) of the short-window speeds compared with the tone wheel
MIN_EN_COMPARISONS = 4      # tone-wheel estimates per revolution for the tone-wheel verdict
CONVERGED_SIGMA = (0.002, 0.002, 0.001, 0.001, 0.001)   # V, V, 1, 1, rad: state CONVERGED below these

STATE_LEARNING, STATE_CONVERGED, STATE_WITHDRAWN = 0, 1, 2
STATE_NAMES = ("learning", "converged", "withdrawn")
PARAM_NAMES = ("offset_sin", "offset_cos", "gain_sin", "gain_cos", "quadrature")   # V, V, relative, rad
NA = 7                      # the angle regression's unknowns: 1, t, t^2, sin phi, cos phi, sin 2phi, cos 2phi
SC_STATE = SC_F + 2         # a calibration correction state with one harmonic (order 3)

# ---------------------------------------------------------------- float slots (wf[WF_LEARN + LF_*])
LF_N = 0                    # 25: forgetting-weighted normal matrix of the conic (row-major)
LF_R = 25                   # 5: its right-hand side
LF_W = 30                   # weighted sample count
LF_P = 31                   # 6: learned offset_sin, offset_cos, gain_sin, gain_cos, quadrature, amplitude
LF_PS = 37                  # 5: their standard deviations (NaN: none yet)
LF_TARGET = 42              # NCORR: the candidate correction (IDENTITY's form)
LF_H = LF_TARGET + NCORR    # 8: harmonic sums over revolutions: sum w, sum w^2, sum w h_re, sum w h_re^2,
H_W, H_W2, H_XR, H_XXR, H_XI, H_XXI, H_VR, H_VI = range(8)   # the same for h_im, sum w^2 var(h_re), (h_im)
LF_HP = LF_H + 8            # 2: learned h_re, h_im (relative to the amplitude)
LF_HPS = LF_HP + 2          # 2: their sigmas
LF_D = LF_HPS + 2           # 7: delay regression sums: n, w, w x, w x^2, w y, w x y, w y^2 (x = omega_e,
D_N, D_W, D_WX, D_WXX, D_WY, D_WXY, D_WYY = range(7)          # y = the revolution's quadrature, w = 1/var)
LF_DP = LF_D + 7            # 2: learned quadrature at standstill q0 (rad), channel delay tau (s)
LF_DPS = LF_DP + 2          # 2: their sigmas
LF_SAVED_END = LF_DPS + 2   # slots 0 .. LF_SAVED_END are the learned state (persisted)
LF_APPLIED = LF_SAVED_END   # NCORR: the correction in use: towards LF_TARGET once proven, else to none
LF_BN = LF_APPLIED + NCORR  # 25 + 5 + 1: the current revolution's normal equations and count
LF_BR = LF_BN + 25
LF_BW = LF_BR + 5
LF_B_T0 = LF_BW + 1         # sensor time the batch started
LF_B_A0 = LF_B_T0 + 1       # unwrapped raw angle at its start
LF_B_RAW_S, LF_B_RAW_S2, LF_B_COR_S, LF_B_COR_S2 = range(LF_B_A0 + 1, LF_B_A0 + 5)   # speed sums, without and
LF_B_SM_N = LF_B_A0 + 5                                             # with the candidate (smoothness), count
LF_B_RAW_E2, LF_B_COR_E2, LF_B_EN_N = range(LF_B_SM_N + 1, LF_B_SM_N + 4)   # tone-wheel disagreement, count
LF_B_RAW_W, LF_B_EN_W = LF_B_SM_N + 4, LF_B_SM_N + 5                # sum |raw speed|, sum tone-wheel speed
LF_BA = LF_B_EN_W + 1       # NA x NA: the revolution's angle regression (upper triangle), its right-hand side,
LF_BAR = LF_BA + NA * NA    # and the sum of the squared angles
LF_BAYY = LF_BAR + NA
LF_B_CA0 = LF_BAYY + 1      # unwrapped candidate-corrected angle at the batch's start (the regression's stream)
LF_BT = LF_B_CA0 + 1        # 4: that stream's correction, as g, q (at the revolution's speed), h_re, h_im
LF_AF = LF_BT + 4           # 6: the revolution's angle regression: S2, C2, their variances, residual variance, ok
LF_PREV_T = LF_AF + 6       # sensor time of the previous sample (NaN: none)
LF_PREV_A = LF_PREV_T + 1   # raw angle of the previous sample, and its unwrapped sum
LF_UNW = LF_PREV_A + 1
LF_CPREV_A = LF_UNW + 1     # the same for the candidate-corrected samples
LF_CUNW = LF_CPREV_A + 1
LF_EN_T = LF_CUNW + 1       # instant of the last tone-wheel estimate compared
LF_PERIODS = LF_EN_T + 1    # electrical periods per revolution (configuration)
LF_RING_RAW = LF_PERIODS + 1   # SPEED_WINDOW: unwrapped raw angles of the last samples
LF_RING_COR = LF_RING_RAW + SPEED_WINDOW
LF_X = LF_RING_COR + SPEED_WINDOW      # NA: solution (conic: 5)
LF_PB = LF_X + NA                      # 6: a revolution's own parameters
LF_PBS = LF_PB + 6                     # 5: and their sigmas
LF_TMP = LF_PBS + 5                    # 6: conversion scratch
LF_XT = LF_TMP + 6                     # 5: perturbed solution (Jacobian)
LF_J = LF_XT + 5                       # 30: Jacobian (6 x 5)
LF_INV = LF_J + 30                     # NA x NA: inverse of a normal matrix (row stride: its size)
LF_AUG = LF_INV + NA * NA              # NA x 2 NA: Gauss-Jordan work
LF_AN = LF_AUG + 2 * NA * NA           # NA x NA: the angle regression's normal matrix, scaled
LF_Z = LF_AN + NA * NA                 # NA: one sample's regressors
LF_SC_CAND = LF_Z + NA                 # SC_STATE: calibration-kernel state of the candidate stream
LF_SC_APPL = LF_SC_CAND + SC_STATE     # and of the correction in use
LF_K_JUMP = LF_SC_APPL + SC_STATE      # the rules' thresholds, K_JUMP and WORSE_MARGIN (inf: the rule is off,
LF_WORSE_MARGIN = LF_K_JUMP + 1        # which only the tests do, to show what each prevents)
LF_SIZE = LF_WORSE_MARGIN + 1

# ---------------------------------------------------------------- int slots (wi[WI_LEARN + LI_*])
LI_ENABLED = 0
LI_STATE = 1                # STATE_*
LI_REVS = 2                 # revolutions learned since the last restart
LI_PROVEN = 3               # 1: the verdict found the candidate better than none: it is applied
LI_SAVED_END = 4            # slots 0 .. LI_SAVED_END: persisted
LI_B_BAD = 4                # the current batch saw a fault
LI_RING_POS, LI_RING_N = 5, 6
LI_APPLYING = 7             # 1 while a correction is applied or being faded in/out
LI_WORSE = 8                # consecutive revolutions the candidate was worse than none
LI_JUMP = 9                 # consecutive outlying revolutions
LI_HOLDOFF = 10             # revolutions before a correction may be applied again after a withdrawal
LI_ALARM = 11               # 1 from a sensor change until re-learned: SENSOR_CHANGED
LI_BETTER = 12              # consecutive revolutions the candidate was better than none
LI_CANDIDATE = 13           # 1: the target (candidate) correction is not the identity
LI_CNT = 14                 # counters, in the order of COUNTER_NAMES
COUNTER_NAMES = ("revolutions_learned", "revolutions_rejected", "compared", "compared_tone_wheel", "withdrawn",
                 "restarts")
C_LEARNED, C_REJECTED, C_COMPARED, C_COMPARED_EN, C_WITHDRAWN, C_RESTARTS = range(6)
LI_SC_CAND = LI_CNT + len(COUNTER_NAMES)   # 4: the calibration-kernel states' int part (harmonic count,
LI_SC_APPL = LI_SC_CAND + 4                # offset, flags, order), candidate and in use
LI_SIZE = LI_SC_APPL + 4


@njit
def learn_init(lf, li):
    """The reset state, learning on, P = 1: everything forgotten (the wheel's builder, --reset-learning)."""
    for k in range(lf.shape[0]):
        lf[k] = 0.0
    for k in range(li.shape[0]):
        li[k] = 0
    li[LI_ENABLED] = 1
    lf[LF_PERIODS] = 1.0
    lf[LF_K_JUMP], lf[LF_WORSE_MARGIN] = K_JUMP, WORSE_MARGIN
    learn_restart(lf, li)
    _identity(lf, LF_APPLIED)
    lf[LF_PREV_T] = math.nan
    for sc, si in ((LF_SC_CAND, LI_SC_CAND), (LF_SC_APPL, LI_SC_APPL)):
        lf[sc + SC_SAMPLE_DT] = DT      # one 3rd harmonic at lf[sc + SC_F:], switched on by li[si + SC_NHARM]
        li[si + SC_HARM], li[si + SC_ORDERS] = SC_F, 3
        reset_sincos_correction(lf[sc:sc + SC_STATE], li[si:si + 4])


@njit
def _identity(lf, base):
    for k in range(NCORR):
        lf[base + k] = IDENTITY[k]


@njit
def learn_restart(lf, li):
    """Forget the learned model (not the configuration, counters or the correction being faded out)."""
    for k in range(LF_N, LF_W + 1):
        lf[k] = 0.0
    for k in range(6):
        lf[LF_P + k] = math.nan
    for k in range(5):
        lf[LF_PS + k] = math.nan
    for k in range(LF_H, LF_SAVED_END):
        lf[k] = 0.0
    for k in range(2):
        lf[LF_HP + k] = lf[LF_HPS + k] = lf[LF_DP + k] = lf[LF_DPS + k] = math.nan
    _identity(lf, LF_TARGET)
    li[LI_CANDIDATE] = 0
    li[LI_PROVEN] = 0
    li[LI_BETTER] = 0
    li[LI_REVS] = 0
    li[LI_STATE] = STATE_LEARNING
    li[LI_WORSE] = 0
    li[LI_JUMP] = 0
    _batch_restart(lf, li)


@njit
def _batch_restart(lf, li):
    for k in range(LF_BN, LF_BAYY + 1):
        lf[k] = 0.0                     # the batch's sums: LF_BN .. LF_BAYY are contiguous
    lf[LF_B_T0] = math.nan
    lf[LF_B_A0] = lf[LF_UNW]
    lf[LF_B_CA0] = lf[LF_CUNW]
    li[LI_B_BAD] = 0


@njit
def _wrap(d):
    if d > math.pi:
        return d - TWO_PI
    if d < -math.pi:
        return d + TWO_PI
    return d


@njit
def _invert(lf, src, n):
    """lf[LF_INV] = inverse of the n x n lf[src:src+n*n] (n <= NA, row stride n) by Gauss-Jordan with partial
    pivoting; False if singular."""
    a, m2 = LF_AUG, 2 * n
    for r in range(n):
        for q in range(n):
            lf[a + m2 * r + q] = lf[src + n * r + q]
            lf[a + m2 * r + n + q] = 1.0 if r == q else 0.0
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(lf[a + m2 * r + col]) > abs(lf[a + m2 * piv + col]):
                piv = r
        p = lf[a + m2 * piv + col]
        if p == 0.0 or not math.isfinite(p):
            return False
        if piv != col:
            for q in range(m2):
                lf[a + m2 * col + q], lf[a + m2 * piv + q] = lf[a + m2 * piv + q], lf[a + m2 * col + q]
        for q in range(m2):
            lf[a + m2 * col + q] /= p
        for r in range(n):
            if r != col:
                m = lf[a + m2 * r + col]
                if m != 0.0:
                    for q in range(m2):
                        lf[a + m2 * r + q] -= m * lf[a + m2 * col + q]
    for r in range(n):
        for q in range(n):
            lf[LF_INV + n * r + q] = lf[a + m2 * r + n + q]
    return True


@njit
def _physical(lf, x, out) -> bool:
    """Conic lf[x:x+5] -> offset_sin, offset_cos, gain_sin, gain_cos, quadrature, amplitude into lf[out:out+6]."""
    a, b, c, d, e = lf[x], lf[x + 1], lf[x + 2], lf[x + 3], lf[x + 4]
    det = 4.0 * a * c - b * b
    if not (det > 0.0 and a > 0.0 and c > 0.0):
        return False
    xc = (b * e - 2.0 * c * d) / det
    yc = (b * d - 2.0 * a * e) / det
    f = 1.0 + a * xc * xc + b * xc * yc + c * yc * yc   # right-hand side after centring
    sin_q = b / (2.0 * math.sqrt(a * c))
    if not (f > 0.0 and abs(sin_q) < 1.0):
        return False
    cos2 = 1.0 - sin_q * sin_q
    amp_c = math.sqrt(f / (a * cos2)) * SCALE
    amp_s = math.sqrt(f / (c * cos2)) * SCALE
    amp = 0.5 * (amp_c + amp_s)
    lf[out], lf[out + 1] = yc * SCALE, xc * SCALE
    lf[out + 2], lf[out + 3] = amp_s / amp - 1.0, amp_c / amp - 1.0
    lf[out + 4], lf[out + 5] = math.asin(sin_q), amp
    return True


@njit
def _fit(lf, n, r, w, out, out_sigma) -> bool:
    """Solve the normal equations lf[n], lf[r] (weight sum lf[w]) and write the parameters and their sigmas."""
    if lf[w] < MIN_REV_SAMPLES or not _invert(lf, n, 5):
        return False
    for p in range(5):
        acc = 0.0
        for q in range(5):
            acc += lf[LF_INV + 5 * p + q] * lf[r + q]
        lf[LF_X + p] = acc
    # weighted residual sum of squares of the conic: sum (1 - z.x)^2 = W - 2 x.r + x' N x
    ss = lf[w]
    for p in range(5):
        ss -= 2.0 * lf[LF_X + p] * lf[r + p]
        for q in range(5):
            ss += lf[LF_X + p] * lf[n + 5 * p + q] * lf[LF_X + q]
    s2 = max(ss, 0.0) / max(lf[w] - 5.0, 1.0)
    if not _physical(lf, LF_X, out):
        return False
    # Jacobian of the conversion by forward differences (step well above rounding, well below curvature)
    for k in range(5):
        for q in range(5):
            lf[LF_XT + q] = lf[LF_X + q]
        h = 1e-7 * max(1.0, abs(lf[LF_X + k]))
        lf[LF_XT + k] += h
        if not _physical(lf, LF_XT, LF_TMP):
            return False
        for j in range(5):
            lf[LF_J + 5 * j + k] = (lf[LF_TMP + j] - lf[out + j]) / h
    for j in range(5):
        v = 0.0
        for p in range(5):
            for q in range(5):
                v += lf[LF_J + 5 * j + p] * lf[LF_INV + 5 * p + q] * lf[LF_J + 5 * j + q]
        lf[out_sigma + j] = math.sqrt(max(v * s2, 0.0))
    return True


@njit
def _significant(lf, j) -> bool:
    p = abs(lf[LF_P + j])
    return p > K_SIG * lf[LF_PS + j] and p > MIN_EFFECT[j]


@njit
def _gate(p, sigma, least) -> bool:
    """The significance rule of every parameter: |p| > K_SIG sigma and |p| > least (False for NaN)."""
    return abs(p) > K_SIG * sigma and abs(p) > least


@njit
def _set_target(lf, li):
    """The significant learned parameters as the correction's form (identity for the others). A significant
    harmonic changes what the gains and the quadrature are (module docstring); a significant delay makes the
    quadrature its regression's intercept."""
    _identity(lf, LF_TARGET)
    # nothing before the harmonic can be known: the ellipse alone takes a harmonic for gains and quadrature, and
    # a partial candidate (the offsets alone) can be judged worse than none beside their large ripple. Where
    # motion kept it unknown, the ellipse alone decides (and the verdict, as for every candidate)
    if li[LI_REVS] < MIN_HARMONIC_REVS or li[LI_HOLDOFF] > 0 or li[LI_STATE] == STATE_WITHDRAWN:
        li[LI_CANDIDATE] = li[LI_PROVEN] = li[LI_BETTER] = 0
        return
    amp = lf[LF_P + 5]
    h_re = lf[LF_HP] if _gate(lf[LF_HP], lf[LF_HPS], MIN_HARMONIC) else 0.0
    h_im = lf[LF_HP + 1] if _gate(lf[LF_HP + 1], lf[LF_HPS + 1], MIN_HARMONIC) else 0.0
    for j in range(2):
        if _significant(lf, j):
            lf[LF_TARGET + j] = lf[LF_P + j]
    # a harmonic not significant leaves the gains and the quadrature to the ellipse (their own sigmas: a
    # harmonic's large sigma under motion would switch them on and off)
    for j in range(2, 4):
        g = lf[LF_P + j] + (h_re if j == 2 else -h_re)      # g_s = g_e + h_re, g_c = g_e - h_re
        if _gate(g, lf[LF_PS + j], MIN_EFFECT[j]):
            lf[LF_TARGET + j] = 1.0 / (1.0 + g)
    tau = lf[LF_DP + 1]
    if _gate(tau, lf[LF_DPS + 1], MIN_DELAY):
        q, q_sigma = lf[LF_DP] - 2.0 * h_im, lf[LF_DPS]
        lf[LF_TARGET + CR_TAU] = tau
    else:
        q, q_sigma = lf[LF_P + 4] - 2.0 * h_im, lf[LF_PS + 4]
    if _gate(q, q_sigma, MIN_EFFECT[4]):
        lf[LF_TARGET + 4], lf[LF_TARGET + 5] = math.sin(q), math.cos(q)
    lf[LF_TARGET + CR_HRE], lf[LF_TARGET + CR_HIM] = h_re * amp, h_im * amp
    if not math.isfinite(amp):
        _identity(lf, LF_TARGET)
    li[LI_CANDIDATE] = 0
    for k in range(NCORR):
        if lf[LF_TARGET + k] != IDENTITY[k]:
            li[LI_CANDIDATE] = 1
    if li[LI_CANDIDATE] == 0:
        li[LI_PROVEN] = 0
        li[LI_BETTER] = 0


@njit
def _angle_fit(lf, dur) -> bool:
    """The revolution's angle regression (module docstring): S2, C2, their variances and the residual variance
    into lf[LF_AF:]. Time is scaled by the revolution's duration (conditioning)."""
    n = lf[LF_BW]
    if n < MIN_REV_SAMPLES or not dur > 0.0:
        return False
    for p in range(NA):
        dp = 1.0 / dur ** p if p < 3 else 1.0
        for q in range(p, NA):
            dq = 1.0 / dur ** q if q < 3 else 1.0
            lf[LF_AN + NA * p + q] = lf[LF_AN + NA * q + p] = lf[LF_BA + NA * p + q] * dp * dq
        lf[LF_Z + p] = lf[LF_BAR + p] * dp
    if not _invert(lf, LF_AN, NA):
        return False
    ss = lf[LF_BAYY]
    for p in range(NA):
        acc = 0.0
        for q in range(NA):
            acc += lf[LF_INV + NA * p + q] * lf[LF_Z + q]
        lf[LF_X + p] = acc
        ss -= acc * lf[LF_Z + p]            # RSS = y'y - x'r at the solution
    s2 = max(ss, 0.0) / max(n - NA, 1.0)
    lf[LF_AF], lf[LF_AF + 1] = lf[LF_X + 5], lf[LF_X + 6]
    lf[LF_AF + 2], lf[LF_AF + 3] = s2 * lf[LF_INV + NA * 5 + 5], s2 * lf[LF_INV + NA * 6 + 6]
    lf[LF_AF + 4] = s2
    return math.isfinite(lf[LF_X + 5]) and math.isfinite(lf[LF_X + 6])


@njit
def _learn_harmonic_and_delay(lf, lam, dur) -> None:
    """Fold this revolution (its own ellipse in LF_PB, its angle regression) into the harmonic's and the
    delay's sums with forgetting ``lam`` (0: start again), then solve both (module docstring)."""
    if lf[LF_AF + 5] != 0.0 and lf[LF_AF + 4] < ANGLE_QUIET ** 2:
        # the stream was corrected by g_T, q_T, h_T (LF_BT): S2 = (g - g_T) + (h_re - h_re_T) with g = g_e + h_re,
        # C2 = (h_im - h_im_T) - (q - q_T)/2 with q = q_e - 2 h_im (no correction: h_re = (S2 - g_e)/2, ...)
        g_e = 0.5 * (lf[LF_PB + 2] - lf[LF_PB + 3])
        var_g = (0.5 * (lf[LF_PBS + 2] + lf[LF_PBS + 3])) ** 2   # g_s = -g_c: fully anti-correlated
        h_re = 0.5 * (lf[LF_AF] - g_e + lf[LF_BT] + lf[LF_BT + 2])
        h_im = 0.5 * (lf[LF_AF + 1] + 0.5 * lf[LF_PB + 4] - 0.5 * lf[LF_BT + 1] + lf[LF_BT + 3])
        var_re = 0.25 * (lf[LF_AF + 2] + var_g)
        var_im = 0.25 * (lf[LF_AF + 3] + 0.25 * lf[LF_PBS + 4] ** 2)
        h = LF_H
        lf[h + H_W] = lam * lf[h + H_W] + 1.0
        lf[h + H_W2] = lam * lam * lf[h + H_W2] + 1.0
        lf[h + H_XR] = lam * lf[h + H_XR] + h_re
        lf[h + H_XXR] = lam * lf[h + H_XXR] + h_re * h_re
        lf[h + H_XI] = lam * lf[h + H_XI] + h_im
        lf[h + H_XXI] = lam * lf[h + H_XXI] + h_im * h_im
        lf[h + H_VR] = lam * lam * lf[h + H_VR] + var_re
        lf[h + H_VI] = lam * lam * lf[h + H_VI] + var_im
    w = lf[LF_H + H_W]
    n_eff = w * w / lf[LF_H + H_W2] if w > 0.0 else 0.0
    if n_eff >= MIN_HARMONIC_REVS:
        for k in range(2):
            m = lf[LF_H + H_XR + 2 * k] / w
            scatter = max(lf[LF_H + H_XXR + 2 * k] / w - m * m, 0.0) * n_eff / (n_eff - 1.0)
            lf[LF_HP + k] = m
            lf[LF_HPS + k] = math.sqrt(max(scatter / n_eff, lf[LF_H + H_VR + k] / (w * w)))
    # the delay: this revolution's quadrature against its mean electrical speed
    lam_d = LAMBDA_DELAY if lam > 0.0 else 0.0
    x = (lf[LF_UNW] - lf[LF_B_A0]) / dur
    y = lf[LF_PB + 4]
    wt = 1.0 / max(lf[LF_PBS + 4], 1e-5) ** 2
    d = LF_D
    lf[d + D_N] = lam_d * lf[d + D_N] + 1.0
    lf[d + D_W] = lam_d * lf[d + D_W] + wt
    lf[d + D_WX] = lam_d * lf[d + D_WX] + wt * x
    lf[d + D_WXX] = lam_d * lf[d + D_WXX] + wt * x * x
    lf[d + D_WY] = lam_d * lf[d + D_WY] + wt * y
    lf[d + D_WXY] = lam_d * lf[d + D_WXY] + wt * x * y
    lf[d + D_WYY] = lam_d * lf[d + D_WYY] + wt * y * y
    sw, swx, swxx = lf[d + D_W], lf[d + D_WX], lf[d + D_WXX]
    det = sw * swxx - swx * swx
    lf[LF_DP] = lf[LF_DP + 1] = lf[LF_DPS] = lf[LF_DPS + 1] = math.nan
    if lf[d + D_N] >= MIN_DELAY_REVS and det > 1e-6 * sw * swxx:    # speeds differ: tau is observable
        tau = (sw * lf[d + D_WXY] - swx * lf[d + D_WY]) / det
        q0 = (swxx * lf[d + D_WY] - swx * lf[d + D_WXY]) / det
        rss = lf[d + D_WYY] - q0 * lf[d + D_WY] - tau * lf[d + D_WXY]
        s2 = max(rss / (lf[d + D_N] - 2.0), 1.0)        # the revolutions' sigmas are a floor, not trusted less
        lf[LF_DP], lf[LF_DP + 1] = q0, tau
        lf[LF_DPS], lf[LF_DPS + 1] = math.sqrt(s2 * swxx / det), math.sqrt(s2 * sw / det)


@njit
def _withdraw(lf, li):
    _identity(lf, LF_APPLIED)      # at once: the output goes back to what it is without learning
    li[LI_APPLYING] = 0
    li[LI_CNT + C_WITHDRAWN] += 1
    learn_restart(lf, li)
    li[LI_STATE] = STATE_WITHDRAWN
    li[LI_HOLDOFF] = HOLDOFF_REVS << min(li[LI_CNT + C_WITHDRAWN] - 1, 6)


@njit
def _end_revolution(lf, li, t) -> None:
    """A complete electrical revolution: safety verdict on it, then learn from it (or not)."""
    for p in range(5):
        for q in range(p):
            lf[LF_BN + 5 * p + q] = lf[LF_BN + 5 * q + p]   # the samples summed the upper triangle only
    dur = t - lf[LF_B_T0]
    if li[LI_B_BAD] != 0 or not (MIN_REV_TIME <= dur <= MAX_REV_TIME) or lf[LF_BW] < MIN_REV_SAMPLES:
        li[LI_CNT + C_REJECTED] += 1
        return
    # the correction the angle regression's stream had (the candidate, or none), before anything changes it
    tg, amp = LF_TARGET, lf[LF_P + 5]
    cand = li[LI_CANDIDATE] != 0
    lf[LF_BT] = 0.5 * (1.0 / lf[tg + 2] - 1.0 / lf[tg + 3])
    lf[LF_BT + 1] = math.atan2(lf[tg + 4], lf[tg + 5]) + lf[tg + CR_TAU] * (lf[LF_UNW] - lf[LF_B_A0]) / dur
    lf[LF_BT + 2] = lf[tg + CR_HRE] / amp if cand else 0.0
    lf[LF_BT + 3] = lf[tg + CR_HIM] / amp if cand else 0.0
    lf[LF_AF + 5] = 1.0 if _angle_fit(lf, dur) else 0.0
    # a revolution whose angle is far from a smooth motion (ABS cycling, strong torsion) cannot prove a
    # candidate better (the verdict's noise is then the motion's); it can still find it worse
    calm = lf[LF_AF + 5] != 0.0 and lf[LF_AF + 4] < ANGLE_CALM ** 2
    if li[LI_CANDIDATE] != 0:
        # the verdict on the candidate, beside the samples without it: the tone wheel, else smoothness
        n_en = lf[LF_B_EN_N]
        ratio = lf[LF_B_RAW_W] / lf[LF_B_EN_W] if lf[LF_B_EN_W] > 0.0 else 0.0
        if n_en >= MIN_EN_COMPARISONS and 0.8 < ratio < 1.25:
            raw, cor = lf[LF_B_RAW_E2] / n_en, lf[LF_B_COR_E2] / n_en
            decided = True
            li[LI_CNT + C_COMPARED_EN] += 1
        else:
            m = lf[LF_B_SM_N]
            decided = m >= MIN_REV_SAMPLES
            raw = lf[LF_B_RAW_S2] / m - (lf[LF_B_RAW_S] / m) ** 2 if decided else 0.0
            cor = lf[LF_B_COR_S2] / m - (lf[LF_B_COR_S] / m) ** 2 if decided else 0.0
        li[LI_CNT + C_COMPARED] += 1
        if decided and cor > raw * (1.0 + lf[LF_WORSE_MARGIN]) + 1e-12:
            li[LI_WORSE] += 1
            li[LI_BETTER] = 0
            if li[LI_WORSE] >= WORSE_REVS:
                _withdraw(lf, li)
                return
        else:
            li[LI_WORSE] = 0
            if not (decided and cor < raw):
                li[LI_BETTER] = 0
            elif calm:
                li[LI_BETTER] += 1
            if li[LI_BETTER] >= PROVE_REVS:
                li[LI_PROVEN] = 1
                li[LI_APPLYING] = 1
    if li[LI_HOLDOFF] > 0:
        li[LI_HOLDOFF] -= 1
    if not _fit(lf, LF_BN, LF_BR, LF_BW, LF_PB, LF_PBS):
        li[LI_CNT + C_REJECTED] += 1
        return
    outlier = False
    if li[LI_REVS] >= MIN_REVS:
        for j in range(4):          # not the quadrature: a channel delay makes it follow the speed
            lim = lf[LF_K_JUMP] * math.sqrt(lf[LF_PBS + j] ** 2 + lf[LF_PS + j] ** 2) + JUMP_FLOOR[j]
            if abs(lf[LF_PB + j] - lf[LF_P + j]) > lim:
                outlier = True
    if outlier:
        li[LI_JUMP] += 1
        if li[LI_JUMP] < JUMP_REVS:
            return                 # one odd revolution: not learned from
        # the sensor changed: start again from this revolution alone
        learn_restart(lf, li)
        li[LI_CNT + C_RESTARTS] += 1
        li[LI_ALARM] = 1
        lam = 0.0
    else:
        li[LI_JUMP] = 0
        lam = LAMBDA
    for k in range(25):
        lf[LF_N + k] = lam * lf[LF_N + k] + lf[LF_BN + k]
    for k in range(5):
        lf[LF_R + k] = lam * lf[LF_R + k] + lf[LF_BR + k]
    lf[LF_W] = lam * lf[LF_W] + lf[LF_BW]
    _learn_harmonic_and_delay(lf, lam, dur)
    li[LI_REVS] += 1
    li[LI_CNT + C_LEARNED] += 1
    if not _fit(lf, LF_N, LF_R, LF_W, LF_P, LF_PS):
        return
    if li[LI_REVS] >= MIN_REVS:
        li[LI_ALARM] = 0
        if li[LI_STATE] == STATE_WITHDRAWN and li[LI_HOLDOFF] == 0:
            li[LI_STATE] = STATE_LEARNING
        if li[LI_STATE] != STATE_WITHDRAWN:
            converged = True
            for j in range(5):
                if not lf[LF_PS + j] < CONVERGED_SIGMA[j]:
                    converged = False
            li[LI_STATE] = STATE_CONVERGED if converged else STATE_LEARNING
    _set_target(lf, li)


@njit
def _correct(lf, li, v, sc, si, s, c):
    """The correction lf[v:v + NCORR] applied to one sample: offsets and gains, then the quadrature, the channel
    delay and the 3rd harmonic by the calibration's kernel (its state lf[sc:], li[si:]; without delay and
    harmonic the same arithmetic inline)."""
    s = (s - lf[v]) * lf[v + 2]
    c = (c - lf[v + 1]) * lf[v + 3]
    tau, h_re, h_im = lf[v + CR_TAU], lf[v + CR_HRE], lf[v + CR_HIM]
    if tau == 0.0 and h_re == 0.0 and h_im == 0.0:
        return s, (c + s * lf[v + 4]) / lf[v + 5]
    f, i = lf[sc:sc + SC_STATE], li[si:si + 4]
    f[SC_SIN_Q], f[SC_COS_Q] = lf[v + 4], lf[v + 5]
    f[SC_CHANNEL_DELAY] = tau
    if tau != 0.0:
        f[SC_QUADRATURE] = math.atan2(lf[v + 4], lf[v + 5])
    else:
        reset_sincos_correction(f, i)   # its speed tracker starts afresh when a delay comes (no stale angle)
    f[SC_F], f[SC_F + 1] = h_re, h_im
    i[SC_NHARM] = 1 if h_re != 0.0 or h_im != 0.0 else 0
    return correct_quadrature_delay_harmonics(f, i, s, c)


@njit
def _one_sample(lf, li, t, s, c, blocked, en_speed, en_t):
    if not (lf[LF_PREV_T] == lf[LF_PREV_T]) or abs(t - lf[LF_PREV_T] - DT) > 0.5 * DT:
        _batch_restart(lf, li)          # not contiguous (gap, ECU restart, start): the angle track is lost
        lf[LF_B_T0] = t
        li[LI_RING_N] = 0
        lf[LF_PREV_A] = math.atan2(s, c)
        lf[LF_CPREV_A] = lf[LF_PREV_A]
        reset_sincos_correction(lf[LF_SC_CAND:LF_SC_CAND + SC_STATE], li[LI_SC_CAND:LI_SC_CAND + 4])
        reset_sincos_correction(lf[LF_SC_APPL:LF_SC_APPL + SC_STATE], li[LI_SC_APPL:LI_SC_APPL + 4])
    lf[LF_PREV_T] = t
    a = math.atan2(s, c)
    d = _wrap(a - lf[LF_PREV_A])
    lf[LF_PREV_A] = a
    lf[LF_UNW] += d
    # the candidate (the target correction) beside the samples without it: the verdict's stream
    cand = li[LI_CANDIDATE] != 0
    st, ct = s, c
    if cand:
        st, ct = _correct(lf, li, LF_TARGET, LF_SC_CAND, LI_SC_CAND, s, c)
    # the correction in use moves towards the candidate once it is proven, else back to none, over about
    # half an electrical revolution (a step of the angle would be a speed spike in the estimator)
    sc, cc = s, c
    if li[LI_APPLYING] != 0:
        proven = li[LI_PROVEN] != 0
        g = min(1.0, abs(d) / math.pi)
        moving = False
        for k in range(NCORR):
            step = (lf[LF_TARGET + k] if proven else IDENTITY[k]) - lf[LF_APPLIED + k]
            if step != 0.0:
                if abs(step) < 1e-12:
                    lf[LF_APPLIED + k] += step
                else:
                    lf[LF_APPLIED + k] += g * step
                    moving = True
        if not moving and not proven:
            li[LI_APPLYING] = 0      # back at no correction
        elif not moving:
            sc, cc = st, ct          # the correction in use is the candidate (and its speed tracker)
            lf[LF_SC_APPL + SC_PREV] = lf[LF_SC_CAND + SC_PREV]
            lf[LF_SC_APPL + SC_OMEGA] = lf[LF_SC_CAND + SC_OMEGA]
        else:
            sc, cc = _correct(lf, li, LF_APPLIED, LF_SC_APPL, LI_SC_APPL, s, c)
    # this revolution's normal equations, from the samples without learned correction
    if blocked:
        li[LI_B_BAD] = 1
    x, y = c / SCALE, s / SCALE
    z0, z1, z2, z3, z4 = x * x, x * y, y * y, x, y
    b = LF_BN
    lf[b + 0] += z0 * z0
    lf[b + 1] += z0 * z1
    lf[b + 2] += z0 * z2
    lf[b + 3] += z0 * z3
    lf[b + 4] += z0 * z4
    lf[b + 6] += z1 * z1
    lf[b + 7] += z1 * z2
    lf[b + 8] += z1 * z3
    lf[b + 9] += z1 * z4
    lf[b + 12] += z2 * z2
    lf[b + 13] += z2 * z3
    lf[b + 14] += z2 * z4
    lf[b + 18] += z3 * z3
    lf[b + 19] += z3 * z4
    lf[b + 24] += z4 * z4
    lf[LF_BR + 0] += z0
    lf[LF_BR + 1] += z1
    lf[LF_BR + 2] += z2
    lf[LF_BR + 3] += z3
    lf[LF_BR + 4] += z4
    lf[LF_BW] += 1.0
    # the two streams side by side: short-window speeds, their spread and against the tone wheel
    if cand:
        ca = math.atan2(st, ct)
        lf[LF_CUNW] += _wrap(ca - lf[LF_CPREV_A])
        lf[LF_CPREV_A] = ca
    else:
        lf[LF_CUNW] = lf[LF_UNW]
        lf[LF_CPREV_A] = a
    # the angle regression, on the candidate's stream (what the candidate leaves: second-order terms shrink as
    # it converges): the unwrapped angle against a smooth motion and the angle errors
    tau = t - lf[LF_B_T0]
    r = math.sqrt(st * st + ct * ct)
    u, v = (ct / r, st / r) if r > 0.0 else (1.0, 0.0)
    z = LF_Z
    lf[z], lf[z + 1], lf[z + 2], lf[z + 3], lf[z + 4] = 1.0, tau, tau * tau, v, u
    lf[z + 5], lf[z + 6] = 2.0 * u * v, u * u - v * v
    y = lf[LF_CUNW] - lf[LF_B_CA0]
    for p in range(NA):
        zp = lf[z + p]
        for q in range(p, NA):
            lf[LF_BA + NA * p + q] += zp * lf[z + q]
        lf[LF_BAR + p] += zp * y
    lf[LF_BAYY] += y * y
    pos = li[LI_RING_POS]
    if li[LI_RING_N] == SPEED_WINDOW and cand:
        k = SPEED_WINDOW * DT * lf[LF_PERIODS]
        w_raw = (lf[LF_UNW] - lf[LF_RING_RAW + pos]) / k
        w_cor = (lf[LF_CUNW] - lf[LF_RING_COR + pos]) / k
        lf[LF_B_RAW_S] += w_raw
        lf[LF_B_RAW_S2] += w_raw * w_raw
        lf[LF_B_COR_S] += w_cor
        lf[LF_B_COR_S2] += w_cor * w_cor
        lf[LF_B_SM_N] += 1.0
    if li[LI_RING_N] == SPEED_WINDOW and cand and math.isfinite(en_speed) and en_t != lf[LF_EN_T]:
        w_raw, w_cor = abs(w_raw), abs(w_cor)
        lf[LF_B_RAW_E2] += (w_raw - en_speed) ** 2
        lf[LF_B_COR_E2] += (w_cor - en_speed) ** 2
        lf[LF_B_EN_N] += 1.0
        lf[LF_B_RAW_W] += w_raw
        lf[LF_B_EN_W] += en_speed
    lf[LF_EN_T] = en_t
    lf[LF_RING_RAW + pos] = lf[LF_UNW]
    lf[LF_RING_COR + pos] = lf[LF_CUNW]
    li[LI_RING_POS] = (pos + 1) % SPEED_WINDOW
    li[LI_RING_N] = min(SPEED_WINDOW, li[LI_RING_N] + 1)
    if abs(lf[LF_UNW] - lf[LF_B_A0]) >= TWO_PI:
        _end_revolution(lf, li, t)
        _batch_restart(lf, li)
        lf[LF_B_T0] = t
    elif t - lf[LF_B_T0] > MAX_REV_TIME:
        li[LI_CNT + C_REJECTED] += 1
        _batch_restart(lf, li)
        lf[LF_B_T0] = t
    return sc, cc


@njit
def learn_sincos(lf, li, t0, s0, c0, s1, c1, blocked, en_speed, en_t):
    """One SINCOS frame's two (calibrated) samples at sensor times t0, t0 + DT: learn from them and return
    them corrected by what has been learned (unchanged when learning is off). ``blocked``: a fault is
    active; ``en_speed``: the tone wheel's newest speed (rad/s, NaN: none) and ``en_t`` its instant.
    Returns (s0, c0, s1, c1, alarm) with ``alarm`` = the sensor changed and is being re-learned."""
    if li[LI_ENABLED] == 0:
        return s0, c0, s1, c1, False
    s0, c0 = _one_sample(lf, li, t0, s0, c0, blocked, en_speed, en_t)
    s1, c1 = _one_sample(lf, li, t0 + DT, s1, c1, blocked, en_speed, en_t)
    return s0, c0, s1, c1, li[LI_ALARM] != 0
