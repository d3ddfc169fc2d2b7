"""Every sentence of a section of the report, written once from what the analysis measured.

A sensor's section (one wheel, Sin-Cos or tone wheel) and a wheel's vehicle section get their effect items
(``effect_item``), the note on how they were fitted (``sincos_fit_note``, ``TONEWHEEL_AGAINST_SINCOS``) and
the sentence on what remains (``unexplained``) here, each from all it depends on: what the other sensor of
the wheel shares (``structure.common_residual``), what one sensor alone cannot tell from wheel motion
(``alone_cannot_tell``), what the log cannot separate (``ambiguity_text``), timing noise on the angle
(``timing_noise``) and effects vetoed as true wheel motion (``pair.veto_true_motion``).
"""
from __future__ import annotations

import math

import numpy as np

from .common import rms
from .effects import ToneWheelEffect
from .sincos import MOTION_RATIO
from .structure import describe, describe_common
from .tonewheel import MOTION_PITCH_SHARE

#: share of the Sin-Cos angle residual's power the tone wheel must be compared on before "not shared by the
#: tone wheel" may call it angle noise (sparse edges at low speed are not compared)
COMMON_COVERAGE = 0.8
#: speed spread (interquartile / median) under which a log is at constant speed: a line at a fixed
#: frequency in time and one at a fixed order of the angle are then the same line
CONSTANT_SPREAD = 0.1

NOTHING_LEFT = "Nothing left to explain"
REMAINS = "Structure remains that no catalogued effect explains: "

TONEWHEEL_AGAINST_SINCOS = (
    "Motion-limited log (the Sin-Cos angle residual shows wheel motion the one-revolution reference cannot "
    "follow): the edges were measured against the calibrated Sin-Cos motion of this wheel plus a smooth "
    "difference (knots three revolutions apart: the two sensors' angle offset and latency), so speed_rms and "
    "angle_rms are against that reference. Motion both sensors see - ABS cycling, a once-per-revolution "
    "speed ripple of the tyre - is the wheel's and cancels; only the teeth remain.")


