"""Sensor calibration found by ``can-gateway analyze``, applied in the real-time path.

``load_calibration(path)`` reads the ``calibration.toml`` the analysis writes and
returns ``{POS: WheelCalibration}`` for ``GatewayCore(config, calibration=...)``.
Every key is validated; errors name the file, the key and what was expected.

What a ``WheelCalibration`` undoes (only sensor imperfections; never true wheel
motion, which the analysis reports but does not write here):

Sin-Cos channels, the njit kernel ``correct_sincos(f, i, s, c)`` over the state of
``build_sincos_correction(corr)``, once per sample (the engine's wheel step calls it;
``SinCosCorrection.apply`` and ``apply_arrays`` are its frame-by-frame and whole-record
drivers), in the reverse order of the sensor model ``ideal angle -> electrical
harmonic -> channel timing/quadrature -> gains -> offsets``:

1. offsets: ``s -= offset_sin``, ``c -= offset_cos`` (V)
2. unequal gains: ``s /= sqrt(gain_ratio)``, ``c *= sqrt(gain_ratio)`` with
   ``gain_ratio = gain_sin / gain_cos`` (the amplitude stays in volts, so the
   gateway's radius checks keep their meaning)
3. quadrature error ``q`` (rad) and acquisition delay ``channel_delay`` (s, the
   cosine sampled that long after the sine): the cosine is rotated back by
   ``q_eff = quadrature + channel_delay * omega_e``,
   ``c = (c + s sin q_eff) / cos q_eff``; the electrical speed ``omega_e`` is
   tracked from the corrected angle increments (first-order smoothing, clamped)
4. electrical harmonics ``z = c + j s``: ``z -= A h exp(j m theta)`` with the
   angle taken from the corrected signal (two fixed-point passes)

Tone wheel, the njit kernel ``correct_encoder`` over the state of
``build_encoder_correction(corr)`` (the engine's wheel step calls it; ``wrap_encoder(est)``
and ``EncoderCorrection.correct_times`` are its frame-by-frame and whole-record drivers):
the per-tooth angle error table ``tooth_error[k]`` (rad, indexed by the gateway's
unwrapped edge count modulo ppr; eccentricity and pitch errors combined) moves each
reported edge time to the instant the wheel passed the ideal tooth angle,
``t - e_k / omega``, with omega the estimator's previous speed; and ``clock_ppm``
rescales the ECU's 1 MHz time base. The table is aligned to the edge count of one power-up of the
sensor ECU: after an ECU restart it must be re-identified (see docs/analysis.md).

Time-dependent and expected-radius tables of ``[wheels.POS.sincos]`` (the kernel is handed each sample's
ECU time, ``correct_sincos_at``; ``correct_sincos`` assumes consecutive samples):

* ``[wheels.POS.sincos.offset_drift]`` (``t_ref_s``, ``offset_sin_v``, ``offset_cos_v``, ``rate_sin_v_per_s``,
  ``rate_cos_v_per_s``): step 1 subtracts ``offset + rate (t - t_ref_s)`` instead of a constant offset, t = the
  time since the first sample this correction saw (the analysis: since the log's first sample; the gateway:
  since its start). It holds for the analysed run only (a thermal history); an ECU restart (its time running
  back) keeps t running from where it was, without the restart's downtime.
* ``[wheels.POS.sincos.radius_revolution]`` (``amplitude`` V, ``periods``, ``cos``, ``sin``): an amplitude
  varying once per mechanical revolution (eccentric magnet), expected radius ``r_exp = amplitude g``,
  ``g = 1 + cos cos(phi / P) + sin sin(phi / P)``, phi = the corrected electrical angle unwrapped since the
  first sample. Both channels are divided by g after steps 1-4: the angle is untouched and every radius the
  estimators report - the one the health checks (LOSS_OF_SIGNAL, DEGRADED_SIGNAL) and the fused policy judge -
  is r / g. For P > 1 a break in the samples (a gap, an ECU restart, a radius below the loss-of-signal level)
  loses the mechanical phase: g = 1 from then on (P = 1 needs no phase count and re-anchors at once).

Sin-Cos ECU clock error (``[wheels.POS.sincos] clock_ppm``): speed and acceleration are
scaled by ``k = 1 + clock_ppm 1e-6`` (k and k^2), the factor ``f[SC_CLOCK]`` of the correction's
state, applied by the kernel ``scale_sincos_estimate`` (the engine's wheel step, ``gateway/engine/wheel.py``;
``wrap_sincos(est)`` for a class).

Relative latency of the two sensors of a wheel (``[wheels.POS] sensor_lag_s``, s, positive when the
Sin-Cos speed lags the tone wheel's): the Sin-Cos/tone-wheel cross-check (fault SENSOR_DISAGREEMENT)
compares the two at matching instants. The outputs are not shifted: only the difference is known, not
which ECU is late.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np

from .engine._jit import njit_noalloc
from .estimators.kinds import EST_ACCEL, EST_SIZE, EST_SPEED
from .faults import LOS_RADIUS
from .tomlfile import read_toml

WHEELS = ("FL", "FR", "RL", "RR")
MAX_OMEGA_E = 3000.0       # rad/s electrical: clamp of the tracked speed (a gap or a glitch cannot blow it up)
OMEGA_SMOOTHING = 0.25     # first-order smoothing of the electrical speed used for the delay correction
SINCOS_DT = 1e-3


class CalibrationError(ValueError):
    """The calibration file is wrong; the message names the key."""


# ---------------------------------------------------------------- Sin-Cos
# state of the correction kernel (docs/engine.md): f = the slots below, then (re, im) x A per harmonic;
# i = [number of harmonics, offset of their (re, im) in f, their orders ...]
SC_OFFSET_SIN, SC_OFFSET_COS = 0, 1   # V
SC_GAIN_SIN, SC_GAIN_COS = 2, 3       # 1 / sqrt(gain_ratio), sqrt(gain_ratio)
SC_QUADRATURE = 4                     # rad
SC_SIN_Q, SC_COS_Q = 5, 6             # sin and cos of the static quadrature
SC_CHANNEL_DELAY = 7                  # s
SC_SAMPLE_DT = 8                      # s
SC_CLOCK = 9                          # 1 + clock_ppm 1e-6: speed x k, acceleration x k^2
SC_PREV = 10                          # state: corrected angle of the previous sample (NaN: none)
SC_OMEGA = 11                         # state: tracked electrical speed, rad/s
SC_RATE_SIN, SC_RATE_COS = 12, 13     # V/s: offset drift (offset_drift)
SC_T_REF = 14                         # s since the first sample at which the offsets are offset_sin/cos
SC_T_BASE = 15                        # state: ECU time of elapsed time 0 (NaN: no sample yet)
SC_T_LAST = 16                        # state: ECU time of the previous sample
SC_REV_COS, SC_REV_SIN = 17, 18       # radius_revolution: g = 1 + cos cos(phi / P) + sin sin(phi / P)
SC_REV_PERIODS = 19                   # P
SC_REV_PHASE = 20                     # state: corrected electrical angle unwrapped since the first sample (NaN)
SC_REV_LOST = 21                      # state: 1 once the mechanical phase is lost (P > 1 after a break)
SC_F = 22
SC_NHARM, SC_HARM, SC_FLAGS, SC_ORDERS = 0, 1, 2, 3
FLAG_DRIFT, FLAG_REVOLUTION = 1, 2
TWO_PI = 2.0 * math.pi


@dataclass
class SinCosCorrection:
    offset_sin: float = 0.0
    offset_cos: float = 0.0
    gain_ratio: float = 1.0
    quadrature: float = 0.0
    channel_delay: float = 0.0
    amplitude: float = 4.5
    harmonics: list[tuple[int, float, float]] = field(default_factory=list)  # (order, re, im)
    clock_ppm: float = 0.0
    sample_dt: float = SINCOS_DT
    rate_sin: float = 0.0              # V/s: offsets drifting linearly, offset + rate (t - t_ref) (this run only)
    rate_cos: float = 0.0
    t_ref: float = 0.0                 # s since the first sample at which offset_sin/offset_cos hold
    revolution_cos: float = 0.0        # expected radius amplitude x g (module docstring), relative to amplitude
    revolution_sin: float = 0.0
    revolution_periods: int = 1
    revolution_amplitude: float = math.nan   # V, the fitted r0 (informational: the checks judge r / g)

    def __post_init__(self):
        self._gs = 1.0 / math.sqrt(self.gain_ratio)
        self._gc = math.sqrt(self.gain_ratio)
        self._sq, self._cq = math.sin(self.quadrature), math.cos(self.quadrature)
        self._harm = [(int(m), self.amplitude * re, self.amplitude * im) for m, re, im in self.harmonics
                      if re or im]
        self._f, self._i = build_sincos_correction(self)

    @property
    def identity(self) -> bool:
        return not (self.offset_sin or self.offset_cos or self.gain_ratio != 1.0 or self.quadrature
                    or self.channel_delay or self._harm or self.rate_sin or self.rate_cos
                    or self.revolution_cos or self.revolution_sin)

    def reset(self) -> None:
        """Forget the delay correction's speed tracker (a gap the sample stream cannot bridge)."""
        reset_sincos_correction(self._f, self._i)

    # -- one sample
    def _one(self, s: float, c: float) -> tuple[float, float]:
        return correct_sincos(self._f, self._i, float(s), float(c))

    def apply(self, sin0, cos0, sin1, cos1):
        f, i = self._f, self._i
        s0, c0 = correct_sincos(f, i, float(sin0), float(cos0))
        s1, c1 = correct_sincos(f, i, float(sin1), float(cos1))
        return s0, c0, s1, c1

    # -- whole records (the analysis): the same kernel in an njit loop
    def apply_arrays(self, sin: np.ndarray, cos: np.ndarray, segment: np.ndarray | None = None,
                     t: np.ndarray | None = None):
        """Correct whole arrays of samples from a fresh tracker; equal to calling ``apply`` sample by sample
        (the delay correction's speed tracker restarts at each new ``segment`` id, where the streaming
        form cannot know of the gap). ``t``: the samples' ECU times (s) for the time-dependent tables
        (None: consecutive samples ``sample_dt`` apart)."""
        f, i = build_sincos_correction(self)
        s = np.ascontiguousarray(sin, dtype=float)
        c = np.ascontiguousarray(cos, dtype=float)
        seg = np.zeros(len(s), np.int64) if segment is None else np.ascontiguousarray(segment, dtype=np.int64)
        tt = np.arange(len(s)) * self.sample_dt if t is None else np.ascontiguousarray(t, dtype=float)
        if not len(s) == len(c) == len(seg) == len(tt):
            raise ValueError(f"sin, cos, segment and t must have the same length, got {len(s)}, {len(c)}, "
                             f"{len(seg)}, {len(tt)}")
        out_s, out_c = np.empty(len(s)), np.empty(len(s))
        _correct_sincos_arrays(f, i, tt, s, c, seg, out_s, out_c)
        return out_s, out_c


