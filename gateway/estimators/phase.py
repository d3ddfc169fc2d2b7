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

with g1 = 1st-derivative kernel of an order-``speed_order`` fit over ``speed_window``
and g2 = 2nd-derivative kernel of an order-``accel_order`` fit over ``accel_window``,
both evaluated ``delay`` before the newest sample (``gateway.estimators.bounds.
polyfit_kernel``; not necessarily the window centre, and not necessarily a whole
number of samples). P = electrical periods per revolution.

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
the same fit), acceleration over max(2 d, d + 11 ms) with a cubic. They were chosen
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

from .base import Estimate, SinCosEstimator
from .bounds import polyfit_kernel

TWO_PI = 2.0 * math.pi


class PhaseTracker:
    """Speed-aided unwrapping of atan2(sin, cos); one ``push`` per sample.

    Shared by the streaming and the batch form so both do the same arithmetic."""

    __slots__ = ("min_radius", "gain", "phase", "step", "n")

    def __init__(self, min_radius: float = 0.2, gain: float = 0.25):
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"unwrap_gain must be in (0, 1], got {gain!r}")
        if min_radius < 0.0:
            raise ValueError(f"min_radius must be >= 0 V, got {min_radius!r}")
        self.min_radius = float(min_radius)
        self.gain = float(gain)
        self.reset()

    def reset(self) -> None:
        self.phase = 0.0
        self.step = 0.0   # rad per sample, electrical
        self.n = 0

    def push(self, sin: float, cos: float) -> tuple[float, float]:
        """Unwrapped electrical phase and radius of one sample."""
        r = math.hypot(cos, sin)
        good = r >= self.min_radius and r > 0.0
        if self.n == 0:
            self.phase = math.atan2(sin, cos) if good else 0.0
        else:
            pred = self.phase + self.step
            if good:
                innov = math.remainder(math.atan2(sin, cos) - pred, TWO_PI)
                self.phase = pred + innov
                self.step += self.gain * innov
            else:
                self.phase = pred  # coast: no phase information in this sample
        self.n += 1
        return self.phase, r


def _windows(sample_rate, delay, speed_window, accel_window, speed_order, accel_order):
    """Lag (samples, may be fractional) and window lengths (samples) for parameters given in s.

    A window of span W s holds round(W fs) + 1 samples; it is enlarged if needed so that it contains
    the evaluation instant and at least order + 1 samples."""
    if not delay >= 0.0:
        raise ValueError(f"delay must be >= 0 s, got {delay!r}")
    if int(speed_order) < 1:
        raise ValueError(f"speed_order must be >= 1, got {speed_order!r}")
    if int(accel_order) < 2:
        raise ValueError(f"accel_order must be >= 2, got {accel_order!r}")
    lag = delay * sample_rate
    if speed_window is None:
        speed_window = max(2.0 * delay, 0.010)
    if accel_window is None:
        accel_window = max(2.0 * delay, delay + 0.011)
    lv = int(round(speed_window * sample_rate)) + 1
    la = int(round(accel_window * sample_rate)) + 1
    lv = max(lv, int(math.ceil(lag - 1e-9)) + 1, int(speed_order) + 1)
    la = max(la, int(math.ceil(lag - 1e-9)) + 1, int(accel_order) + 1)
    return lag, lv, la


