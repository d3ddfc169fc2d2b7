"""Unwrapped-phase least-squares fit (``phase-fit``): the project's default Sin-Cos estimator.

Why not differentiate sine and cosine (Alcazar Vargas et al. 2021, eqs. 7-11)?
Eq. 7, omega = (x y' - x' y) / (x^2 + y^2), is exact, but the derivatives x', y'
come from a cubic fitted to a *sinusoid*. At 1 kHz the 11-point window spans
omega * 10 ms of electrical angle: 1 rad at 100 rad/s, 4 rad at 400 rad/s, and a
cubic cannot follow a sinusoid over that much arc, so the estimate bends
(measured: 0.32 rad/s RMS at 100 rad/s, 2.9 at 231, 39 at 400). The cubic is also
the wrong order for the noise: it is chosen for the shape of the sinusoid, not of
the motion.

This estimator instead fits the motion itself. The electrical angle is
``atan2(sin, cos)`` (eq. 3), unwrapped with the help of the current speed, and its
time derivatives are taken by a least-squares polynomial fit *of the phase*
(the Savitzky-Golay idea of eqs. 9-11 applied to theta instead of to x and y):

    speed  = (1/P) sum_k g1_k phi_(n-k)        accel = (1/P) sum_k g2_k phi_(n-k)

with g1 = 1st-derivative kernel of an order-``speed_order`` fit over ``speed_window``,
evaluated ``delay`` before the newest sample, and g2 = 2nd-derivative kernel of an
order-``accel_order`` fit over ``accel_window``, evaluated ``accel_delay`` before it
(``gateway.estimators.bounds.polyfit_kernel``; not necessarily the window centre, and
not necessarily a whole number of samples). Both come from the same ring of phases in
one pass: two delays, one estimator. P = electrical periods per revolution.

Properties that follow:

* no dependence on speed: the phase of a constant-speed wheel is a straight line
  at 0.1 rad/s and at 400 rad/s alike, so the error is the noise alone;
* efficient: for white phase noise the LS fit attains the Cramer-Rao bound of its
  window and lag (``bounds.polyfit_crb``): 0.128 rad/s at 5 ms with 11 samples,
  6 mV noise on 4.5 V and the 2.5 mV ADC step;
* unbiased for constant acceleration at any lag (order 2 for speed, order 3 for
  acceleration when its lag is not the window centre), so ``Estimate.t = t - delay``
  is exact on the paper's braking ramps;
* finite memory: a step in acceleration (ABS cycling) leaves the estimate after
  ``window - delay``.

Default windows for a delay budget d (``speed_window``/``accel_window`` = None):
speed over max(2 d, 10 ms) (centred when d >= 5 ms: at the centre order 1 and 2 are
the same fit), acceleration over max(2 d_a, d_a + 11 ms) with a cubic, d_a =
``accel_delay``. Its default, 15 ms, is the shortest with at most 10 rad/s^2 RMS noise
at constant speed (6 mV on 4.5 V): a wheel-deceleration threshold of an ABS logic
(about -50 rad/s^2) needs it; 5 ms gives ~70 rad/s^2 (``docs/accuracy.md``). They were chosen
on the paper's ABS manoeuvre (steps of 2000 rad/s^2, the hardest case for any
fixed-delay linear estimator) against the constant-speed noise; see
``docs/accuracy.md`` for the trade-off. Longer windows lower the constant-speed noise
and raise the error after each acceleration step.

Speed-aided unwrapping: the innovation ``wrap(atan2 - (phi_prev + step))`` is taken
against a prediction that advances by the tracked per-sample increment ``step``
(an exponential average of past increments, gain ``unwrap_gain``), so electrical
steps of more than pi per sample (P > 1 at speed) still unwrap as long as the
speed changes by less than pi rad/sample between samples. The acquisition itself
(after a reset) needs |omega| P dt < pi (3141/P rad/s at 1 kHz): no sampled
system can tell faster from aliased.

Loss of signal: a sample whose radius is below ``min_radius`` carries no phase;
the tracker coasts (phase advances by ``step``) instead of unwrapping noise, so the
estimate stays finite and recovers within one window when the signal returns.
``Estimate.radius`` (interpolated at ``Estimate.t``) lets the pipeline flag it.
"""
from __future__ import annotations