def build_sincos_correction(corr: SinCosCorrection | None) -> tuple[np.ndarray, np.ndarray]:
    """State (f, i) of ``correct_sincos`` for a Sin-Cos correction, tracker reset; None gives the identity."""
    corr = corr if corr is not None else SinCosCorrection()
    harm = [(int(m), corr.amplitude * re, corr.amplitude * im) for m, re, im in corr.harmonics if re or im]
    f = np.zeros(SC_F + 2 * len(harm))
    i = np.zeros(SC_ORDERS + len(harm), dtype=np.int64)
    f[SC_OFFSET_SIN], f[SC_OFFSET_COS] = corr.offset_sin, corr.offset_cos
    f[SC_GAIN_SIN], f[SC_GAIN_COS] = 1.0 / math.sqrt(corr.gain_ratio), math.sqrt(corr.gain_ratio)
    f[SC_QUADRATURE] = corr.quadrature
    f[SC_SIN_Q], f[SC_COS_Q] = math.sin(corr.quadrature), math.cos(corr.quadrature)
    f[SC_CHANNEL_DELAY] = corr.channel_delay
    f[SC_SAMPLE_DT] = corr.sample_dt
    f[SC_CLOCK] = 1.0 + corr.clock_ppm * 1e-6
    f[SC_RATE_SIN], f[SC_RATE_COS], f[SC_T_REF] = corr.rate_sin, corr.rate_cos, corr.t_ref
    f[SC_REV_COS], f[SC_REV_SIN] = corr.revolution_cos, corr.revolution_sin
    f[SC_REV_PERIODS] = corr.revolution_periods
    i[SC_NHARM], i[SC_HARM] = len(harm), SC_F
    i[SC_FLAGS] = (FLAG_DRIFT if corr.rate_sin or corr.rate_cos else 0) | \
        (FLAG_REVOLUTION if corr.revolution_cos or corr.revolution_sin else 0)
    for k, (m, hr, hi) in enumerate(harm):
        i[SC_ORDERS + k] = m
        f[SC_F + 2 * k], f[SC_F + 2 * k + 1] = hr, hi
    reset_sincos_correction(f, i)
    _reset_time(f)
    return f, i


