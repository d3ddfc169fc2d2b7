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
  the first and last 15 rows are NaN. It is the streaming kernel's output moved back by 15 rows
  (the same fit: one implementation, see below).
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

from .kinds import K_SG_OFFLINE
from .savgol import SavitzkyGolaySinCos


class SavitzkyGolayOffline(SavitzkyGolaySinCos):
    """Zero-delay convolution form of the paper's method, 15 side points, cubic (``sg-offline``); the
    ``sg`` kernel with other defaults."""

    name = "sg-offline"
    kind = K_SG_OFFLINE

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 15, order: int = 3):
        super().__init__(sample_rate, periods, side_points, order)

    @classmethod
    def offline(cls, t, sin, cos, sample_rate: float = 1000.0, periods: int = 1, side_points: int = 15,
                order: int = 3) -> dict[str, np.ndarray]:
        """The post-processing form: row i describes t[i] (zero delay), NaN within ``side_points``
        of either end. The paper convolves the whole record with the kernel; the streaming kernel's
        row i + side_points is that very dot product, centred on sample i."""
        t = np.asarray(t, float)
        n = len(t)
        rows = cls.batch(t, sin, cos, sample_rate=sample_rate, periods=periods, side_points=side_points,
                         order=order)
        sp = int(side_points)
        out = {k: np.full(n, np.nan) for k in ("speed", "accel", "radius")}
        out["t"] = t.copy()
        out["stale"] = np.zeros(n, dtype=bool)
        if n < 2 * sp + 1:
            return out
        for k in ("speed", "accel", "radius"):
            out[k][sp:n - sp] = rows[k][2 * sp:]
        return out
