"""Online Sin-Cos sensor model: the ellipse the samples actually lie on.

Model (the three imperfections of Alcazar Vargas et al. 2021, Fig. 13, plus
quadrature): ``Sin = A(1+g_s) sin(th) + o_s``, ``Cos = A(1+g_c) cos(th + q) + o_c``.
Fitted as a general conic ``a x^2 + b xy + c y^2 + d x + e y = 1`` by linear
least squares (x = Cos, y = Sin), then converted to the physical parameters.
Needs the samples to cover enough of the circle; otherwise only the mean
radius is reported.

One implementation: the njit kernel ``ellipse_fit_ring`` (over the engine's ring buffer of the last
samples, or ``ellipse_fit_kernel`` over plain arrays) writes the seven WHEEL_DIAG values into a float64[7]
in ``MODEL_FIELDS`` order; ``fit_sincos_ellipse`` is its dict-returning wrapper.
"""
from __future__ import annotations

import math

import numpy as np

from .engine._jit import njit, njit_noalloc

MIN_COVERAGE = math.pi  # rad of electrical angle the window must sweep for the full fit
MIN_SAMPLES = 8
MIN_MEAN_RADIUS = 0.1   # V
#: slots of the model array, the WHEEL_DIAG signal names (V, V, V, %, %, deg, mV)
MODEL_FIELDS = ("Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError", "ResidualRms")
M_AMPLITUDE, M_OFFSET_SIN, M_OFFSET_COS, M_GAIN_SIN, M_GAIN_COS, M_QUADRATURE, M_RESIDUAL = range(7)
MODEL_SIZE = 7


W_A, W_B, W_ROW = 0, 25, 30   # the fit's work array: normal matrix, right-hand side, one data row
WORK_SIZE = 35


@njit_noalloc
def _solve5(w):
    """Solve a x = b in place (a = w[A:A+25] row-major, b = w[B:B+5], x in b) by Gaussian elimination with
    partial pivoting, LAPACK gesv's method; False when a pivot is exactly zero (np.linalg.solve's
    LinAlgError). Not np.linalg.solve: compiled, it loads scipy's LAPACK at every start (0.9 s measured
    here, of a 2 s start budget), and it allocates, which the per-frame path may not."""
    n = 5
    for col in range(n):
        piv = col
        for r in range(col + 1, n):
            if abs(w[W_A + 5 * r + col]) > abs(w[W_A + 5 * piv + col]):
                piv = r
        if w[W_A + 5 * piv + col] == 0.0:
            return False
        if piv != col:
            for q in range(n):
                w[W_A + 5 * col + q], w[W_A + 5 * piv + q] = w[W_A + 5 * piv + q], w[W_A + 5 * col + q]
            w[W_B + col], w[W_B + piv] = w[W_B + piv], w[W_B + col]
        for r in range(col + 1, n):
            m = w[W_A + 5 * r + col] / w[W_A + 5 * col + col]
            for q in range(col, n):
                w[W_A + 5 * r + q] -= m * w[W_A + 5 * col + q]
            w[W_B + r] -= m * w[W_B + col]
    for r in range(n - 1, -1, -1):
        acc = w[W_B + r]
        for q in range(r + 1, n):
            acc -= w[W_A + 5 * r + q] * w[W_B + q]
        w[W_B + r] = acc / w[W_A + 5 * r + r]
    return True


