"""Greedy forward selection of effects on held-out gain.

Start from the nominal model. In each round every applicable catalogued effect
not yet in the model is fitted (jointly with those already in) on the train
blocks; the held-out blocks then give its gain: the relative reduction of the
sum of squared residuals on its residual channel, with the effect parameters
fixed and only nuisances (motion, amplitude, clock offset) re-estimated. An
effect is eligible when

* the held-out gain is at least ``MIN_GAIN`` (it matters),
* the held-out improvement is consistent: z >= ``MIN_Z`` for the mean over contiguous
  held-out batches of log(SSE_old / SSE_new) (robust to correlated residuals and to
  effects whose size varies along the log),
* its parameters differ from "absent" on the train fit: Wald chi-square above the
  0.9999 quantile for its number of parameters, and
* it also gains on the channels in ``Effect.also_on`` (Sin-Cos effects: the radius
  residual, which true wheel motion never shows), and makes none in ``Effect.not_worse_on``
  clearly worse (Sin-Cos effects: the angle - a correction that distorts the angle is wrong).

The eligible effect with the largest gain is added; rounds continue until none
is eligible. The search never adds an effect the held-out data do not support,
and what is left is handed to ``structure.py`` to say whether it is unstructured.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from scipy.stats import chi2

from .common import heldout_test

MIN_GAIN = 0.02
MIN_Z = 3.0
WALD_P = 1e-4


@dataclass
class Trial:
    effect: object
    gain: float
    z: float
    wald: float
    wald_limit: float
    eligible: bool
    round: int


@dataclass
class Selection:
    active: list = field(default_factory=list)
    gains: dict = field(default_factory=dict)        # effect name -> (gain, z) when added
    trials: list = field(default_factory=list)
    fit_train: object = None
    fit_all: object = None


def select(analysis, candidates, min_gain=MIN_GAIN, min_z=MIN_Z, log=None) -> Selection:
    sel = Selection()
    cands = [c for c in candidates if c.applicable(analysis)]
    fit = analysis.fit([], "train")
    extra = {ch for c in cands for ch in (*getattr(c, "also_on", ()), *getattr(c, "not_worse_on", ()))}
    current = {ch: analysis.residual([], fit, ch, "test") for ch in (*analysis.channels, *sorted(extra))}
    rnd = 0
    while True:
        rnd += 1
        best = None
        for c in cands:
            if c in sel.active:
                continue
            try:
                f = c.fit(analysis, sel.active, "train")
            except (ValueError, RuntimeError, ArithmeticError) as exc:   # numerically impossible: not eligible
                if log:
                    log(f"  {c.name}: fit failed ({exc})")
                continue
            r_new = analysis.residual(sel.active + [c], f, c.channel, "test")
            r_old = current[c.channel]
            if len(r_new) != len(r_old) or len(r_new) == 0:
                continue
            gain, z = heldout_test(r_old, r_new, floor=getattr(analysis, "floors", {}).get(c.channel, 0.0))
            k = len(c.param_names(analysis))
            wald = f.wald(c, analysis)
            limit = float(chi2.isf(WALD_P, max(k, 1)))
            ok = gain >= min_gain and z >= min_z and wald >= limit
            also = ""
            for ch in getattr(c, "also_on", ()):
                g2, z2 = heldout_test(current[ch], analysis.residual(sel.active + [c], f, ch, "test"),
                                      floor=getattr(analysis, "floors", {}).get(ch, 0.0))
                ok = ok and g2 >= min_gain / 2 and z2 >= min_z
                also += f" [{ch}: {g2:+.4f} z {z2:.1f}]"
            for ch in getattr(c, "not_worse_on", ()):
                g3, z3 = heldout_test(current[ch], analysis.residual(sel.active + [c], f, ch, "test"),
                                      floor=getattr(analysis, "floors", {}).get(ch, 0.0))
                if g3 < -min_gain and z3 <= -min_z:
                    ok = False
                    also += f" [{ch} worse: {g3:+.4f} z {z3:.1f}]"
            confirm = getattr(analysis, "confirms", None)
            if ok and confirm is not None:
                # evidence outside the gain: e.g. a radius-only fit must also explain the angle (model.py)
                good, share, zc = confirm(sel.active, c, f)
                if share == share:   # not NaN: the check applied
                    also += f" [angle confirms {share:+.2f} z {zc:.1f}]"
                ok = ok and good
            sel.trials.append(Trial(c, gain, z, wald, limit, ok, rnd))
            if log:
                log(f"  round {rnd} {c.name}: held-out gain {gain:+.4f} z {z:.1f} wald {wald:.1f}/{limit:.1f}"
                    f"{also}{' eligible' if ok else ''}")
            if ok and (best is None or gain > best[1]):
                best = (c, gain, z, f, r_new)
        if best is None:
            break
        c, gain, z, f, r_new = best
        sel.active.append(c)
        sel.gains[c.name] = (gain, z)
        fit = f
        for ch in current:
            current[ch] = analysis.residual(sel.active, fit, ch, "test")
    sel.fit_train = fit
    sel.fit_all = analysis.fit(sel.active, "all") if sel.active else fit
    return sel