@njit_noalloc
def reset_sincos_correction(f, i):
    """Restart the delay correction's speed tracker (the elapsed time and the mechanical phase run on)."""
    f[SC_PREV] = math.nan
    f[SC_OMEGA] = 0.0


def _reset_time(f):
    """No sample seen yet: the elapsed time and the mechanical phase start at the next one."""
    f[SC_T_BASE] = f[SC_T_LAST] = f[SC_REV_PHASE] = math.nan
    f[SC_REV_LOST] = 0.0


@njit_noalloc
def _cos_sin_m(u, v, m):
    """cos(m theta), sin(m theta) from cos and sin by repeated complex multiplication (m may be negative)."""
    cm, sm = 1.0, 0.0
    vv = v if m > 0 else -v
    for _ in range(abs(m)):
        cm, sm = cm * u - sm * vv, cm * vv + sm * u
    return cm, sm


@njit_noalloc
def _remove_harmonics(f, i, s, c):
    """z -= A h exp(j m theta) for every harmonic, theta from the corrected signal (two fixed-point passes)."""
    s0, c0 = s, c
    for _ in range(2):
        r = math.sqrt(s * s + c * c)   # not hypot: CPython's and libm's differ in the last bit
        if r == 0.0:
            r = 1.0
        u, v = c / r, s / r               # cos, sin of the current angle estimate
        s, c = s0, c0
        for k in range(i[SC_NHARM]):
            cm, sm = _cos_sin_m(u, v, i[SC_ORDERS + k])
            hr = f[i[SC_HARM] + 2 * k]
            hi = f[i[SC_HARM] + 2 * k + 1]
            # (hr + j hi)(cm + j sm) = hr cm - hi sm + j (hr sm + hi cm)
            c -= hr * cm - hi * sm
            s -= hr * sm + hi * cm
    return s, c


