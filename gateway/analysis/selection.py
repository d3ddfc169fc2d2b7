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

* its fitted parameters are physically plausible (``Effect.implausible``: e.g. a track width of
  0.8-2.5 m; outside, the text says which input looks wrong and the effect is not added). An input is
  blamed only from a fit that passes the tests above itself (``Effect.implausible_after`` is told the
  result); otherwise - and when a vehicle effect's regressor barely leaves its quantisation - the text
  says instead why the log cannot tell.

The eligible effect with the largest gain is added; rounds continue until none
is eligible. When no single effect is eligible, an analysis with ``pair_search``
(the linear vehicle model) tries every pair of the remaining effects jointly,
judged by the same rules (each member's Wald test and plausibility): effects that
only pay together - each alone absorbs the other's signature on the training
blocks and loses on held-out time - are then added together. The search never adds an effect the held-out data do not support,
and what is left is handed to ``structure.py`` to say whether it is unstructured.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from scipy.stats import chi2

from .common import heldout_test

MIN_GAIN = 0.02
#: a rival eligible in the round an effect was added whose held-out gain is at least this share of the
#: effect's explains the log as well: the log cannot tell the two apart (a channel delay is a quadrature
#: error at constant speed) and the report says so instead of guessing
INSEPARABLE = 0.95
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
    implausible: list = field(default_factory=list)
    params: dict = field(default_factory=dict)


@dataclass
class Selection:
    active: list = field(default_factory=list)
    gains: dict = field(default_factory=dict)        # effect name -> (gain, z) when added
    trials: list = field(default_factory=list)
    fit_train: object = None
    fit_all: object = None
    joint: dict = field(default_factory=dict)        # effect name -> the partner it was added with
    #: effect name -> the eligible rivals of its round that explain the held-out blocks as well (``INSEPARABLE``)
    #: and were not added after it: what this log cannot tell the effect from
    inseparable: dict = field(default_factory=dict)


class Joint:
    """Two effects tried together (they may only pay together: each alone absorbs the other's signature on
    the training blocks and loses on held-out time)."""

    def __init__(self, a, b):
        self.members = (a, b)
        self.name = f"{a.name} + {b.name}"
        self.channel = a.channel
        self.also_on = tuple(dict.fromkeys((*getattr(a, "also_on", ()), *getattr(b, "also_on", ()))))
        self.not_worse_on = tuple(dict.fromkeys((*getattr(a, "not_worse_on", ()), *getattr(b, "not_worse_on", ()))))


def _try(analysis, sel, group, current, min_gain, min_z, log, rnd):
    """Fit ``sel.active + group`` on the train blocks and judge it on the held-out ones -> Trial and state."""
    label = group[0] if len(group) == 1 else Joint(*group)
    try:
        f = analysis.fit(sel.active + list(group), "train") if len(group) > 1 else \
            group[0].fit(analysis, sel.active, "train")
    except (ValueError, RuntimeError, ArithmeticError) as exc:   # numerically impossible: not eligible
        if log:
            log(f"  {label.name}: fit failed ({exc})")
        return None
    channel = group[0].channel
    r_new = analysis.residual(sel.active + list(group), f, channel, "test")
    r_old = current[channel]
    if len(r_new) != len(r_old) or len(r_new) == 0:
        return None
    floors = getattr(analysis, "floors", {})
    gain, z = heldout_test(r_old, r_new, floor=floors.get(channel, 0.0))
    walds = [(f.wald(c, analysis), float(chi2.isf(WALD_P, max(len(c.param_names(analysis)), 1)))) for c in group]
    wald, limit = min(walds, key=lambda wl: wl[0] / wl[1])
    ok = gain >= min_gain and z >= min_z and all(w >= lim for w, lim in walds)
    also = ""
    for ch in label.also_on:
        g2, z2 = heldout_test(current[ch], analysis.residual(sel.active + list(group), f, ch, "test"),
                              floor=floors.get(ch, 0.0))
        ok = ok and g2 >= min_gain / 2 and z2 >= min_z
        also += f" [{ch}: {g2:+.4f} z {z2:.1f}]"
    for ch in label.not_worse_on:
        g3, z3 = heldout_test(current[ch], analysis.residual(sel.active + list(group), f, ch, "test"),
                              floor=floors.get(ch, 0.0))
        if g3 < -min_gain and z3 <= -min_z:
            ok = False
            also += f" [{ch} worse: {g3:+.4f} z {z3:.1f}]"
    problems, params = [], {}
    for c, (w, lim) in zip(group, walds):
        p, _ = f.of(c, analysis)
        params.update(p)
        # an input is blamed only from a fit that passes its own test: the effect is told how it did
        test = {"passed": gain >= min_gain and z >= min_z and w >= lim, "wald": w, "wald_limit": lim,
                "gain": gain, "min_gain": min_gain, "z": z, "min_z": min_z}
        problems += c.implausible_after(p, analysis, test)
    if problems:
        ok = False
        also += " [implausible: " + "; ".join(problems) + "]"
    confirm = getattr(analysis, "confirms", None)
    if ok and confirm is not None and len(group) == 1:
        # evidence outside the gain: e.g. a radius-only fit must also explain the angle (sincos.py)
        good, share, zc = confirm(sel.active, group[0], f)
        if share == share:   # not NaN: the check applied
            also += f" [angle confirms {share:+.2f} z {zc:.1f}]"
        ok = ok and good
    trial = Trial(label, gain, z, wald, limit, ok, rnd, problems, params)
    if log:
        log(f"  round {rnd} {label.name}: held-out gain {gain:+.4f} z {z:.1f} wald {wald:.1f}/{limit:.1f}"
            f"{also}{' eligible' if ok else ''}")
    return trial, f, r_new


def select(analysis, candidates, min_gain=MIN_GAIN, min_z=MIN_Z, log=None) -> Selection:
    """Forward selection on held-out gain; when no single effect is eligible and the analysis allows it
    (``pair_search``: cheap linear fits), every pair of the remaining effects is tried jointly."""
    sel = Selection()
    cands = [c for c in candidates if c.applicable(analysis)]
    fit = analysis.fit([], "train")
    extra = {ch for c in cands for ch in (*getattr(c, "also_on", ()), *getattr(c, "not_worse_on", ()))}
    current = {ch: analysis.residual([], fit, ch, "test") for ch in (*analysis.channels, *sorted(extra))}
    rnd = 0
    while True:
        rnd += 1
        best = None
        rest = [c for c in cands if c not in sel.active]
        for c in rest:
            got = _try(analysis, sel, [c], current, min_gain, min_z, log, rnd)
            if got is None:
                continue
            trial, f, r_new = got
            sel.trials.append(trial)
            if trial.eligible and (best is None or trial.gain > best[0].gain):
                best = (trial, [c], f)
        if best is None and getattr(analysis, "pair_search", False):
            for i, a in enumerate(rest):
                for b in rest[i + 1:]:
                    if a.channel != b.channel:
                        continue
                    got = _try(analysis, sel, [a, b], current, min_gain, min_z, log, rnd)
                    if got is None:
                        continue
                    trial, f, r_new = got
                    sel.trials.append(trial)
                    if trial.eligible and (best is None or trial.gain > best[0].gain):
                        best = (trial, [a, b], f)
        if best is None:
            break
        trial, group, f = best
        rivals = [t for t in sel.trials if t.round == rnd and t is not trial and t.eligible
                  and not isinstance(t.effect, Joint) and t.effect not in group and t.gain >= INSEPARABLE * trial.gain]
        for c in group:
            sel.active.append(c)
            sel.gains[c.name] = (trial.gain, trial.z)
            if rivals and len(group) == 1:
                sel.inseparable[c.name] = rivals
        if len(group) == 2:
            sel.joint[group[0].name], sel.joint[group[1].name] = group[1].name, group[0].name
        fit = f
        for ch in current:
            current[ch] = analysis.residual(sel.active, fit, ch, "test")
    for name, rivals in list(sel.inseparable.items()):
        rivals = [t for t in rivals if t.effect not in sel.active]      # added later: told apart after all
        if rivals:
            sel.inseparable[name] = rivals
        else:
            del sel.inseparable[name]
    sel.fit_train = fit
    sel.fit_all = analysis.fit(sel.active, "all") if sel.active else fit
    return sel
