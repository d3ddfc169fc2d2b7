"""Online Sin-Cos sensor model: the ellipse the samples actually lie on.

Model (the three imperfections of Alcazar Vargas et al. 2021, Fig. 13, plus
quadrature): ``Sin = A(1+g_s) sin(th) + o_s``, ``Cos = A(1+g_c) cos(th + q) + o_c``.
Fitted as a general conic ``a x^2 + b xy + c y^2 + d x + e y = 1`` by linear
least squares (x = Cos, y = Sin), then converted to the physical parameters.
Needs the samples to cover enough of the circle; otherwise only the mean
radius is reported.
"""
from __future__ import annotations

import math

import numpy as np

MIN_COVERAGE = math.pi  # rad of electrical angle the window must sweep for the full fit


def _phase_range(angle: np.ndarray) -> float:
    """``np.ptp(np.unwrap(angle))``, the same operations without np.unwrap's generality (3x cheaper on
    the 100 samples of a WHEEL_DIAG window, which the daemon fits on its real-time path)."""
    dd = np.diff(angle)
    ddmod = np.mod(dd + math.pi, 2 * math.pi) - math.pi
    ddmod[(ddmod == -math.pi) & (dd > 0)] = math.pi
    correct = ddmod - dd
    correct[np.abs(dd) < math.pi] = 0.0
    up = angle[1:] + np.cumsum(correct)
    a0 = float(angle[0])
    return max(a0, float(up.max())) - min(a0, float(up.min()))


def fit_sincos_ellipse(sin: np.ndarray, cos: np.ndarray) -> dict[str, float]:
    """Physical parameters of the Sin-Cos ellipse (V, relative gains in %, quadrature in deg).

    Keys are the WHEEL_DIAG signal names; missing or NaN where they cannot be determined."""
    y, x = np.asarray(sin, float), np.asarray(cos, float)
    out = {k: float("nan") for k in ("Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos",
                                     "QuadratureError", "ResidualRms")}
    if len(x) < 8:
        return out
    r = np.hypot(x, y)
    mean = float(r.mean())
    dev = r - mean
    out["Amplitude"] = mean
    out["ResidualRms"] = 1000.0 * math.sqrt(float(np.dot(dev, dev)) / len(r))  # mV, r.std(); replaced by
    if _phase_range(np.arctan2(y, x)) < MIN_COVERAGE or mean < 0.1:          # the ellipse residual if it fits
        return out
    s = out["Amplitude"]  # scale to O(1) for conditioning
    xs, ys = x / s, y / s
    m = np.column_stack([xs * xs, xs * ys, ys * ys, xs, ys])
    # normal equations of m coef = 1: half the cost of lstsq's SVD, and O(1) data keeps them well
    # conditioned; the offline path solves the very same 5x5 systems in one batch (offline/diag.py)
    try:
        coef = np.linalg.solve(m.T @ m, m.sum(axis=0))
    except np.linalg.LinAlgError:
        return out
    if not np.isfinite(coef).all():
        return out
    a, b, c, d, e = coef
    det = 4 * a * c - b * b
    if det <= 0 or a <= 0 or c <= 0:
        return out
    xc = (b * e - 2 * c * d) / det
    yc = (b * d - 2 * a * e) / det
    f = 1 + a * xc * xc + b * xc * yc + c * yc * yc  # right-hand side after centring
    if f <= 0:
        return out
    sin_q = b / (2 * math.sqrt(a * c))
    if abs(sin_q) >= 1:
        return out
    cos2 = 1 - sin_q * sin_q
    ac = math.sqrt(f / (a * cos2)) * s
    as_ = math.sqrt(f / (c * cos2)) * s
    amp = 0.5 * (ac + as_)
    out.update(Amplitude=amp, OffsetSin=float(yc * s), OffsetCos=float(xc * s), GainSin=100 * (as_ / amp - 1),
               GainCos=100 * (ac / amp - 1), QuadratureError=math.degrees(math.asin(sin_q)))
    # residual: distance of samples from the fitted ellipse, approximated through the conic value
    u, v = (x - xc * s) / ac, (y - yc * s) / as_
    resid = (np.sqrt(u * u + 2 * sin_q * u * v + v * v) / math.sqrt(cos2) - 1) * amp
    out["ResidualRms"] = float(1000.0 * np.sqrt(np.mean(resid * resid)))
    return out