@njit_noalloc
def correct_sincos(f, i, s, c):
    """One Sin-Cos sample, the one after the previous (``sample_dt`` later), corrected: ``correct_sincos_at``."""
    t = f[SC_T_LAST]
    return correct_sincos_at(f, i, t + f[SC_SAMPLE_DT] if t == t else 0.0, s, c)


@njit_noalloc
def _elapsed(f, t):
    """Time since the first sample (s) for a sample at ECU time ``t``, and whether it breaks the sequence
    (not one sample after the previous: a gap, or the ECU's time running back after a restart)."""
    base = f[SC_T_BASE]
    if not (base == base):
        f[SC_T_BASE] = base = t
        broken = False
    else:
        d = t - f[SC_T_LAST]
        broken = abs(d - f[SC_SAMPLE_DT]) > 0.5 * f[SC_SAMPLE_DT]
        if d <= 0.0:
            # a restarted ECU's new time base: keep counting from the previous sample, downtime unknown
            f[SC_T_BASE] = base = t - (f[SC_T_LAST] - base) - f[SC_SAMPLE_DT]
    f[SC_T_LAST] = t
    return t - base, broken


@njit_noalloc
def _expected_radius_factor(f, s, c, broken):
    """g of the module docstring for the corrected sample (s, c); 1.0 when the mechanical phase is unknown."""
    if f[SC_REV_LOST] != 0.0:
        return 1.0
    p = f[SC_REV_PERIODS]
    phi = math.atan2(s, c)
    u = f[SC_REV_PHASE]
    if broken or s * s + c * c < LOS_RADIUS * LOS_RADIUS:
        if p != 1.0:
            f[SC_REV_LOST] = 1.0    # revolutions may have passed unseen (or the angle is noise): phase lost
            return 1.0
        u = math.nan                # P = 1: the electrical angle is the mechanical one, re-anchor
    if u == u:
        d = phi - u
        u += d - TWO_PI * np.rint(d / TWO_PI)
    else:
        u = phi
    f[SC_REV_PHASE] = u
    th = u / p
    return 1.0 + f[SC_REV_COS] * math.cos(th) + f[SC_REV_SIN] * math.sin(th)


@njit_noalloc
def correct_sincos_at(f, i, t, s, c):
    """One Sin-Cos sample at ECU time ``t`` (s) corrected (module docstring: steps 1-4, then the expected
    radius); stateful (the electrical-speed tracker of a channel delay, the elapsed time, the mechanical
    phase). Returns (sin, cos)."""
    elapsed, broken = _elapsed(f, t)
    flags = i[SC_FLAGS]
    o_s, o_c = f[SC_OFFSET_SIN], f[SC_OFFSET_COS]
    if flags & FLAG_DRIFT:
        o_s += f[SC_RATE_SIN] * (elapsed - f[SC_T_REF])
        o_c += f[SC_RATE_COS] * (elapsed - f[SC_T_REF])
    s = (s - o_s) * f[SC_GAIN_SIN]
    c = (c - o_c) * f[SC_GAIN_COS]
    s, c = _static_and_dynamic(f, i, s, c)
    if flags & FLAG_REVOLUTION:
        g = _expected_radius_factor(f, s, c, broken)
        s, c = s / g, c / g        # both channels alike: the angle is untouched, the radius becomes r / g
    return s, c


