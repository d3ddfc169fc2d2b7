"""``sincos_model.fit_sincos_ellipse`` for many windows at once (the WHEEL_DIAG model at 10 Hz per wheel).

The streaming path calls the fit once per WHEEL_DIAG frame (about 100 us each:
24,000 calls for a 10-minute four-wheel log). Here the same formulas run over a
stack of windows; the conic fit solves the same normal equations, batched (equal
to rounding: the batched products may sum in another order). Every window whose result
could differ after quantisation - a value within ``TIE_EPS`` LSB of a rounding
tie or of a saturation limit, or a decision (coverage, degenerate conic) within
a hair of its threshold - is recomputed with the real ``fit_sincos_ellipse``, so
the encoded frames are the streaming path's.
"""
from __future__ import annotations

import math

import numpy as np

from .. import sincos_model
from ..sincos_model import fit_sincos_ellipse

KEYS = ("Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError", "ResidualRms")
DECISION_EPS = 1e-9
TIE_EPS = 1e-5   # LSB; the batched values agree with the streaming fit to ~1e-10 LSB (tests/test_offline_engine.py)


def fit_windows(S: np.ndarray, C: np.ndarray, codecs: dict | None = None) -> tuple[dict, int]:
    """Rows of S (sine) and C (cosine), one window per row (>= 8 samples each, equal lengths).

    ``codecs``: {key: SignalCodec} of the WHEEL_DIAG signals, for the tie test. Returns ({key: array}, number
    of windows recomputed with the real function)."""
    m, n = S.shape
    out = {k: np.full(m, np.nan) for k in KEYS}
    if m == 0:
        return out, 0
    y, x = np.asarray(S, float), np.asarray(C, float)
    r = np.hypot(x, y)
    amp0 = r.mean(axis=1)
    out["Amplitude"] = amp0.copy()
    out["ResidualRms"] = 1000.0 * r.std(axis=1)
    phase = np.unwrap(np.arctan2(y, x), axis=1)
    cov = np.ptp(phase, axis=1)
    cover = sincos_model.MIN_COVERAGE
    uncertain = (np.abs(cov - cover) < DECISION_EPS * max(1.0, cover)) | (np.abs(amp0 - 0.1) < DECISION_EPS)
    full = (cov >= cover) & (amp0 >= 0.1)
    idx = np.flatnonzero(full)
    if len(idx):
        s = amp0[idx][:, None]
        xs, ys = x[idx] / s, y[idx] / s
        M = np.stack([xs * xs, xs * ys, ys * ys, xs, ys], axis=-1)
        A = np.matmul(M.transpose(0, 2, 1), M)
        b = M.sum(axis=1)
        try:
            coef = np.linalg.solve(A, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            coef = np.full((len(idx), 5), np.nan)
            uncertain[idx] = True
        a, bb, c, d, e = coef.T
        det = 4 * a * c - bb * bb
        scale = np.abs(4 * a * c) + bb * bb
        unc = (np.abs(det) < 1e-7 * scale) | (np.abs(a) < 1e-9) | (np.abs(c) < 1e-9) | ~np.isfinite(coef).all(axis=1)
        ok = (det > 0) & (a > 0) & (c > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = (bb * e - 2 * c * d) / det
            yc = (bb * d - 2 * a * e) / det
            f = 1 + a * xc * xc + bb * xc * yc + c * yc * yc
            unc |= ok & (np.abs(f) < 1e-9)
            ok &= f > 0
            sin_q = bb / (2 * np.sqrt(a * c))
            unc |= ok & (np.abs(np.abs(sin_q) - 1) < 1e-9)
            ok &= np.abs(sin_q) < 1
            cos2 = 1 - sin_q * sin_q
            ac = np.sqrt(f / (a * cos2)) * s[:, 0]
            as_ = np.sqrt(f / (c * cos2)) * s[:, 0]
            amp = 0.5 * (ac + as_)
        uncertain[idx] |= unc
        j = np.flatnonzero(ok)
        g = idx[j]
        sj, ampj, acj, asj, sqj = s[j, 0], amp[j], ac[j], as_[j], sin_q[j]
        out["Amplitude"][g] = ampj
        out["OffsetSin"][g] = yc[j] * sj
        out["OffsetCos"][g] = xc[j] * sj
        out["GainSin"][g] = 100 * (asj / ampj - 1)
        out["GainCos"][g] = 100 * (acj / ampj - 1)
        out["QuadratureError"][g] = np.degrees(np.arcsin(sqj))
        u = (x[g] - (xc[j] * sj)[:, None]) / acj[:, None]
        v = (y[g] - (yc[j] * sj)[:, None]) / asj[:, None]
        resid = (np.sqrt(u * u + 2 * sqj[:, None] * u * v + v * v) / np.sqrt(cos2[j])[:, None] - 1) * ampj[:, None]
        out["ResidualRms"][g] = 1000.0 * np.sqrt(np.mean(resid * resid, axis=1))
    if codecs:
        for k in KEYS:
            c = codecs.get(k)
            if c is None:
                continue
            v = out[k]
            fin = np.isfinite(v)
            near = np.zeros(m, bool)
            near[fin] = c.near_tie(v[fin], TIE_EPS)
            lsb = abs(c.scale) if c.kind != "identity" else 1.0
            near |= fin & ((np.abs(v - c.minimum) < TIE_EPS * lsb) | (np.abs(v - c.maximum) < TIE_EPS * lsb))
            uncertain |= near
    redo = np.flatnonzero(uncertain)
    for i in redo:
        res = fit_sincos_ellipse(y[i], x[i])
        for k in KEYS:
            out[k][i] = res.get(k, math.nan)
    return out, len(redo)
