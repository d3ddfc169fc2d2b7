"""Amplitude varying once per mechanical revolution (an eccentric or tilted magnet), fitted on the radius.

The Sin-Cos sensor sees a field whose strength follows the magnet's distance: ``r = A (1 + m_c cos th_m +
m_s sin th_m)`` with ``th_m`` the mechanical angle (the electrical angle / P). Both channels scale alike,
so the angle - and the speed - are exact; only the radius that the health checks judge
(DEGRADED_SIGNAL, LOSS_OF_SIGNAL) moves. It is therefore not a correction of the samples but an *expected
radius*: fitted after the selection of the channel effects (which it must not absorb: at P = 1 it looks
like an offset on the radius, but an offset also moves the angle), on the radius of the corrected samples
against the mechanical angle, by linear least squares on the training blocks, judged on the held-out ones
like every catalogued effect (gain, z, Wald).

The mechanical angle is the corrected electrical angle unwrapped from the log's first sample, / P: exact
for P = 1; for P > 1 its phase is that of this power-up of the ECU and of a log without gaps (the same as
the tone-wheel tooth table).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from .common import heldout_test, ls_covariance, lstsq
from .effects import SinCosEffect, register
from .selection import MIN_GAIN, MIN_Z, WALD_P

MAX_DEPTH = 0.5       # a modulation deeper than this is no eccentric magnet but a failing signal


class AmplitudeRevolution(SinCosEffect):
    name = "sincos_amplitude_revolution"
    tied_to = ("the magnet or target off-centre or tilted: the field amplitude the sensor sees varies once per "
               "mechanical revolution, equally on both channels")
    signature = "radius residual at mechanical order 1 (electrical order 1/P) with no angle error"
    params = ("amp_cos", "amp_sin")
    units = {"amp_cos": "(rel. to A)", "amp_sin": "(rel. to A)"}
    corrects = False
    action = ("expected radius for the health checks (radius_revolution in calibration.toml, applied by "
              "--calibration); the angle and the speed are exact and not touched")

    def applicable(self, analysis) -> bool:
        return False      # not in the channel-effect selection: fitted on the radius afterwards (fit_revolution)

    def summary(self, params, sigma):
        d = math.hypot(params["amp_cos"], params["amp_sin"])
        ph = math.degrees(math.atan2(params["amp_sin"], params["amp_cos"]))
        s = math.hypot(sigma.get("amp_cos", 0.0), sigma.get("amp_sin", 0.0)) / math.sqrt(2)
        return f"depth {100 * d:.2f} ± {100 * s:.2f} % of A, peak at mechanical angle {ph:.0f} deg"

    def implausible(self, params, analysis):
        d = math.hypot(params.get("amp_cos", 0.0), params.get("amp_sin", 0.0))
        return [] if d <= MAX_DEPTH else [f"depth {d:.0%} beyond {MAX_DEPTH:.0%}: not an eccentric magnet but a "
                                          "failing signal (connector, air gap)"]


AMPLITUDE_REVOLUTION = register(AmplitudeRevolution())


def mechanical_angle(an, corr) -> np.ndarray:
    """Per sample of the stream: the corrected electrical angle unwrapped from the first sample, / P."""
    s, c = corr.apply_arrays(an.s, an.c, an.stream.segment)
    return np.unwrap(np.arctan2(s, c)) / an.periods


def _rows(an, corr, part, th_m, stride):
    ys, X, idx = [], [], []
    for p in an.pieces(part):
        sel = p.sel[::stride]
        s, c = an.corrected(p, corr)
        r = np.hypot(s, c)[::stride]
        ys.append(r / np.mean(r) - 1.0)          # the piece's own amplitude: a slow amplitude drift is no line
        X.append(np.column_stack([np.cos(th_m[sel]), np.sin(th_m[sel])]))
        idx.append(np.full(len(sel), p.block))
    if not ys:
        return np.zeros(0), np.zeros((0, 2)), np.zeros(0, int)
    return np.concatenate(ys), np.vstack(X), np.concatenate(idx)


def fit_revolution(an, sel, log=None) -> dict | None:
    """Fit and judge the once-per-revolution amplitude on the radius of the sensor corrected by ``sel``.
    Returns the report entry (name, params, uncertainty, held-out gain, z, eligible, ...) or None."""
    sc_eff = [e for e in sel.active if isinstance(e, SinCosEffect)]
    corr = an.correction(sc_eff, sel.fit_train if sc_eff else None)
    th_m = mechanical_angle(an, corr)
    n_train = sum(len(p.sel) for p in an.pieces("train"))
    stride = max(1, n_train // 200_000)
    y, X, blk = _rows(an, corr, "train", th_m, stride)
    yt, Xt, _ = _rows(an, corr, "test", th_m, stride)
    if len(y) < 100 or len(yt) < 100:
        return None
    coef = lstsq(X, y)
    res = y - X @ coef
    cov = ls_covariance(X, res, np.floor(np.arange(len(y)) * 60 / len(y)).astype(int))
    try:
        wald = float(coef @ np.linalg.solve(cov, coef))
    except np.linalg.LinAlgError:
        wald = 0.0
    gain, z = heldout_test(yt, yt - Xt @ coef)
    limit = float(chi2.isf(WALD_P, 2))
    params = {"amp_cos": float(coef[0]), "amp_sin": float(coef[1])}
    problems = AMPLITUDE_REVOLUTION.implausible(params, an)
    eligible = gain >= MIN_GAIN and z >= MIN_Z and wald >= limit and not problems
    if log:
        log(f"  {AMPLITUDE_REVOLUTION.name} (on the radius): held-out gain {gain:+.4f} z {z:.1f} wald "
            f"{wald:.1f}/{limit:.1f}{' eligible' if eligible else ''}")
    # final parameters on the whole log, as for the selected effects
    ya, Xa, _ = _rows(an, corr, "all", th_m, stride)
    ca = lstsq(Xa, ya)
    ra = ya - Xa @ ca
    cova = ls_covariance(Xa, ra, np.floor(np.arange(len(ya)) * 60 / len(ya)).astype(int))
    p_all = {"amp_cos": float(ca[0]), "amp_sin": float(ca[1])}
    sig = {"amp_cos": float(math.sqrt(max(cova[0, 0], 0))), "amp_sin": float(math.sqrt(max(cova[1, 1], 0)))}
    e = AMPLITUDE_REVOLUTION
    return {"name": e.name, "params": p_all, "uncertainty": sig, "heldout_gain": gain, "heldout_z": z,
            "wald": wald, "wald_limit": limit, "eligible": bool(eligible), "implausible": problems,
            "tied_to": e.tied_to, "signature": e.signature, "corrects": False, "action": e.action,
            "summary": e.summary(p_all, sig), "amplitude": float(corr.amplitude), "periods": int(an.periods),
            # held-out radius residual (V) against a constant and against the expected radius
            "radius_rms_vs_expected": [float(np.sqrt(np.mean(yt ** 2)) * corr.amplitude),
                                       float(np.sqrt(np.mean((yt - Xt @ coef) ** 2)) * corr.amplitude)],
            "coef_train": [float(coef[0]), float(coef[1])]}


def remove_from_structure(an, sel, inp, item) -> dict:
    """The structure inputs with the fitted modulation taken out of the radius residual (held-out rows)."""
    if "index" not in inp or not len(inp["index"]):
        return inp
    sc_eff = [e for e in sel.active if isinstance(e, SinCosEffect)]
    corr = an.correction(sc_eff, sel.fit_train if sc_eff else None)
    th = mechanical_angle(an, corr)[inp["index"]]
    mc, ms = item["coef_train"]
    out = dict(inp)
    # res_radius is r - mean(r) per piece (V): the modulation there is A (m_c cos + m_s sin)
    out["res_radius"] = inp["res_radius"] - corr.amplitude * (mc * np.cos(th) + ms * np.sin(th))
    return out