@njit_noalloc
def _static_and_dynamic(f, i, s, c):
    """Steps 3-4 of the module docstring on offset- and gain-corrected channels."""
    nh = i[SC_NHARM]
    if f[SC_CHANNEL_DELAY] != 0.0:
        # electrical speed from the statically corrected angle (the delay part changes it only slightly)
        c_st = (c + s * f[SC_SIN_Q]) / f[SC_COS_Q]
        ss, cc = _remove_harmonics(f, i, s, c_st) if nh else (s, c_st)
        phi = math.atan2(ss, cc)
        q = f[SC_QUADRATURE] + f[SC_CHANNEL_DELAY] * f[SC_OMEGA]
        prev = f[SC_PREV]
        if prev == prev:   # not NaN: there is a previous sample
            d = phi - prev
            d -= TWO_PI * np.rint(d / TWO_PI)
            w = min(MAX_OMEGA_E, max(-MAX_OMEGA_E, d / f[SC_SAMPLE_DT]))
            f[SC_OMEGA] += OMEGA_SMOOTHING * (w - f[SC_OMEGA])
        f[SC_PREV] = phi
        sq, cq = math.sin(q), math.cos(q)
    else:
        sq, cq = f[SC_SIN_Q], f[SC_COS_Q]
    if sq != 0.0:
        c = (c + s * sq) / cq
    if nh:
        s, c = _remove_harmonics(f, i, s, c)
    return s, c


#: steps 3-4 alone, the online calibration's way of applying what it learned (gateway/engine/learn.py)
correct_quadrature_delay_harmonics = _static_and_dynamic


@njit_noalloc
def _correct_sincos_arrays(f, i, t, s, c, segment, out_s, out_c):
    for k in range(len(s)):
        if k > 0 and segment[k] != segment[k - 1]:
            reset_sincos_correction(f, i)
        out_s[k], out_c[k] = correct_sincos_at(f, i, t[k], s[k], c[k])


@njit_noalloc
def scale_sincos_estimate(f, i, out):
    """The Sin-Cos ECU's clock error undone on an estimate (EST_* slots): speed x k, acceleration x k^2."""
    k = f[SC_CLOCK]
    out[EST_SPEED] = out[EST_SPEED] * k
    out[EST_ACCEL] = out[EST_ACCEL] * k * k


class _ScaledSinCos:
    """A Sin-Cos estimator whose speed and acceleration are rescaled for the ECU's clock error."""

    def __init__(self, inner, corr):
        from .estimators.dispatch_sincos import sincos_kernel_state
        self._inner = inner
        self._state = sincos_kernel_state(inner)
        self._corr_f, self._corr_i = build_sincos_correction(corr)
        self._out = np.empty(EST_SIZE)

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def update(self, t, sin, cos):
        self._inner.push(t, sin, cos)
        return self.estimate()

    def push(self, t, sin, cos):
        self._inner.push(t, sin, cos)

    def estimate(self):
        from .estimators import Estimate
        from .estimators.dispatch_sincos import sincos_estimate
        if not sincos_estimate(*self._state, self._out):
            return None
        scale_sincos_estimate(self._corr_f, self._corr_i, self._out)
        t, speed, accel, radius, stale = self._out.tolist()
        return Estimate(t, speed, accel, radius, "sincos", stale != 0.0)

    def reset(self):
        self._inner.reset()


# ---------------------------------------------------------------- tone wheel
# state of the correction kernel: i = [ppr, 1 if a tooth table], f = [clock scale, tooth_error[0..ppr-1]]
ENC_PPR, ENC_HAS_TABLE = 0, 1
ENC_SCALE, ENC_TABLE = 0, 1
MIN_CORRECTION_OMEGA = 1e-3   # rad/s: below it e_k / omega is meaningless (wheel at rest), edge times kept


@dataclass
class EncoderCorrection:
    ppr: int = 48
    tooth_error: list[float] | None = None   # rad per tooth, index = edge count mod ppr
    clock_ppm: float = 0.0

    def __post_init__(self):
        self._err = np.asarray(self.tooth_error, float) if self.tooth_error else None
        self._scale = 1.0 / (1.0 + self.clock_ppm * 1e-6)

    @property
    def identity(self) -> bool:
        return self._err is None and not self.clock_ppm

    def correct_times(self, edge_count, last_edge_time, frame_time, omega):
        """Whole-record form of what the wrapper does frame by frame: ``correct_encoder`` in an njit loop
        (``omega`` = the previous frame's speed, NaN where there was no new estimate: the last one before it
        is used, as the wrapper keeps it). Returns corrected (last_edge_time, frame_time) arrays."""
        f, i = build_encoder_correction(self)
        count = np.ascontiguousarray(edge_count, dtype=np.int64)
        le = np.ascontiguousarray(last_edge_time, dtype=float)
        ft = np.ascontiguousarray(frame_time, dtype=float)
        w = np.ascontiguousarray(omega, dtype=float)
        le_out, ft_out = np.empty(len(le)), np.empty(len(ft))
        _correct_encoder_arrays(f, i, count, le, ft, w, le_out, ft_out)
        return le_out, ft_out

    def wrap(self, est):
        return _CalibratedEncoder(est, self)