import math

import numpy as np

from ..engine._jit import njit_noalloc as njit
from .base import ms
from .bounds import polyfit_kernel
from .kinds import EST_ACCEL, EST_RADIUS, EST_SPEED, EST_STALE, EST_T, K_PHASE_FIT
from .sincos_wrapper import KernelSinCos, check_rate_and_periods, ring_put

TWO_PI = 2.0 * math.pi


@njit
def remainder_2pi(x):
    """``math.remainder(x, 2 pi)`` (IEEE remainder, nearest multiple, ties to even), exactly: numba has
    neither math.remainder nor math.fmod. fmod is exact, and each correction is an exact subtraction
    (Sterbenz: the operands are within a factor 2 of each other)."""
    y = TWO_PI
    r = np.fmod(x, 2.0 * y)      # x = 2y k + r, |r| < 2y
    if r > y:
        r -= 2.0 * y
    elif r < -y:
        r += 2.0 * y
    if r > 0.5 * y:              # quotient 2k + 1 is nearer; at exactly y/2 the even 2k wins
        r -= y
    elif r < -0.5 * y:
        r += y
    return r


# ---------------------------------------------------------------- speed-aided unwrapping
# Tracker state inside a kernel's arrays, at float base fb and integer base ib (phase-fit and phase-kf
# embed one each).
TR_MIN_RADIUS = 0   # V
TR_GAIN = 1         # unwrap_gain
TR_PHASE = 2        # rad, unwrapped electrical phase of the newest sample
TR_STEP = 3         # rad per sample, electrical
TR_F = 4            # float slots
TR_N = 0            # samples since reset
TR_I = 1            # integer slots


def tracker_params(min_radius: float, gain: float) -> tuple[float, float]:
    if not 0.0 < gain <= 1.0:
        raise ValueError(f"unwrap_gain must be in (0, 1], got {gain!r}")
    if min_radius < 0.0:
        raise ValueError(f"min_radius must be >= 0 V, got {min_radius!r}")
    return float(min_radius), float(gain)


@njit
def tracker_reset(f, i, fb, ib):
    f[fb + TR_PHASE] = 0.0
    f[fb + TR_STEP] = 0.0
    i[ib + TR_N] = 0


@njit
def tracker_push(f, i, fb, ib, sin, cos):
    """Unwrapped electrical phase and radius of one sample (module docstring: speed-aided unwrapping)."""
    r = math.sqrt(cos * cos + sin * sin)   # not hypot: CPython's and libm's differ in the last bit
    good = r >= f[fb + TR_MIN_RADIUS] and r > 0.0
    if i[ib + TR_N] == 0:
        f[fb + TR_PHASE] = math.atan2(sin, cos) if good else 0.0
    else:
        pred = f[fb + TR_PHASE] + f[fb + TR_STEP]
        if good:
            innov = remainder_2pi(math.atan2(sin, cos) - pred)
            f[fb + TR_PHASE] = pred + innov
            f[fb + TR_STEP] += f[fb + TR_GAIN] * innov
        else:
            f[fb + TR_PHASE] = pred  # coast: no phase information in this sample
    i[ib + TR_N] += 1
    return f[fb + TR_PHASE], r


@njit
def _tracker_push_alone(f, i, sin, cos):
    return tracker_push(f, i, 0, 0, sin, cos)


@njit
def _unwrap_arrays(f, i, sin, cos, ph, r):
    for k in range(len(sin)):
        ph[k], r[k] = tracker_push(f, i, 0, 0, sin[k], cos[k])


