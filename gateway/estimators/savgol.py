"""Real-time Savitzky-Golay Sin-Cos method.

Alcazar Vargas et al., "A Novel Method for Determining Angular Speed and
Acceleration Using Sin-Cos Encoders", Sensors 21 (2021) 577
(``../shared/papers/sincos-savitzky-golay-wheel-speed.md``), section 2.

The sine and cosine are each fitted by a polynomial over the last 2S+1 samples
(coefficients from ``scipy.signal.savgol_coeffs``, the paper's Table 1 for
S = 5, order 3); the fit's value and derivatives at the window centre give

    omega = (x y' - x' y) / (x^2 + y^2)        (eq. 7, measured radius instead of A^2)
    alpha = (x y'' - x'' y) / (x^2 + y^2)      (eq. 8)

with a constant delay of S samples (5 ms at 1 kHz). Speed is divided by P, the
electrical periods per revolution, to give the wheel's mechanical speed.
"""
from __future__ import annotations

import math

import numpy as np

from ..engine._jit import njit_noalloc as njit
from .base import ms, one_delay_for_both
from .kinds import EST_ACCEL, EST_RADIUS, EST_SPEED, EST_STALE, EST_T, K_SG
from .sincos_wrapper import KernelSinCos, check_rate_and_periods, ring_put


def savgol_derivative_kernels(side_points: int, order: int, dt: float) -> np.ndarray:
    """Rows: dot-product kernels for the value, 1st and 2nd derivative at the window centre,
    in physical units (V, V/s, V/s^2), ordered oldest sample first (paper eqs. 9-11)."""
    from scipy.signal import savgol_coeffs  # here, not at import: scipy.signal costs seconds to import
    window = 2 * side_points + 1
    if order < 2 or order >= window:
        raise ValueError(f"polynomial order must be 2 .. {window - 1} for {side_points} side points, got {order}")
    return np.vstack([savgol_coeffs(window, order, deriv=d, delta=dt, use="dot") for d in (0, 1, 2)])


# f: these slots, then the kernels (value, 1st, 2nd derivative rows of w) and the doubled rings of
# cosine (x) and sine (y)
SG_DELAY_S = 0    # s, Estimate.t = newest sample time - delay_s (side_points samples)
SG_PERIODS = 1    # electrical periods per revolution
SG_T = 2          # s, time of the newest sample
SG_F = 3
# i:
SG_N = 0          # samples pushed since reset
SG_W = 1          # window, 2 side_points + 1
SG_K = 2          # offset of the 3 x w kernels in f
SG_X = 3          # offset of the cosine ring (2 w) in f
SG_Y = 4          # offset of the sine ring (2 w) in f
SG_I = 5