def build_encoder_correction(corr: EncoderCorrection | None) -> tuple[np.ndarray, np.ndarray]:
    """State (f, i) of ``correct_encoder`` for a tone-wheel correction; None gives the identity."""
    corr = corr if corr is not None else EncoderCorrection()
    table = corr._err if corr._err is not None else np.zeros(0)
    if len(table) not in (0, corr.ppr):
        raise ValueError(f"tooth_error has {len(table)} entries; expected ppr = {corr.ppr}")
    f = np.empty(ENC_TABLE + len(table))
    f[ENC_SCALE] = corr._scale
    f[ENC_TABLE:] = table
    i = np.array([corr.ppr, 1 if len(table) else 0], dtype=np.int64)
    return f, i


@numba.njit(cache=True, nogil=True)
def correct_encoder(f, i, edge_count, last_edge_time, frame_time, omega):
    """One ENC frame's times as an ideal tone wheel on an exact clock would have given them: the ECU's
    1 MHz time base rescaled (clock_ppm), and the edge moved to the instant the wheel passed the ideal
    tooth angle, ``t - e_k / |omega|`` (omega: the estimator's previous speed, NaN when none), never
    after the frame. Returns (last_edge_time, frame_time)."""
    le = last_edge_time * f[ENC_SCALE]
    ft = frame_time * f[ENC_SCALE]
    if i[ENC_HAS_TABLE] and math.isfinite(omega) and abs(omega) > MIN_CORRECTION_OMEGA:
        le -= f[ENC_TABLE + edge_count % i[ENC_PPR]] / abs(omega)
        le = min(le, ft)
    return le, ft


@numba.njit(cache=True, nogil=True)
def _correct_encoder_arrays(f, i, edge_count, last_edge_time, frame_time, omega, le_out, ft_out):
    w = math.nan
    for k in range(len(edge_count)):
        if math.isfinite(omega[k]):
            w = omega[k]                       # no new estimate at this frame: the last one is kept
        le_out[k], ft_out[k] = correct_encoder(f, i, edge_count[k], last_edge_time[k], frame_time[k], w)


class _CalibratedEncoder:
    """Feeds an encoder estimator edge times as an ideal tone wheel on an exact clock would have produced."""

    def __init__(self, inner, corr: EncoderCorrection):
        self._inner, self._corr = inner, corr
        self._corr_state = build_encoder_correction(corr)
        self._omega = math.nan

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def reset(self):
        self._omega = math.nan
        self._inner.reset()

    def update(self, edge_count, last_edge_time, frame_time):
        le, ft = correct_encoder(*self._corr_state, int(edge_count), float(last_edge_time), float(frame_time),
                                 self._omega)
        e = self._inner.update(edge_count, le, ft)
        if e is not None and math.isfinite(e.speed):
            self._omega = e.speed
        return e


# ---------------------------------------------------------------- per wheel
@dataclass
class WheelCalibration:
    position: str
    sincos: SinCosCorrection | None = None
    encoder: EncoderCorrection | None = None
    radius_scale: float = 1.0     # effective rolling radius / configured radius (informational)
    sensor_lag_s: float = 0.0     # Sin-Cos speed behind the tone wheel's (s): for the cross-check only

    def apply(self, sin0, cos0, sin1, cos1):
        if self.sincos is None:
            return sin0, cos0, sin1, cos1
        return self.sincos.apply(sin0, cos0, sin1, cos1)

    def wrap_encoder(self, est):
        if self.encoder is None or self.encoder.identity:
            return est
        return self.encoder.wrap(est)

    def wrap_sincos(self, est):
        if self.sincos is None or not self.sincos.clock_ppm:
            return est
        return _ScaledSinCos(est, self.sincos)


# ---------------------------------------------------------------- file
SINCOS_KEYS = {"offset_sin": (-5.0, 5.0), "offset_cos": (-5.0, 5.0), "gain_ratio": (0.5, 2.0),
               "quadrature": (-0.5, 0.5), "channel_delay": (-1e-3, 1e-3), "amplitude": (0.1, 10.0),
               "clock_ppm": (-1e5, 1e5)}
# [wheels.POS.sincos.offset_drift]: key -> (SinCosCorrection field, range); the units are in the names
OFFSET_DRIFT_KEYS = {"t_ref_s": ("t_ref", (0.0, 1e6)), "offset_sin_v": ("offset_sin", (-5.0, 5.0)),
                     "offset_cos_v": ("offset_cos", (-5.0, 5.0)), "rate_sin_v_per_s": ("rate_sin", (-0.2, 0.2)),
                     "rate_cos_v_per_s": ("rate_cos", (-0.2, 0.2))}