class UnwrappedPhaseFit(SinCosEstimator):
    """Least-squares fit of the unwrapped electrical phase, evaluated ``delay`` s before the newest
    sample (``phase-fit``); see the module docstring.

    delay         s, the declared delay: ``Estimate.t`` = sample time - delay (any value >= 0)
    speed_window  s, span of the speed fit (None: max(2 delay, 10 ms)); speed_order its order
    accel_window  s, span of the acceleration fit (None: max(2 delay, delay + 11 ms)); accel_order
    min_radius    V, samples below it carry no phase (the tracker coasts)
    unwrap_gain   gain of the per-sample increment tracker used to predict the next phase
    """

    name = "phase-fit"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005,
                 speed_window: float | None = None, accel_window: float | None = None,
                 speed_order: int = 2, accel_order: int = 3, min_radius: float = 0.2,
                 unwrap_gain: float = 0.25):
        super().__init__(sample_rate, periods)
        self.delay = float(delay)
        self.lag, self.speed_len, self.accel_len = _windows(self.sample_rate, self.delay, speed_window,
                                                            accel_window, speed_order, accel_order)
        self.speed_order, self.accel_order = int(speed_order), int(accel_order)
        self.kv = polyfit_kernel(self.speed_len, self.speed_order, self.lag, 1, self.dt) / self.periods
        self.ka = polyfit_kernel(self.accel_len, self.accel_order, self.lag, 2, self.dt) / self.periods
        self.window = max(self.speed_len, self.accel_len)
        self.delay_s = self.lag * self.dt
        self._tracker = PhaseTracker(min_radius, unwrap_gain)
        self.reset()

    @property
    def warmup_samples(self) -> int:
        return self.window

    def reset(self) -> None:
        w = self.window
        # Doubled ring buffers: the newest `w` samples are always one contiguous slice.
        self._ph = np.zeros(2 * w)
        self._r = np.zeros(2 * w)
        self._n = 0
        self._tracker.reset()

    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        self.push(t, sin, cos)
        return self.estimate()

    def push(self, t: float, sin: float, cos: float) -> None:
        ph, r = self._tracker.push(sin, cos)
        w = self.window
        i = self._n % w
        self._ph[i] = self._ph[i + w] = ph
        self._r[i] = self._r[i + w] = r
        self._n += 1
        self._t = t

    def estimate(self) -> Estimate | None:
        w = self.window
        if self._n < w:
            return None
        t = self._t
        end = self._n % w + w          # one past the newest sample in the doubled buffer
        ph = self._ph[end - 1]
        ref = ph                       # kernels sum to zero: subtract a reference for precision
        speed = float(np.dot(self.kv, self._ph[end - self.speed_len:end] - ref))
        accel = float(np.dot(self.ka, self._ph[end - self.accel_len:end] - ref))
        radius = _radius_at(self._r[end - w:end], self.lag)
        return Estimate(t - self.delay_s, speed, accel, radius)

    @classmethod
    def batch(cls, t, sin, cos, sample_rate: float = 1000.0, periods: int = 1, delay: float = 0.005,
              speed_window: float | None = None, accel_window: float | None = None, speed_order: int = 2,
              accel_order: int = 3, min_radius: float = 0.2, unwrap_gain: float = 0.25) -> dict[str, np.ndarray]:
        est = cls(sample_rate, periods, delay, speed_window, accel_window, speed_order, accel_order,
                  min_radius, unwrap_gain)
        t = np.asarray(t, float)
        ph, r = unwrap_phase(sin, cos, min_radius, unwrap_gain)
        return est._batch_from_phase(t, ph, r)

    def _batch_from_phase(self, t, ph, r) -> dict[str, np.ndarray]:
        n, w = len(t), self.window
        out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
        out["stale"] = np.zeros(n, dtype=bool)
        if n < w:
            return out
        ref = ph[w - 1:, None]
        pv = np.lib.stride_tricks.sliding_window_view(ph, self.speed_len)[w - self.speed_len:]
        pa = np.lib.stride_tricks.sliding_window_view(ph, self.accel_len)[w - self.accel_len:]
        out["speed"][w - 1:] = (pv - ref) @ self.kv
        out["accel"][w - 1:] = (pa - ref) @ self.ka
        rw = np.lib.stride_tricks.sliding_window_view(r, w)
        out["radius"][w - 1:] = _radius_at_rows(rw, self.lag)
        out["t"][w - 1:] = t[w - 1:] - self.delay_s
        return out


def unwrap_phase(sin, cos, min_radius: float = 0.2, gain: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Speed-aided unwrapped electrical phase and radius of whole arrays (same as streaming)."""
    s = np.asarray(sin, float)
    c = np.asarray(cos, float)
    tr = PhaseTracker(min_radius, gain)
    ph = np.empty(len(s))
    r = np.empty(len(s))
    push = tr.push
    for i, (si, ci) in enumerate(zip(s.tolist(), c.tolist())):
        ph[i], r[i] = push(si, ci)
    return ph, r


def _radius_at(r_window: np.ndarray, lag: float) -> float:
    """Radius interpolated ``lag`` samples before the newest entry of ``r_window``."""
    n = len(r_window) - 1
    k0 = int(math.floor(lag))
    f = lag - k0
    a = float(r_window[n - k0])
    if f == 0.0:
        return a
    return a + f * (float(r_window[n - k0 - 1]) - a)


def _radius_at_rows(rw: np.ndarray, lag: float) -> np.ndarray:
    n = rw.shape[1] - 1
    k0 = int(math.floor(lag))
    f = lag - k0
    a = rw[:, n - k0]
    if f == 0.0:
        return a.copy()
    return a + f * (rw[:, n - k0 - 1] - a)
