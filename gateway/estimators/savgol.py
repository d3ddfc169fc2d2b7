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

import numpy as np
from .base import Estimate, SinCosEstimator


def savgol_derivative_kernels(side_points: int, order: int, dt: float) -> np.ndarray:
    """Rows: dot-product kernels for the value, 1st and 2nd derivative at the window centre,
    in physical units (V, V/s, V/s^2), ordered oldest sample first (paper eqs. 9-11)."""
    from scipy.signal import savgol_coeffs  # here, not at import: scipy.signal costs seconds to import
    window = 2 * side_points + 1
    if order < 2 or order >= window:
        raise ValueError(f"polynomial order must be 2 .. {window - 1} for {side_points} side points, got {order}")
    return np.vstack([savgol_coeffs(window, order, deriv=d, delta=dt, use="dot") for d in (0, 1, 2)])


class SavitzkyGolaySinCos(SinCosEstimator):
    """Streaming form of the paper's real-time method (``sg``)."""

    name = "sg"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 5, order: int = 3):
        super().__init__(sample_rate, periods)
        self.side_points = int(side_points)
        self.order = int(order)
        self.kernels = savgol_derivative_kernels(self.side_points, self.order, self.dt)
        self.window = 2 * self.side_points + 1
        self.delay_s = self.side_points * self.dt
        self.reset()

    @property
    def warmup_samples(self) -> int:
        return self.window

    def reset(self) -> None:
        # Ring buffer doubled so the last `window` samples are always one contiguous slice.
        self._x = np.zeros(2 * self.window)
        self._y = np.zeros(2 * self.window)
        self._n = 0

    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        self.push(t, sin, cos)
        return self.estimate()

    def push(self, t: float, sin: float, cos: float) -> None:
        w = self.window
        i = self._n % w
        self._x[i] = self._x[i + w] = cos
        self._y[i] = self._y[i + w] = sin
        self._n += 1
        self._t = t

    def estimate(self) -> Estimate | None:
        w = self.window
        if self._n < w:
            return None
        start = self._n % w
        x = self.kernels @ self._x[start:start + w]
        y = self.kernels @ self._y[start:start + w]
        return _estimate(self._t - self.delay_s, x, y, self.periods)

    @classmethod
    def batch(cls, t, sin, cos, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 5,
              order: int = 3) -> dict[str, np.ndarray]:
        dt = 1.0 / sample_rate
        k = savgol_derivative_kernels(side_points, order, dt)
        return _batch_from_kernels(np.asarray(t, float), np.asarray(sin, float), np.asarray(cos, float), k,
                                   side_points * dt, periods)


def _estimate(t, x, y, periods) -> Estimate:
    r2 = x[0] * x[0] + y[0] * y[0]
    if r2 <= 0.0:
        return Estimate(t, float("nan"), float("nan"), 0.0)
    speed = (x[0] * y[1] - x[1] * y[0]) / r2 / periods
    accel = (x[0] * y[2] - x[2] * y[0]) / r2 / periods
    return Estimate(t, speed, accel, r2 ** 0.5)


def _batch_from_kernels(t, sin, cos, kernels, delay, periods) -> dict[str, np.ndarray]:
    n, w = len(t), kernels.shape[1]
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    if n < w:
        return out
    xw = np.lib.stride_tricks.sliding_window_view(cos, w)  # row j = samples j .. j+w-1
    yw = np.lib.stride_tricks.sliding_window_view(sin, w)
    x = xw @ kernels.T  # columns: value, 1st, 2nd derivative
    y = yw @ kernels.T
    r2 = x[:, 0] ** 2 + y[:, 0] ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        out["speed"][w - 1:] = (x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]) / r2 / periods
        out["accel"][w - 1:] = (x[:, 0] * y[:, 2] - x[:, 2] * y[:, 0]) / r2 / periods
    out["radius"][w - 1:] = np.sqrt(r2)
    out["t"][w - 1:] = t[w - 1:] - delay
    return out