# [wheels.POS.sincos.radius_revolution]: amplitude (V), periods, cos and sin relative to the amplitude
REVOLUTION_KEYS = {"amplitude": ("revolution_amplitude", (0.1, 10.0)), "cos": ("revolution_cos", (-0.5, 0.5)),
                   "sin": ("revolution_sin", (-0.5, 0.5))}
MAX_REVOLUTION_DEPTH = 0.5      # hypot(cos, sin): a deeper modulation is a failing signal, not a magnet
ENCODER_KEYS = {"ppr", "tooth_error", "clock_ppm"}
WHEEL_KEYS = {"sincos", "encoder", "radius_scale", "sensor_lag_s", "note"}


def _num(v, where, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise CalibrationError(f"{where} = {v!r} is not valid; expected a number from {lo:g} to {hi:g}")
    return float(v)


def calibration_from_dict(data: dict, where: str = "calibration") -> dict[str, WheelCalibration]:
    if not isinstance(data, dict):
        raise CalibrationError(f"{where}: expected tables")
    unknown = set(data) - {"version", "source", "wheels", "vehicle", "generated_by"}
    if unknown:
        raise CalibrationError(f"{where}: unknown key {sorted(unknown)[0]!r}; expected version, source, "
                               f"[wheels.<POS>] or [vehicle]")
    if data.get("version", 1) != 1:
        raise CalibrationError(f"{where}: version = {data.get('version')!r} is not supported; expected 1")
    wheels = data.get("wheels", {})
    if not isinstance(wheels, dict):
        raise CalibrationError(f"{where}: [wheels] must contain tables [wheels.FL] ... [wheels.RR]")
    out = {}
    for pos, table in wheels.items():
        w = f"{where}: [wheels.{pos}]"
        if pos not in WHEELS:
            raise CalibrationError(f"{w} is not a wheel position; expected one of {', '.join(WHEELS)}")
        if not isinstance(table, dict):
            raise CalibrationError(f"{w} must be a table")
        bad = set(table) - WHEEL_KEYS
        if bad:
            raise CalibrationError(f"{w}: unknown key {sorted(bad)[0]!r}; expected one of {', '.join(sorted(WHEEL_KEYS))}")
        cal = WheelCalibration(pos)
        if "radius_scale" in table:
            cal.radius_scale = _num(table["radius_scale"], f"{w} radius_scale", 0.5, 2.0)
        if "sensor_lag_s" in table:
            cal.sensor_lag_s = _num(table["sensor_lag_s"], f"{w} sensor_lag_s", -0.05, 0.05)
        if "sincos" in table:
            t = table["sincos"]
            ws = f"{where}: [wheels.{pos}.sincos]"
            if not isinstance(t, dict):
                raise CalibrationError(f"{ws} must be a table")
            kw = {}
            for k, v in t.items():
                if k == "harmonic":
                    if not isinstance(v, list):
                        raise CalibrationError(f"{ws} harmonic must be an array of tables {{order, re, im}}")
                    hs = []
                    for i, h in enumerate(v):
                        wh = f"{ws} harmonic[{i}]"
                        if not isinstance(h, dict) or set(h) - {"order", "re", "im"} or "order" not in h:
                            raise CalibrationError(f"{wh}: expected a table with order, re, im")
                        o = h["order"]
                        if isinstance(o, bool) or not isinstance(o, int) or o in (0, 1) or abs(o) > 16:
                            raise CalibrationError(f"{wh} order = {o!r} is not valid; expected an integer "
                                                   f"-16..16 other than 0 and 1")
                        hs.append((o, _num(h.get("re", 0.0), f"{wh} re", -0.5, 0.5),
                                   _num(h.get("im", 0.0), f"{wh} im", -0.5, 0.5)))
                    kw["harmonics"] = hs
                elif k == "offset_drift":
                    kw.update(_offset_drift(v, f"{where}: [wheels.{pos}.sincos.offset_drift]"))
                elif k == "radius_revolution":
                    kw.update(_radius_revolution(v, f"{where}: [wheels.{pos}.sincos.radius_revolution]"))
                elif k in SINCOS_KEYS:
                    kw[k] = _num(v, f"{ws} {k}", *SINCOS_KEYS[k])
                else:
                    raise CalibrationError(f"{ws}: unknown key {k!r}; expected one of "
                                           f"{', '.join(sorted([*SINCOS_KEYS, 'harmonic', 'offset_drift', 'radius_revolution']))}")
            for k in ("offset_sin", "offset_cos"):
                if k in t and isinstance(t.get("offset_drift"), dict) and f"{k}_v" in t["offset_drift"]:
                    raise CalibrationError(f"{ws}: {k} is given twice, here and as {k}_v in "
                                           f"[wheels.{pos}.sincos.offset_drift]; expected one of them")
            cal.sincos = SinCosCorrection(**kw)
        if "encoder" in table:
            t = table["encoder"]
            we = f"{where}: [wheels.{pos}.encoder]"
            if not isinstance(t, dict):
                raise CalibrationError(f"{we} must be a table")
            bad = set(t) - ENCODER_KEYS
            if bad:
                raise CalibrationError(f"{we}: unknown key {sorted(bad)[0]!r}; expected one of "
                                       f"{', '.join(sorted(ENCODER_KEYS))}")
            ppr = t.get("ppr", 48)
            if isinstance(ppr, bool) or not isinstance(ppr, int) or ppr < 1:
                raise CalibrationError(f"{we} ppr = {ppr!r} is not valid; expected an integer >= 1")
            te = t.get("tooth_error")
            if te is not None:
                if not isinstance(te, list) or len(te) != ppr:
                    raise CalibrationError(f"{we} tooth_error must be an array of ppr = {ppr} numbers (rad), "
                                           f"got {len(te) if isinstance(te, list) else type(te).__name__}")
                te = [_num(x, f"{we} tooth_error[{i}]", -0.5, 0.5) for i, x in enumerate(te)]
            clock = _num(t.get("clock_ppm", 0.0), f"{we} clock_ppm", -1e5, 1e5)
            cal.encoder = EncoderCorrection(ppr, te, clock)
        out[pos] = cal
    return out


def _offset_drift(t, where) -> dict:
    """SinCosCorrection fields of an ``offset_drift`` table (offset + rate (t - t_ref_s), this run only)."""
    if not isinstance(t, dict):
        raise CalibrationError(f"{where} must be a table with {', '.join(OFFSET_DRIFT_KEYS)}")
    bad = set(t) - set(OFFSET_DRIFT_KEYS)
    if bad:
        raise CalibrationError(f"{where}: unknown key {sorted(bad)[0]!r}; expected one of "
                               f"{', '.join(OFFSET_DRIFT_KEYS)}")
    return {field_: _num(t[k], f"{where} {k}", *rng) for k, (field_, rng) in OFFSET_DRIFT_KEYS.items() if k in t}


def _radius_revolution(t, where) -> dict:
    """SinCosCorrection fields of a ``radius_revolution`` table (expected radius amplitude x g)."""
    if not isinstance(t, dict):
        raise CalibrationError(f"{where} must be a table with amplitude, periods, cos, sin")
    bad = set(t) - {*REVOLUTION_KEYS, "periods"}
    if bad:
        raise CalibrationError(f"{where}: unknown key {sorted(bad)[0]!r}; expected amplitude, periods, cos, sin")
    kw = {field_: _num(t[k], f"{where} {k}", *rng) for k, (field_, rng) in REVOLUTION_KEYS.items() if k in t}
    p = t.get("periods", 1)
    if isinstance(p, bool) or not isinstance(p, int) or not 1 <= p <= 1000:
        raise CalibrationError(f"{where} periods = {p!r} is not valid; expected an integer from 1 to 1000 "
                               f"(electrical periods per revolution)")
    kw["revolution_periods"] = p
    depth = math.hypot(kw.get("revolution_cos", 0.0), kw.get("revolution_sin", 0.0))
    if depth > MAX_REVOLUTION_DEPTH:
        raise CalibrationError(f"{where}: depth hypot(cos, sin) = {depth:.3g} is not valid; expected at most "
                               f"{MAX_REVOLUTION_DEPTH:g}")
    return kw


def load_calibration(path: str | Path) -> dict[str, WheelCalibration]:
    data = read_toml(path, "calibration", CalibrationError)
    return calibration_from_dict(data, f"calibration {Path(path)}")


# ---------------------------------------------------------------- writing (the analysis)
def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(float(v)) if math.isfinite(v) else '"nan"'
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    raise TypeError(type(v))


def dump_calibration(data: dict, comments: dict[str, str] | None = None) -> str:
    """TOML text for the calibration dict (tables of scalars/arrays and arrays of tables)."""
    comments = comments or {}
    lines = []

    def table(prefix, d):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)
                   and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        aot = {k: v for k, v in d.items() if isinstance(v, list) and v and isinstance(v[0], dict)}
        if not d:
            return
        if prefix and (scalars or not subs):
            lines.append("")
            if prefix in comments:
                lines.extend("# " + c for c in comments[prefix].splitlines())
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            key = f"{prefix}.{k}" if prefix else k
            note = f"  # {comments[key]}" if key in comments else ""
            lines.append(f"{k} = {_fmt(v)}{note}")
        for k, v in aot.items():
            for item in v:
                lines.append(f"[[{prefix}.{k}]]")
                for kk, vv in item.items():
                    lines.append(f"{kk} = {_fmt(vv)}")
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines).lstrip("\n") + "\n"