def build_sg(sample_rate: float = 1000.0, periods: int = 1, side_points: int = 5,
             order: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """State arrays of ``sg`` / ``sg-offline`` (parameters as ``SavitzkyGolaySinCos``), reset. The
    coefficients are scipy.signal.savgol_coeffs', computed here at build time."""
    sample_rate, periods = check_rate_and_periods(sample_rate, periods)
    if int(side_points) != side_points or side_points < 1:
        raise ValueError(f"side_points must be an integer >= 1, got {side_points!r}")
    dt = 1.0 / float(sample_rate)
    k = savgol_derivative_kernels(int(side_points), int(order), dt)
    w = k.shape[1]
    x_at = SG_F + 3 * w
    y_at = x_at + 2 * w
    f = np.zeros(y_at + 2 * w)
    i = np.zeros(SG_I, dtype=np.int64)
    f[SG_DELAY_S] = int(side_points) * dt
    f[SG_PERIODS] = int(periods)
    f[SG_F:x_at] = k.ravel()
    i[SG_W], i[SG_K], i[SG_X], i[SG_Y] = w, SG_F, x_at, y_at
    reset_sg(f, i)
    return f, i


@njit
def reset_sg(f, i):
    i[SG_N] = 0
    f[SG_T] = 0.0
    w = i[SG_W]
    f[i[SG_X]:i[SG_X] + 2 * w] = 0.0
    f[i[SG_Y]:i[SG_Y] + 2 * w] = 0.0


@njit
def push_sg(f, i, t, sin, cos):
    w = i[SG_W]
    k = i[SG_N] % w
    ring_put(f, i[SG_X], w, k, cos)
    ring_put(f, i[SG_Y], w, k, sin)
    i[SG_N] += 1
    f[SG_T] = t


@njit
def _fit(f, kern, ring, w):
    """Dot product of one kernel row with the last w samples of a ring (oldest first)."""
    acc = 0.0
    for k in range(w):
        acc += f[kern + k] * f[ring + k]
    return acc


@njit
def estimate_sg(f, i, out):
    """Eqs. 9-11 (fitted value and derivatives of x = cos, y = sin at the window centre), then eq. 7
    omega = (x y' - x' y) / (x^2 + y^2) and eq. 8 alpha = (x y'' - x'' y) / (x^2 + y^2), per period."""
    n = i[SG_N]
    w = i[SG_W]
    if n < w:
        return False
    start = n % w
    kv = i[SG_K]
    xr = i[SG_X] + start
    yr = i[SG_Y] + start
    x0 = _fit(f, kv, xr, w)
    x1 = _fit(f, kv + w, xr, w)
    x2 = _fit(f, kv + 2 * w, xr, w)
    y0 = _fit(f, kv, yr, w)
    y1 = _fit(f, kv + w, yr, w)
    y2 = _fit(f, kv + 2 * w, yr, w)
    out[EST_T] = f[SG_T] - f[SG_DELAY_S]
    out[EST_STALE] = 0.0
    r2 = x0 * x0 + y0 * y0
    if r2 <= 0.0:
        out[EST_SPEED] = math.nan
        out[EST_ACCEL] = math.nan
        out[EST_RADIUS] = 0.0
        return True
    p = f[SG_PERIODS]
    out[EST_SPEED] = (x0 * y1 - x1 * y0) / r2 / p
    out[EST_ACCEL] = (x0 * y2 - x2 * y0) / r2 / p
    out[EST_RADIUS] = math.sqrt(r2)    # not r2 ** 0.5: compiled it is not pow, to the last bit
    return True


class SavitzkyGolaySinCos(KernelSinCos):
    """Streaming form of the paper's real-time method (``sg``): a wrapper of the kernel ``*_sg``."""

    name = "sg"
    kind = K_SG
    _push_kernel = staticmethod(push_sg)
    _estimate_kernel = staticmethod(estimate_sg)
    _reset_kernel = staticmethod(reset_sg)

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 5, order: int = 3):
        super().__init__(sample_rate, periods)
        self._adopt(*build_sg(sample_rate, periods, side_points, order))
        self.side_points = int(side_points)
        self.order = int(order)
        self.window = int(self._i[SG_W])
        self.kernels = self._f[SG_F:SG_F + 3 * self.window].reshape(3, self.window)   # view of the constants
        self.delay_s = float(self._f[SG_DELAY_S])

    @property
    def warmup_samples(self) -> int:
        return self.window

    def white_noise_rms(self, sigma_phi: float) -> tuple[float, float]:
        """(speed, acceleration) RMS for white phase noise ``sigma_phi`` rad (channel noise / amplitude) at
        low speed, to first order in the noise: eqs. 7-8 pass it through the derivative kernels."""
        k = np.linalg.norm(self.kernels[1:], axis=1) * sigma_phi / self.periods
        return float(k[0]), float(k[1])

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        """The delay is the side points S (eqs. 9-11 at the window centre): a whole number of samples,
        2 to 500 (a cubic needs 2 S + 1 > 4 samples); speed and acceleration share the window."""
        d = one_delay_for_both(cls.name, delay, accel_delay, "window centre")
        if d is None:
            return {}
        side = d * sample_rate
        whole = round(side)
        if abs(side - whole) > 1e-6 or not 2 <= whole <= 500:
            dt = 1.0 / sample_rate
            raise ValueError(f"estimator {cls.name}: delay = {ms(d)} cannot be given; it gives a whole number of "
                             f"samples (side points) from {ms(2 * dt)} to {ms(500 * dt)} in steps of {ms(dt)}")
        return {"side_points": int(whole)}
