"""Sin-Cos channel offsets that drift slowly with time (thermal drift), fitted after the constant effects.

A constant ``sincos_offset`` fitted on a log whose offsets drift is their mean: right in the middle of the
log, wrong at both ends. Here the offsets left after the selected constant correction are measured per
chunk of ~1 s by the algebraic circle fit (``s^2 + c^2 = 2 o_s s + 2 o_c c + k``, linear: Kasa 1976), and
a straight line in ECU time is fitted to the training chunks' offsets (weighted by their LS variance);
the held-out blocks judge it, with the line fixed, on the radius of the samples corrected by it (the radius
needs no motion reference). It is a catalogued effect like the others (gain >= 2 %, z >= 3, Wald), and
the gateway's own estimator measures its effect on the speed. The line holds for this run only: it is a
function of the time since the ECU's first sample, written as ``[wheels.W.sincos.offset_drift]`` and applied
by ``--calibration`` as the same function of the time since the gateway's first sample (the correction
kernel, ``gateway.calibration.correct_sincos_at``); a live tracker would need the offsets re-estimated
online (an ellipse fit with forgetting, as the gateway's online calibration ``gateway/engine/learn.py`` does).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from ..codec import SINCOS_RATE
from ..estimators import ESTIMATORS
from .common import heldout_test, rms
from .effects import SinCosEffect, register
from .selection import MIN_GAIN, MIN_Z, WALD_P

CHUNK_S = 1.0          # s of samples per offset estimate
MIN_CHUNKS_PER_PIECE = 2
MAX_RATE = 0.2         # V/s: a faster "drift" is no thermal drift (a fault, a step)


class OffsetDrift(SinCosEffect):
    name = "sincos_offset_drift"
    tied_to = ("the channels' DC offsets drifting with the ECU's or sensor's temperature: a slow, steady "
               "change over the run")
    signature = ("offsets of the per-second circle fits of the corrected samples changing linearly in time; "
                 "radius line at electrical order 1 growing towards the ends of the log")
    params = ("rate_sin", "rate_cos")
    units = {"rate_sin": "V/s", "rate_cos": "V/s"}
    action = ("offset_sin/offset_cos as a function of the time since the first sample, applied by --calibration "
              "(offset_drift in calibration.toml; this run only)")

    def applicable(self, analysis) -> bool:
        return False       # fitted after the constant effects (fit_drift), not in the selection loop

    def summary(self, params, sigma):
        return ", ".join(f"{k.replace('rate_', 'offset_')} {1e3 * params[k]:+.2f} ± "
                         f"{1e3 * sigma.get(k, math.nan):.2f} mV/s" for k in ("rate_sin", "rate_cos"))

    def implausible(self, params, analysis):
        return [f"{k} {v:+.3f} V/s beyond {MAX_RATE} V/s: not a thermal drift (a step, a fault)"
                for k, v in params.items() if abs(v) > MAX_RATE]


OFFSET_DRIFT = register(OffsetDrift())


def _chunks(an, corr, part):
    """(ECU time, offset_sin, offset_cos, sigma) of every ~1 s chunk of ``part`` after ``corr``: per chunk the
    LS circle ``s^2 + c^2 = 2 a s + 2 b c + d``, all chunks of a piece at once (the 2 x 2 normal equations
    of the centred columns, equal to the 3-column LS; a chunk whose arc is too short for them, a crawling
    wheel, is solved by ``np.linalg.lstsq`` as a whole)."""
    out = []
    for p in an.pieces(part):
        s, c = an.corrected(p, corr)
        t = an.t_ecu[p.sel]
        # at least two chunks per piece: a short log's pieces (four blocks of 1-1.5 s) would give too few
        # chunks for a line, however clearly the offsets move
        n = max(MIN_CHUNKS_PER_PIECE, int(round((t[-1] - t[0]) / CHUNK_S)))
        split = np.array_split(np.arange(len(t)), n)
        starts = np.array([idx[0] if len(idx) else len(t) for idx in split])
        lens = np.array([len(idx) for idx in split])
        use = lens >= 200
        if not use.any():
            continue
        y = s * s + c * c
        nz = lens > 0
        st, ln = starts[nz], lens[nz]
        mean = lambda v: np.add.reduceat(v, st) / ln
        ms, mc, my, mt = mean(s), mean(c), mean(y), mean(t)
        ds, dc, dy = s - np.repeat(ms, ln), c - np.repeat(mc, ln), y - np.repeat(my, ln)
        sss, ssc, scc = (np.add.reduceat(u, st) for u in (ds * ds, ds * dc, dc * dc))
        ssy, scy = np.add.reduceat(ds * dy, st), np.add.reduceat(dc * dy, st)
        det = sss * scc - ssc * ssc
        a = (scc * ssy - ssc * scy) / (2 * np.where(det > 0, det, 1.0))
        b = (sss * scy - ssc * ssy) / (2 * np.where(det > 0, det, 1.0))
        res = dy - 2 * np.repeat(a, ln) * ds - 2 * np.repeat(b, ln) * dc
        sse = np.add.reduceat(res * res, st)
        # (X'X)^-1 of X = [2s, 2c, 1]: its upper 2 x 2 block is the inverse of the centred 4 [[sss, ssc], [ssc, scc]]
        v_a, v_b = scc / (4 * np.where(det > 0, det, 1.0)), sss / (4 * np.where(det > 0, det, 1.0))
        trace = sss + scc
        good = (det > 1e-8 * trace * trace) & (trace > 0)
        for j, k in enumerate(np.flatnonzero(nz)):
            if not use[k]:
                continue
            if good[j]:
                scale = float(sse[j]) / max(lens[k] - 3, 1)
                out.append((float(mt[j]), float(a[j]), float(b[j]), math.sqrt(max(v_a[j] * scale, 1e-18)),
                            math.sqrt(max(v_b[j] * scale, 1e-18))))
                continue
            idx = split[k]
            X = np.column_stack([2 * s[idx], 2 * c[idx], np.ones(len(idx))])
            yy = y[idx]
            coef, *_ = np.linalg.lstsq(X, yy, rcond=None)
            r = yy - X @ coef
            cov = np.linalg.pinv(X.T @ X) * float(r @ r) / max(len(idx) - 3, 1)
            out.append((float(np.mean(t[idx])), coef[0], coef[1], math.sqrt(max(cov[0, 0], 1e-18)),
                        math.sqrt(max(cov[1, 1], 1e-18))))
    return np.array(out) if out else np.zeros((0, 5))


def _line(t, y, sig, t_ref):
    """Weighted LS of y = a + b (t - t_ref) -> (a, b, var_b)."""
    w = 1.0 / np.maximum(sig, 1e-12) ** 2
    X = np.column_stack([np.ones(len(t)), t - t_ref])
    A = X.T @ (X * w[:, None])
    coef = np.linalg.solve(A, X.T @ (w * y))
    res = y - X @ coef
    # scale the covariance by the fit's own scatter (chunk residuals are not exactly their LS variance)
    s2 = float(np.sum(w * res ** 2)) / max(len(t) - 2, 1)
    cov = np.linalg.inv(A) * max(s2, 1.0)
    return float(coef[0]), float(coef[1]), float(cov[1, 1])


def _drift_corrected(an, corr, p, line):
    s, c = an.corrected(p, corr)
    t = an.t_ecu[p.sel]
    (a_s, b_s), (a_c, b_c), t_ref = line
    return s - (a_s + b_s * (t - t_ref)), c - (a_c + b_c * (t - t_ref)), t


def _radius(an, corr, part, line):
    out = []
    for p in an.pieces(part):
        if line is None:
            s, c = an.corrected(p, corr)
        else:
            s, c, _ = _drift_corrected(an, corr, p, line)
        r = np.hypot(s, c)
        out.append(r - r.mean())
    return np.concatenate(out) if out else np.zeros(0)


def _speed_rms(an, corr, line, part="test"):
    """The gateway's estimator on the (drift-)corrected samples against the zero-phase reference of the best
    correction (the drift-corrected angle), held-out."""
    errs = []
    for p in an.pieces(part):
        s_ref, c_ref, t = _drift_corrected(an, corr, p, line[1])
        spl = an.reference(t, np.unwrap(np.arctan2(s_ref, c_ref)))
        if line[0] is None:
            s, c = an.corrected(p, corr)
        else:
            s, c = s_ref, c_ref
        b = ESTIMATORS[an.estimator].batch(t, s, c, sample_rate=SINCOS_RATE, periods=an.periods)
        ok = np.isfinite(b["speed"]) & (b["t"] > t[0] + 0.05) & (b["t"] < t[-1] - 0.05)
        errs.append(b["speed"][ok] - spl(b["t"][ok], 1) / an.periods)
    return rms(np.concatenate(errs)) if errs else math.nan


def _raw_offsets(corr, at_ref, rate) -> dict:
    """Offsets at t_ref and rates in raw ADC volts from the residual line of the corrected channels."""
    rg, sq, cq = math.sqrt(corr.gain_ratio), math.sin(corr.quadrature), math.cos(corr.quadrature)

    def raw(a_s, a_c):
        return a_s * rg, (a_c * cq - a_s * sq) / rg

    (ds, dc), (rs, rc) = raw(*at_ref), raw(*rate)
    return {"offset_sin": float(corr.offset_sin + ds), "offset_cos": float(corr.offset_cos + dc),
            "rate_sin": float(rs), "rate_cos": float(rc)}


def fit_drift(an, sel, log=None) -> dict | None:
    """Fit and judge a linear drift of the offsets left after the selected correction."""
    sc_eff = [e for e in sel.active if isinstance(e, SinCosEffect)]
    corr = an.correction(sc_eff, sel.fit_train if sc_eff else None)
    tr, al = _chunks(an, corr, "train"), _chunks(an, corr, "all")
    if len(tr) < 4 or len(al) < 6:
        return None
    t_ref = float(np.mean(al[:, 0]))           # the constant offsets hold at the log's mean time
    (as_, bs, vbs), (ac, bc, vbc) = _line(tr[:, 0], tr[:, 1], tr[:, 3], t_ref), _line(tr[:, 0], tr[:, 2], tr[:, 4], t_ref)
    line = ((as_, bs), (ac, bc), t_ref)
    gain, z = heldout_test(_radius(an, corr, "test", None), _radius(an, corr, "test", line))
    wald = bs * bs / max(vbs, 1e-30) + bc * bc / max(vbc, 1e-30)
    limit = float(chi2.isf(WALD_P, 2))
    params_train = {"rate_sin": bs, "rate_cos": bc}
    problems = OFFSET_DRIFT.implausible(params_train, an)
    eligible = gain >= MIN_GAIN and z >= MIN_Z and wald >= limit and not problems
    if log:
        log(f"  {OFFSET_DRIFT.name} (per-second circle fits): held-out gain {gain:+.4f} z {z:.1f} wald "
            f"{wald:.1f}/{limit:.1f}{' eligible' if eligible else ''}")
    (as2, bs2, vbs2), (ac2, bc2, vbc2) = _line(al[:, 0], al[:, 1], al[:, 3], t_ref), _line(al[:, 0], al[:, 2], al[:, 4], t_ref)
    p_all = {"rate_sin": bs2, "rate_cos": bc2}
    sig = {"rate_sin": math.sqrt(vbs2), "rate_cos": math.sqrt(vbc2)}
    item = {"name": OFFSET_DRIFT.name, "params": p_all, "uncertainty": sig, "heldout_gain": gain, "heldout_z": z,
            "wald": float(wald), "wald_limit": limit, "eligible": bool(eligible), "implausible": problems,
            "tied_to": OFFSET_DRIFT.tied_to, "signature": OFFSET_DRIFT.signature, "corrects": True,
            "action": OFFSET_DRIFT.action, "summary": OFFSET_DRIFT.summary(p_all, sig),
            # offset(t) = offset_<ch> + rate_<ch> x (t - t_ref_s), t = ECU time since the ECU's first sample
            "t_ref_s": t_ref - float(an.t_ecu[0]),
            # in raw ADC volts: the residual (a_s, a_c) of the corrected channels through the inverse of the
            # correction's linear part, s' = (s - o_s) / sqrt(g), c' = ((c - o_c) sqrt(g) + s' sin q) / cos q
            "raw": _raw_offsets(corr, (as2, ac2), (bs2, bc2)),
            "line_train": [as_, bs, ac, bc, t_ref]}
    if eligible:
        item["speed_rms_heldout"] = [_speed_rms(an, corr, (None, line)), _speed_rms(an, corr, (line, line))]
    return item


def remove_from_structure(an, sel, inp, item) -> dict:
    """The structure inputs (as ``SinCosAnalysis.structure_inputs``) of the samples corrected by the drift
    too, each held-out piece against its own zero-phase reference."""
    from .sincos import STRUCTURE_KEYS
    sc_eff = [e for e in sel.active if isinstance(e, SinCosEffect)]
    corr = an.correction(sc_eff, sel.fit_train if sc_eff else None)
    a_s, b_s, a_c, b_c, t_ref = item["line_train"]
    line = ((a_s, b_s), (a_c, b_c), t_ref)
    rows = []
    for p in an.pieces("test"):
        s, c, t = _drift_corrected(an, corr, p, line)
        phi = np.unwrap(np.arctan2(s, c))
        rows.append(an.structure_rows(p, t, s, c, phi, an.reference(t, phi)))
    return {k: np.concatenate([r[k] for r in rows]) if rows else np.zeros(0) for k in STRUCTURE_KEYS}