@njit_noalloc
def ellipse_fit_ring(sin, cos, start, n, model, work):
    """Fit the ``n`` samples sin[(start + k) % len], cos[...] (k = 0 .. n-1, oldest first: the coverage test
    unwraps the angle in time order) and write MODEL_FIELDS into ``model`` (NaN where undetermined)."""
    model[:] = math.nan
    if n < MIN_SAMPLES:
        return
    cap = len(sin)
    acc = 0.0
    for k in range(n):
        j = (start + k) % cap
        acc += np.hypot(cos[j], sin[j])
    mean = acc / n
    acc = 0.0
    for k in range(n):
        j = (start + k) % cap
        dev = np.hypot(cos[j], sin[j]) - mean
        acc += dev * dev
    model[M_AMPLITUDE] = mean
    model[M_RESIDUAL] = 1000.0 * math.sqrt(acc / n)   # mV, the radius' std; replaced by the ellipse residual
    # coverage: range of the unwrapped angle (np.unwrap's rule, then its peak-to-peak)
    prev = math.atan2(sin[start % cap], cos[start % cap])
    hi = prev
    lo = prev
    corr = 0.0
    for k in range(1, n):
        j = (start + k) % cap
        a = math.atan2(sin[j], cos[j])
        dd = a - prev
        ddmod = np.mod(dd + math.pi, 2.0 * math.pi) - math.pi
        if ddmod == -math.pi and dd > 0:
            ddmod = math.pi
        if abs(dd) >= math.pi:
            corr += ddmod - dd
        up = a + corr
        hi = max(hi, up)
        lo = min(lo, up)
        prev = a
    if hi - lo < MIN_COVERAGE or mean < MIN_MEAN_RADIUS:
        return
    # conic a x^2 + b xy + c y^2 + d x + e y = 1 by least squares (normal equations), data scaled to O(1)
    s = mean
    w = work                       # caller's storage: the per-frame path allocates nothing
    for p in range(W_ROW):
        w[p] = 0.0
    for k in range(n):
        j = (start + k) % cap
        xs = cos[j] / s
        ys = sin[j] / s
        w[W_ROW + 0] = xs * xs
        w[W_ROW + 1] = xs * ys
        w[W_ROW + 2] = ys * ys
        w[W_ROW + 3] = xs
        w[W_ROW + 4] = ys
        for p in range(5):
            w[W_B + p] += w[W_ROW + p]
            for q in range(5):
                w[W_A + 5 * p + q] += w[W_ROW + p] * w[W_ROW + q]
    if not _solve5(w):
        return
    for p in range(5):
        if not math.isfinite(w[W_B + p]):
            return
    a, b, c, d, e = w[W_B + 0], w[W_B + 1], w[W_B + 2], w[W_B + 3], w[W_B + 4]
    det = 4 * a * c - b * b
    if det <= 0 or a <= 0 or c <= 0:
        return
    xc = (b * e - 2 * c * d) / det
    yc = (b * d - 2 * a * e) / det
    f = 1 + a * xc * xc + b * xc * yc + c * yc * yc  # right-hand side after centring
    if f <= 0:
        return
    sin_q = b / (2 * math.sqrt(a * c))
    if abs(sin_q) >= 1:
        return
    cos2 = 1 - sin_q * sin_q
    ac = math.sqrt(f / (a * cos2)) * s
    as_ = math.sqrt(f / (c * cos2)) * s
    amp = 0.5 * (ac + as_)
    model[M_AMPLITUDE] = amp
    model[M_OFFSET_SIN] = yc * s
    model[M_OFFSET_COS] = xc * s
    model[M_GAIN_SIN] = 100 * (as_ / amp - 1)
    model[M_GAIN_COS] = 100 * (ac / amp - 1)
    model[M_QUADRATURE] = math.degrees(math.asin(sin_q))
    # residual: distance of samples from the fitted ellipse, approximated through the conic value
    acc = 0.0
    for k in range(n):
        j = (start + k) % cap
        u = (cos[j] - xc * s) / ac
        v = (sin[j] - yc * s) / as_
        res = (math.sqrt(u * u + 2 * sin_q * u * v + v * v) / math.sqrt(cos2) - 1) * amp
        acc += res * res
    model[M_RESIDUAL] = 1000.0 * math.sqrt(acc / n)


@njit
def ellipse_fit_kernel(sin, cos, model):
    """``ellipse_fit_ring`` over whole arrays (oldest first)."""
    ellipse_fit_ring(sin, cos, 0, len(sin), model, np.empty(WORK_SIZE))


def fit_sincos_ellipse(sin: np.ndarray, cos: np.ndarray) -> dict[str, float]:
    """Physical parameters of the Sin-Cos ellipse (V, relative gains in %, quadrature in deg).

    Keys are the WHEEL_DIAG signal names; NaN where they cannot be determined."""
    s = np.ascontiguousarray(sin, dtype=float)
    c = np.ascontiguousarray(cos, dtype=float)
    if len(s) != len(c):
        raise ValueError(f"sin and cos must have the same length, got {len(s)} and {len(c)}")
    model = np.empty(MODEL_SIZE)
    ellipse_fit_kernel(s, c, model)
    return dict(zip(MODEL_FIELDS, model.tolist()))
