"""The paper's post-processing form of the Savitzky-Golay Sin-Cos method (``sg-offline``).

Alcazar Vargas et al., Sensors 21 (2021) 577, section 2 and Fig. 9: "for data
postprocessing applications, a single convolution of the whole data vector and the
corresponding column of the matrix g is performed. In the latter case, the signal
is not delayed", with 15 side points and a cubic (their reference omega_ref,
alpha_ref of section 3.2). Speed and acceleration are eqs. 7 and 8 on the fitted
x, x', x'', y, y', y'' exactly as in the real-time form (``sg``).

Delay, stated carefully because it is the point of this method:

* **offline** (``SavitzkyGolayOffline.offline``): each value is the fit centred on
  its own sample, using 15 samples after it. Zero delay: row i describes t[i];
  the first and last 15 rows are NaN.
* **streaming** (``update`` / ``batch``, the interface every estimator shares): a
  causal system cannot use samples it has not received, so the value centred on
  sample i can only be emitted when sample i + 15 arrives. It is the same number,
  emitted 15 samples late with ``Estimate.t`` = the centre: ``delay_s`` = 15 / fs
  (15 ms at 1 kHz). This is a reference, not a real-time method.

Like ``sg`` it fits the sinusoids themselves, so it inherits (worse, with a 31-point
window) the high-speed bending of a cubic fitted over a large arc of sinusoid.
"""
from __future__ import annotations

import numpy as np

from .savgol import SavitzkyGolaySinCos, savgol_derivative_kernels


class SavitzkyGolayOffline(SavitzkyGolaySinCos):
    """Zero-delay convolution form of the paper's method, 15 side points, cubic (``sg-offline``)."""

    name = "sg-offline"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 15, order: int = 3):
        super().__init__(sample_rate, periods, side_points, order)

    @classmethod
    def batch(cls, t, sin, cos, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 15,
              order: int = 3) -> dict[str, np.ndarray]:
        """Streaming-equivalent rows: row i is the value centred on sample i - side_points."""
        return super().batch(t, sin, cos, sample_rate=sample_rate, periods=periods, side_points=side_points,
                             order=order)

    @classmethod
    def offline(cls, t, sin, cos, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 15,
                order: int = 3) -> dict[str, np.ndarray]:
        """The post-processing form: row i describes t[i] (zero delay), NaN within ``side_points``
        of either end. Computed with ``np.convolve`` on the whole record, as in the paper."""
        t = np.asarray(t, float)
        x = np.asarray(cos, float)
        y = np.asarray(sin, float)
        n = len(t)
        out = {k: np.full(n, np.nan) for k in ("speed", "accel", "radius")}
        out["t"] = t.copy()
        out["stale"] = np.zeros(n, dtype=bool)
        k = savgol_derivative_kernels(side_points, order, 1.0 / sample_rate)
        w = k.shape[1]
        if n < w:
            return out
        # "valid" convolution with the reversed dot-product kernel == centred dot product.
        fx = [np.convolve(x, row[::-1], mode="valid") for row in k]
        fy = [np.convolve(y, row[::-1], mode="valid") for row in k]
        r2 = fx[0] ** 2 + fy[0] ** 2
        sl = slice(side_points, n - side_points)
        with np.errstate(divide="ignore", invalid="ignore"):
            out["speed"][sl] = (fx[0] * fy[1] - fx[1] * fy[0]) / r2 / periods   # eq. 7
            out["accel"][sl] = (fx[0] * fy[2] - fx[2] * fy[0]) / r2 / periods   # eq. 8
        out["radius"][sl] = np.sqrt(r2)
        return out