def effect_item(e, an, sel) -> dict:
    """One selected effect of a section: its whole-log parameters and uncertainty, its held-out gain, what it
    is tied to and does; a tone-wheel effect also its per-tooth pattern with its sigma."""
    p, s = sel.fit_all.of(e, an)
    gain, z = sel.gains[e.name]
    item = {"name": e.name, "params": p, "uncertainty": s, "heldout_gain": gain, "heldout_z": z,
            "tied_to": e.tied_to, "signature": e.signature, "corrects": e.corrects,
            "action": e.action, "summary": e.summary(p, s)}
    if e.name in sel.joint:
        item["joint_with"] = sel.joint[e.name]
    rivals = getattr(sel, "inseparable", {}).get(e.name)
    if rivals:
        # what the log cannot tell it from is said, not guessed (``selection.INSEPARABLE``)
        item["inseparable_from"] = [{"name": t.effect.name, "heldout_gain": t.gain, "heldout_z": t.z,
                                     "params": dict(t.params)} for t in rivals]
        item["summary"] += ("; this log cannot tell it from " + ", ".join(
            f"{t.effect.name} ({t.effect.summary(t.params, {})}, held-out gain {t.gain:.1%} against {gain:.1%})"
            for t in rivals) + ": either explains it as well")
    if isinstance(e, ToneWheelEffect):
        fa = sel.fit_all
        B = e.basis(np.arange(an.ppr), an.ppr)
        names = list(e.param_names(an))
        idx = [fa.names.index(n) for n in names]
        C = fa.cov[np.ix_(idx, idx)]
        item["pattern"] = list(B @ np.array([fa.params[n] for n in names]))
        item["pattern_sigma"] = list(np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", B, C, B), 0)))
    return item


def ambiguity_text(ambiguity: dict, kind: str) -> str:
    """What the log cannot separate where the reference followed the motion (``common.followed_motion``)."""
    a = ambiguity
    return (f"What this log cannot separate: on {a['seconds']:.1f} s of it (at "
            f"{a['speed_min']:.3g}-{a['speed_max']:.3g} rad/s) the wheel's motion changed "
            "faster than a reference with knots one revolution apart follows, so the reference follows it "
            f"(knots {a['knot_interval_s'] * 1e3:.0f} ms apart). There an error locked to the angle up to "
            f"about order {a['max_order']:.0f} {'of the electrical angle' if kind == 'sincos' else 'per revolution'} at "
            f"{a['speed_min']:.3g} rad/s (fewer at higher speeds) "
            "looks exactly like true motion: those stretches add nothing to the fit of such an error (the rest of "
            "the log decides), and no line, outlier or dependence is read from what the reference took as motion.")


def sincos_fit_note(an, jitter: dict | None = None, correlation: float | None = None) -> str:
    """How the Sin-Cos effects of a motion-limited log were fitted (radius mode) and how to judge them; with
    ``jitter``, the tangential excess is noise on the angle the tone wheel does not share (``correlation``)."""
    if jitter is None:
        why = "i.e. the wheel's motion changes faster than the one-period reference follows (ABS cycling)"
        dominated = "is dominated by the motion it misses"
    else:
        why = (f"not shared by the tone wheel (correlation {correlation:+.2f}), so it is not the wheel's motion "
               f"but noise on the angle: sample-timing jitter of about {jitter['jitter_us']:.0f} us RMS at the "
               f"log's {jitter['omega_e']:.0f} rad/s electrical (or angle noise the model lacks)")
        dominated = "is dominated by that noise"
    return (f"Motion-limited log: the angle residual is {an.motion_ratio:.1f} x the radius residual (at most "
            f"about 1 when only the sensor is imperfect), {why}. Sin-Cos effects were therefore fitted on the "
            "radius of the corrected samples alone, which needs no motion reference, " +
            ("and each was confirmed by the angle error it predicts, measured against the tone wheel of this "
             "wheel (which tells a 3rd harmonic from unequal gains). Judge the effects by radius_rms and "
             "speed_rms_vs_tonewheel (the gateway's estimator against the tone wheel's edges): speed_rms "
             f"against the one-period reference {dominated}."
             if an.has_tonewheel else
             "and refused when the angle clearly contradicts them; the 3rd and 2nd harmonics, whose radius "
             "signature is that of gains/quadrature and of an offset, were not tried (a tone wheel on the "
             "wheel would tell them apart). Judge the effects by radius_rms: speed_rms here " +
             ("is dominated by the motion the reference misses." if jitter is None else f"{dominated}.")))


def timing_noise(an, error_after: dict, inp: dict) -> dict | None:
    """Angle noise beyond what the radius shows (noise is isotropic), as an equivalent sampling jitter; None
    when the held-out angle residual shows none (the log was judged motion-limited on its training blocks:
    a kink of the motion there is no noise of the held-out angle)."""
    R = float(error_after.get("radius_rms", math.nan))
    res = np.asarray(inp.get("res_angle", []), float)
    held_out = an.amplitude0 * rms(res) / R if len(res) and R > 0 else math.nan
    if not held_out > MOTION_RATIO:
        return None
    T = min(an.motion_ratio, held_out) * R
    excess_rad = math.sqrt(max(T * T - R * R, 0.0)) / max(an.amplitude0, 1e-9)
    w = np.abs(np.asarray(inp.get("speed", []), float)) * an.periods
    omega_e = float(np.sqrt(np.mean(w ** 2))) if len(w) else math.nan
    jitter = excess_rad / omega_e if omega_e > 0 else math.nan
    return {"angle_excess_rad": excess_rad, "omega_e": omega_e, "jitter_us": jitter * 1e6}


def shows_timing_noise(entry: dict, common: dict | None) -> bool:
    """A radius-mode Sin-Cos section whose angle residual the tone wheel, compared on most of it, does not
    share: it may be angle noise (``timing_noise`` decides)."""
    return (common is not None and entry.get("fit_mode") == "radius" and abs(common["correlation"]) < 0.3
            and common.get("coverage", 1.0) >= COMMON_COVERAGE)


def alone_cannot_tell(an, findings: list, inp: dict, motion_limited: bool) -> tuple[list, list, str]:
    """A sensor with no partner on its wheel: the findings one sensor cannot tell from true wheel motion,
    -> (kept, moved with their reason, the sentence saying so). They are, in the angle residual (the
    Sin-Cos radius, which motion never distorts, keeps all): every finding of a motion-limited log (the
    residual is the motion the reference misses: a Sin-Cos log in radius mode, a tone wheel off by more
    than MOTION_PITCH_SHARE of a pitch); a line at a fixed frequency in time (motion - a torsional
    oscillation - or a disturbance, not an error locked to the angle); and at constant speed a line at a
    fractional order, which is that same time line."""
    if not findings:
        return findings, [], ""
    res = np.asarray(inp.get("res_angle", []), float)
    if an.kind == "sincos":
        limited = motion_limited
        what = "the Sin-Cos angle residual is dominated by wheel motion the one-period reference does not " \
               "follow (motion-limited log, see the fit mode)"
    else:
        pitch = 2 * np.pi / an.ppr
        share = rms(res) / pitch if len(res) else 0.0
        limited = share > MOTION_PITCH_SHARE
        what = (f"the tone-wheel residual is {rms(res):.3g} rad RMS, {share:.0%} of a tooth pitch, far beyond any "
                "tooth error: wheel motion the one-revolution reference does not follow (ABS cycling, a kerb)")
    speed = np.abs(np.asarray(inp.get("speed", []), float))
    med = float(np.median(speed)) if len(speed) else 0.0
    steady = med > 0 and float(np.subtract(*np.percentile(speed, [75, 25]))) < CONSTANT_SPREAD * med
    keep, moved = [], []
    for f in findings:
        if f.get("channel") != "angle":
            keep.append(f)
            continue
        why = None
        if limited:
            why = what
        elif f["kind"] == "time_line":
            why = (f"a line at {f['freq']:.2f} Hz in the angle alone is true motion at that frequency (a torsional "
                   "oscillation) or a disturbance in time, not an error locked to the angle; one sensor cannot "
                   "tell which")
        elif f["kind"] == "order_line" and steady and \
                abs(f["order"] * f.get("periods", 1) - round(f["order"] * f.get("periods", 1))) > 1e-6:
            hz = f["order"] * f.get("periods", 1) * med / (2 * np.pi)
            why = (f"at this log's constant speed ({med / f.get('periods', 1) if an.kind == 'sincos' else med:.3g} "
                   f"rad/s) a line at order {f['order']:g} is one at {hz:.2f} Hz in time: no sensor error is locked "
                   "to a fraction of a revolution, and one sensor cannot tell true motion at that frequency from a "
                   "disturbance")
        if why is None:
            keep.append(f)
        else:
            moved.append({**f, "why": why})
    if not moved:
        return findings, [], ""
    reasons = list(dict.fromkeys(f["why"] for f in moved))
    said = ("What one sensor cannot tell from true wheel motion (a second sensor on this wheel would): " +
            describe(moved) + " - " + "; ".join(reasons) + ". No sensor effect is read from it.")
    return keep, moved, said


def unexplained(an, findings: list, ambiguity: dict | None = None, alone_said: str = "", timing: bool = False,
                common: dict | None = None, vetoed: list | None = None) -> str:
    """A sensor section's "what remains" sentence: the findings (or nothing left), what one sensor alone
    cannot tell from motion (``alone_said``), what the log cannot separate (``ambiguity``); the findings called
    wheel motion where the wheel's other sensor shares them (``common``); timing noise on the angle named
    alone (``timing``); prefixed by the effects vetoed as true wheel motion (``vetoed``). ``ambiguity`` carries
    its ``ambiguity_text`` as ``text``."""
    if common is not None and common["common"] and findings:
        other = "tone wheel" if an.kind == "sincos" else "Sin-Cos sensor"
        text = ("Structure remains, but it is wheel motion: " + describe_common(common, other) + " Found: " +
                describe(findings) + ".")
    elif timing:
        text = REMAINS + describe(findings) + "."
    else:
        if findings:
            text = REMAINS + describe(findings) + ". It was not forced into an effect; see the spectra."
        elif alone_said:
            text = NOTHING_LEFT + " that one sensor can tell from wheel motion:"
        else:
            text = (NOTHING_LEFT + ": no spectral line in the angle domain (orders up to "
                    f"{8 if an.kind == 'sincos' else min(an.ppr // 2, 24)}) or the time domain above the noise "
                    "floor, and no significant dependence of the residual on speed, acceleration or time.")
        for extra in (alone_said, (ambiguity or {}).get("text", "")):
            if extra:
                text += " " + extra
    if vetoed:
        text = ("Angle-locked structure the tone-wheel model attributes to "
                f"{', '.join(v['name'] for v in vetoed)} was NOT corrected: the Sin-Cos sensor of the same "
                "wheel sees the same motion (correcting it made the two sensors disagree more: "
                f"{vetoed[0]['disagreement_without']:.3g} -> {vetoed[0]['disagreement_with']:.3g} rad/s), so it is "
                "true wheel motion, not a sensor error. " + text)
    return text


def vehicle_unexplained(findings: list) -> str:
    """A wheel's vehicle section: what remains of its speed against the vehicle model."""
    if findings:
        return REMAINS + describe(findings) + "."
    return (NOTHING_LEFT + ": no significant dependence of the residual mean on speed, acceleration, yaw rate "
            "or time, and no spectral line.")