class PhaseTracker:
    """Speed-aided unwrapping of atan2(sin, cos) on its own (the kernel ``tracker_push``); one ``push``
    per sample."""

    __slots__ = ("_f", "_i")

    def __init__(self, min_radius: float = 0.2, gain: float = 0.25):
        self._f = np.zeros(TR_F)
        self._i = np.zeros(TR_I, dtype=np.int64)
        self._f[TR_MIN_RADIUS], self._f[TR_GAIN] = tracker_params(min_radius, gain)

    min_radius = property(lambda self: float(self._f[TR_MIN_RADIUS]))
    gain = property(lambda self: float(self._f[TR_GAIN]))
    phase = property(lambda self: float(self._f[TR_PHASE]))
    step = property(lambda self: float(self._f[TR_STEP]))
    n = property(lambda self: int(self._i[TR_N]))

    def reset(self) -> None:
        tracker_reset(self._f, self._i, 0, 0)

    def push(self, sin: float, cos: float) -> tuple[float, float]:
        """Unwrapped electrical phase and radius of one sample."""
        ph, r = _tracker_push_alone(self._f, self._i, float(sin), float(cos))
        return float(ph), float(r)


def unwrap_phase(sin, cos, min_radius: float = 0.2, gain: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Speed-aided unwrapped electrical phase and radius of whole arrays (the same kernel as streaming)."""
    s = np.ascontiguousarray(sin, dtype=float)
    c = np.ascontiguousarray(cos, dtype=float)
    tr = PhaseTracker(min_radius, gain)
    ph = np.empty(len(s))
    r = np.empty(len(s))
    _unwrap_arrays(tr._f, tr._i, s, c, ph, r)
    return ph, r


#: s, the acceleration's default delay (module docstring)
ACCEL_DELAY = 0.015
#: s, the longest delay (either) a user may ask for: a 1 s window of 1000 samples per fit
MAX_DELAY = 0.5


def _windows(sample_rate, delay, accel_delay, speed_window, accel_window, speed_order, accel_order):
    """Lags (samples, may be fractional) and window lengths (samples) for parameters given in s:
    (speed lag, accel lag, speed window, accel window).

    A window of span W s holds round(W fs) + 1 samples; it is enlarged if needed so that it contains
    the evaluation instant and at least order + 1 samples."""
    for key, d in (("delay", delay), ("accel_delay", accel_delay)):
        if not 0.0 <= d <= MAX_DELAY:
            raise ValueError(f"{key} must be 0 to {MAX_DELAY} s, got {d!r}")
    if int(speed_order) < 1:
        raise ValueError(f"speed_order must be >= 1, got {speed_order!r}")
    if int(accel_order) < 2:
        raise ValueError(f"accel_order must be >= 2, got {accel_order!r}")
    lag = delay * sample_rate
    lag_a = accel_delay * sample_rate
    if speed_window is None:
        speed_window = max(2.0 * delay, 0.010)
    if accel_window is None:
        accel_window = max(2.0 * accel_delay, accel_delay + 0.011)
    lv = int(round(speed_window * sample_rate)) + 1
    la = int(round(accel_window * sample_rate)) + 1
    lv = max(lv, int(math.ceil(lag - 1e-9)) + 1, int(speed_order) + 1)
    la = max(la, int(math.ceil(lag_a - 1e-9)) + 1, int(accel_order) + 1)
    return lag, lag_a, lv, la


# ---------------------------------------------------------------- phase-fit kernel
# f: tracker, then these slots, then the kernels kv, ka and the doubled rings of phase and radius
PF_DELAY_S = TR_F + 0    # s, Estimate.t = newest sample time - delay_s
PF_LAG_FRAC = TR_F + 1   # fractional part of the lag (samples), for the radius interpolation
PF_T = TR_F + 2          # s, time of the newest sample
PF_F = TR_F + 3
# i: tracker, then
PF_N = TR_I + 0          # samples pushed since reset
PF_W = TR_I + 1          # window (samples): max(speed_len, accel_len)
PF_LV = TR_I + 2         # speed kernel length
PF_LA = TR_I + 3         # accel kernel length
PF_LAG_INT = TR_I + 4    # whole part of the lag (samples)
PF_KV = TR_I + 5         # offset of kv in f
PF_KA = TR_I + 6         # offset of ka in f
PF_PH = TR_I + 7         # offset of the phase ring (2 w) in f
PF_R = TR_I + 8          # offset of the radius ring (2 w) in f
PF_I = TR_I + 9


def build_phase_fit(sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005,
                    speed_window: float | None = None, accel_window: float | None = None,
                    speed_order: int = 2, accel_order: int = 3, min_radius: float = 0.2,
                    unwrap_gain: float = 0.25, accel_delay: float = ACCEL_DELAY) -> tuple[np.ndarray, np.ndarray]:
    """State arrays of ``phase-fit`` (parameters as ``UnwrappedPhaseFit``), reset."""
    sample_rate, periods = check_rate_and_periods(sample_rate, periods)
    dt = 1.0 / float(sample_rate)
    lag, lag_a, lv, la = _windows(float(sample_rate), float(delay), float(accel_delay), speed_window,
                                  accel_window, speed_order, accel_order)
    # the coefficient kernels are computed here, at build time, in numpy (bounds.polyfit_kernel); each
    # kernel applies to the newest lv (la) phases, so its lag counts from the newest sample
    kv = polyfit_kernel(lv, int(speed_order), lag, 1, dt) / int(periods)
    ka = polyfit_kernel(la, int(accel_order), lag_a, 2, dt) / int(periods)
    w = max(lv, la)
    kv_at = PF_F
    ka_at = kv_at + lv
    ph_at = ka_at + la
    r_at = ph_at + 2 * w
    f = np.zeros(r_at + 2 * w)
    i = np.zeros(PF_I, dtype=np.int64)
    f[TR_MIN_RADIUS], f[TR_GAIN] = tracker_params(min_radius, unwrap_gain)
    lag_int = int(math.floor(lag))
    f[PF_DELAY_S] = lag * dt
    f[PF_LAG_FRAC] = lag - lag_int
    f[kv_at:kv_at + lv] = kv
    f[ka_at:ka_at + la] = ka
    i[PF_W], i[PF_LV], i[PF_LA], i[PF_LAG_INT] = w, lv, la, lag_int
    i[PF_KV], i[PF_KA], i[PF_PH], i[PF_R] = kv_at, ka_at, ph_at, r_at
    reset_phase_fit(f, i)
    return f, i


@njit
def reset_phase_fit(f, i):
    tracker_reset(f, i, 0, 0)
    i[PF_N] = 0
    f[PF_T] = 0.0
    w = i[PF_W]
    f[i[PF_PH]:i[PF_PH] + 2 * w] = 0.0
    f[i[PF_R]:i[PF_R] + 2 * w] = 0.0


@njit
def push_phase_fit(f, i, t, sin, cos):
    ph, r = tracker_push(f, i, 0, 0, sin, cos)
    w = i[PF_W]
    k = i[PF_N] % w
    ring_put(f, i[PF_PH], w, k, ph)
    ring_put(f, i[PF_R], w, k, r)
    i[PF_N] += 1
    f[PF_T] = t


@njit
def estimate_phase_fit(f, i, out):
    """speed = sum_k kv_k phi_(n-k) at t - delay, accel = sum_k ka_k phi_(n-k) at t - accel_delay (module
    docstring); the speed from its own window's worth of samples, the acceleration NaN until its window fills."""
    n = i[PF_N]
    w = i[PF_W]
    lv = i[PF_LV]
    if n < lv:
        return False
    end = i[PF_PH] + n % w + w       # one past the newest phase in the doubled ring
    ref = f[end - 1]                 # kernels sum to zero: subtract a reference for precision
    kv = i[PF_KV]
    speed = 0.0
    for k in range(lv):
        speed += f[kv + k] * (f[end - lv + k] - ref)
    la = i[PF_LA]
    ka = i[PF_KA]
    accel = math.nan
    if n >= la:
        accel = 0.0
        for k in range(la):
            accel += f[ka + k] * (f[end - la + k] - ref)
    # radius interpolated lag samples before the newest one
    rn = i[PF_R] + n % w + w - 1 - i[PF_LAG_INT]
    radius = f[rn]
    frac = f[PF_LAG_FRAC]
    if frac != 0.0:
        radius = radius + frac * (f[rn - 1] - radius)
    out[EST_T] = f[PF_T] - f[PF_DELAY_S]
    out[EST_SPEED] = speed
    out[EST_ACCEL] = accel
    out[EST_RADIUS] = radius
    out[EST_STALE] = 0.0
    return True


class UnwrappedPhaseFit(KernelSinCos):
    """Least-squares fit of the unwrapped electrical phase, evaluated ``delay`` s before the newest
    sample (``phase-fit``); see the module docstring. A wrapper of the kernel ``*_phase_fit``.

    delay         s, the speed's delay: ``Estimate.t`` = sample time - delay (0 to 0.5 s)
    accel_delay   s, the acceleration's delay: it describes sample time - accel_delay (0 to 0.5 s)
    speed_window  s, span of the speed fit (None: max(2 delay, 10 ms)); speed_order its order
    accel_window  s, span of the acceleration fit (None: max(2 accel_delay, accel_delay + 11 ms));
                  accel_order its order
    min_radius    V, samples below it carry no phase (the tracker coasts)
    unwrap_gain   gain of the per-sample increment tracker used to predict the next phase
    """

    name = "phase-fit"
    kind = K_PHASE_FIT
    _push_kernel = staticmethod(push_phase_fit)
    _estimate_kernel = staticmethod(estimate_phase_fit)
    _reset_kernel = staticmethod(reset_phase_fit)

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005,
                 speed_window: float | None = None, accel_window: float | None = None,
                 speed_order: int = 2, accel_order: int = 3, min_radius: float = 0.2,
                 unwrap_gain: float = 0.25, accel_delay: float = ACCEL_DELAY):
        super().__init__(sample_rate, periods)
        self._adopt(*build_phase_fit(sample_rate, periods, delay, speed_window, accel_window, speed_order,
                                     accel_order, min_radius, unwrap_gain, accel_delay))
        f, i = self._f, self._i
        self.delay, self.accel_delay = float(delay), float(accel_delay)
        self.speed_order, self.accel_order = int(speed_order), int(accel_order)
        self.lag = self.delay * self.sample_rate
        self.accel_lag = self.accel_delay * self.sample_rate
        self.speed_len, self.accel_len, self.window = int(i[PF_LV]), int(i[PF_LA]), int(i[PF_W])
        self.delay_s = float(f[PF_DELAY_S])
        self.accel_delay_s = self.accel_lag * self.dt
        self.kv = f[i[PF_KV]:i[PF_KV] + self.speed_len]     # views of the kernel's constants
        self.ka = f[i[PF_KA]:i[PF_KA] + self.accel_len]

    @property
    def warmup_samples(self) -> int:
        return self.speed_len       # the acceleration is NaN until accel_len samples

    def white_noise_rms(self, sigma_phi: float) -> tuple[float, float]:
        """(speed, acceleration) RMS for white electrical-phase noise ``sigma_phi`` rad at constant speed:
        sigma ||kernel||, which is the Cramer-Rao bound of the fit's window at its lag (``bounds.polyfit_crb``)."""
        return float(sigma_phi * np.linalg.norm(self.kv)), float(sigma_phi * np.linalg.norm(self.ka))

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        """Any delays from 0 to ``MAX_DELAY``, fractional samples included: the fits are evaluated there."""
        params = {}
        for key, name, value in (("delay", "delay", delay), ("accel-delay", "accel_delay", accel_delay)):
            if value is None:
                continue
            if not 0.0 <= value <= MAX_DELAY:
                raise ValueError(f"estimator {cls.name}: {key} = {ms(value)} cannot be given; it gives 0 to "
                                 f"{ms(MAX_DELAY)}")
            params[name] = float(value)
        return params
