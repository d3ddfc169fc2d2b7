"""``analyze``: one recorded log -> per wheel and sensor, what the nominal model leaves and why.

Steps per sensor (Sin-Cos, tone wheel) and for the wheels against the vehicle:
fit the nominal model, select effects greedily on held-out gain (``selection.py``),
refit the selected set on the whole log for the calibration, measure the error
before/after on held-out time, look for structure left (``structure.py``), then
write report.md, report.json, PNG plots and calibration.toml (``report.py``).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from ..codec import SINCOS_RATE, WHEELS, load_dbc
from ..config import WheelSpec, parse_wheel_spec
from .common import block_edges, choose_blocks, followed_motion, rms
from .effects import ToneWheelEffect, effects_for
from .io import gateway_inputs, read_frames
from .mapping import load_foreign_dbc, load_map, mapped_signals, vehicle_from_map
from .model import MOTION_RATIO, EncoderAnalysis, SinCosAnalysis, metric_pieces
from .selection import select
from .pair import relative_delay
from .drift import fit_drift, remove_from_structure as remove_drift
from .report import headline_metric
from .revolution import fit_revolution, remove_from_structure
from .structure import common_residual, describe, describe_common, sensor_structure, vehicle_structure
from .selection import MIN_GAIN
from .vehicle import VehicleAnalysis, VehicleData, reference_from_wheels


def _specs(wheel_specs, present):
    specs = {}
    for text in wheel_specs:
        s = parse_wheel_spec(text)
        specs[s.position] = s
    if not specs:
        specs = {w: WheelSpec(w) for w in present}
    return specs


def _entry(an, sel, log=None):
    final, ft, fa = sel.active, sel.fit_train, sel.fit_all
    before = an.metrics([], None, final, ft)
    after = an.metrics(final, ft, final, ft)
    effects = []
    for e in final:
        p, s = fa.of(e, an)
        gain, z = sel.gains[e.name]
        item = {"name": e.name, "params": p, "uncertainty": s, "heldout_gain": gain, "heldout_z": z,
                "tied_to": e.tied_to, "signature": e.signature, "corrects": e.corrects,
                "action": e.action, "summary": e.summary(p, s)}
        if isinstance(e, ToneWheelEffect):
            B = e.basis(np.arange(an.ppr), an.ppr)
            names = list(e.param_names(an))
            idx = [fa.names.index(n) for n in names]
            C = fa.cov[np.ix_(idx, idx)]
            item["pattern"] = list(B @ np.array([fa.params[n] for n in names]))
            item["pattern_sigma"] = list(np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", B, C, B), 0)))
        effects.append(item)
    inp = an.structure_inputs(final, ft)
    revolution = drift = None
    if an.kind == "sincos":
        # offsets drifting in time, then an amplitude varying once per mechanical revolution: both fitted on the
        # radius after the constant channel effects, judged held-out like them
        drift = fit_drift(an, sel, log)
        if drift is not None and drift["eligible"]:
            effects.append({k: v for k, v in drift.items() if k not in ("eligible", "wald", "wald_limit",
                                                                         "implausible", "line_train")})
            inp = remove_drift(an, sel, inp, drift)
            # the gateway's estimator with the constant correction only vs with the drift undone (held-out)
            before["speed_rms_drift_undone"], after["speed_rms_drift_undone"] = drift["speed_rms_heldout"]
        revolution = fit_revolution(an, sel, log)
        if revolution is not None and revolution["eligible"]:
            effects.append({k: v for k, v in revolution.items() if k not in ("coef_train", "eligible", "wald",
                                                                               "wald_limit", "implausible")})
            inp = remove_from_structure(an, sel, inp, revolution)
    findings, spectra, stats = sensor_structure(inp, an.kind, getattr(an, "periods", 1), getattr(an, "ppr", 48))
    ambiguity = followed_motion(an.__dict__.get("_knots"), getattr(an, "periods", 1))
    if ambiguity is not None:
        ambiguity["text"] = (
            f"What this log cannot separate: on {ambiguity['seconds']:.1f} s of it (at "
            f"{ambiguity['speed_min']:.3g}-{ambiguity['speed_max']:.3g} rad/s) the wheel's motion changed "
            "faster than a reference with knots one revolution apart follows, so the reference follows it "
            f"(knots {ambiguity['knot_interval_s'] * 1e3:.0f} ms apart). There an error locked to the angle up to "
            f"about order {ambiguity['max_order']:.0f} {'of the electrical angle' if an.kind == 'sincos' else 'per revolution'} at "
            f"{ambiguity['speed_min']:.3g} rad/s (fewer at higher speeds) "
            "looks exactly like true motion: those stretches add nothing to the fit of such an error (the rest of "
            "the log decides), and no line, outlier or dependence is read from what the reference took as motion.")
    unexplained = _unexplained_text(an, findings, ambiguity)
    trials = [{"round": t.round, "effect": t.effect.name, "heldout_gain": t.gain, "z": t.z, "wald": t.wald,
               "wald_limit": t.wald_limit, "eligible": t.eligible} for t in sel.trials]
    for extra in (revolution, drift) if an.kind == "sincos" else ():
        if extra is None:
            continue
        trials.append({"round": max([t["round"] for t in trials], default=0) + 1, "effect": extra["name"],
                       "heldout_gain": extra["heldout_gain"], "z": extra["heldout_z"],
                       "wald": extra["wald"], "wald_limit": extra["wald_limit"], "eligible": extra["eligible"]})
    mode = {}
    if an.kind == "encoder" and an.partner_angle is not None:
        mode = {"fit_mode": "against_sincos",
                "fit_note": ("Motion-limited log (the Sin-Cos angle residual shows wheel motion the one-revolution "
                             "reference cannot follow): the edges were measured against the calibrated Sin-Cos "
                             "motion of this wheel plus a smooth difference (knots three revolutions apart: the "
                             "two sensors' angle offset and latency), so speed_rms and angle_rms are against "
                             "that reference. Motion both sensors see - ABS cycling, a once-per-revolution "
                             "speed ripple of the tyre - is the wheel's and cancels; only the teeth remain.")}
    if an.kind == "sincos":
        limited = an.motion_limited
        mode = {"fit_mode": "radius" if limited else "channels", "motion_ratio": float(an.motion_ratio)}
        if limited:
            mode["fit_note"] = (
                f"Motion-limited log: the angle residual is {an.motion_ratio:.1f} x the radius residual (at most "
                "about 1 when only the sensor is imperfect), i.e. the wheel's motion changes faster than the "
                "one-period reference follows (ABS cycling). Sin-Cos effects were therefore fitted on the radius "
                "of the corrected samples alone, which needs no motion reference, " +
                ("and each was confirmed by the angle error it predicts, measured against the tone wheel of this "
                 "wheel (which tells a 3rd harmonic from unequal gains). Judge the effects by radius_rms and "
                 "speed_rms_vs_tonewheel (the gateway's estimator against the tone wheel's edges): speed_rms "
                 "against the one-period reference is dominated by the motion it misses."
                 if an._partner_edges() is not None else
                 "and refused when the angle clearly contradicts them; the 3rd and 2nd harmonics, whose radius "
                 "signature is that of gains/quadrature and of an offset, were not tried (a tone wheel on the "
                 "wheel would tell them apart). Judge the effects by radius_rms: speed_rms here is dominated by "
                 "the motion the reference misses."))
    return {"effects": effects, "error_before": before, "error_after": after, "unexplained": unexplained,
            **mode, "findings": _jsonable(findings), "trials": trials, "ambiguity": ambiguity, "residual_lag1": stats,
            "samples": int(sum(len(p.sel) for p in an.pieces("all")))}, spectra, inp


def _unexplained_text(an, findings, ambiguity, ambiguous_said=""):
    """A sensor section's "what remains" sentence, written once: the findings (or nothing left), what one
    sensor alone cannot tell from motion (``ambiguous_said``), and what the log cannot separate."""
    if findings:
        text = ("Structure remains that no catalogued effect explains: " + describe(findings) +
                ". It was not forced into an effect; see the spectra.")
    elif ambiguous_said:
        text = "Nothing left to explain that one sensor can tell from wheel motion:"
    else:
        text = ("Nothing left to explain: no spectral line in the angle domain (orders up to "
                f"{8 if an.kind == 'sincos' else min(an.ppr // 2, 24)}) or the time domain above the noise "
                "floor, and no significant dependence of the residual on speed, acceleration or time.")
    for extra in (ambiguous_said, (ambiguity or {}).get("text", "")):
        if extra:
            text += " " + extra
    return text


def _tangential_excess(an, entry, inp):
    """Angle noise beyond what the radius shows (noise is isotropic), as an equivalent sampling jitter; None
    when the held-out angle residual shows none (the log was judged motion-limited on its training blocks:
    a kink of the motion there is no noise of the held-out angle)."""
    R = float(entry["error_after"].get("radius_rms", math.nan))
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


#: share of the Sin-Cos angle residual's power the tone wheel must be compared on before "not shared by the
#: tone wheel" may call it angle noise (sparse edges at low speed are not compared)
COMMON_COVERAGE = 0.8
#: a tone-wheel residual beyond this share of a tooth pitch (RMS) is no tooth error (those are 1-3 % of a
#: pitch): it is wheel motion the one-revolution reference does not follow (ABS cycling)
MOTION_PITCH_SHARE = 0.05
#: speed spread (interquartile / median) under which a log is at constant speed: a line at a fixed
#: frequency in time and one at a fixed order of the angle are then the same line
CONSTANT_SPREAD = 0.1


def _follows_itself(enc) -> bool:
    """Whether the tone wheel's own reference (``reference_knots``) follows the wheel: its nominal residual on the
    training blocks is of a tooth error's size (within MOTION_PITCH_SHARE of a pitch). A Sin-Cos log judged
    motion-limited (ABS cycling, or one kink of the motion in a training block) makes the teeth be measured
    against the Sin-Cos motion only where the tone wheel cannot be measured against itself: that
    reference carries the Sin-Cos noise (a dependence on acceleration was reported from it on a random drive
    whose tone wheel was 0.05 % of a pitch from its own reference)."""
    r = enc.residual([], None, "signal", "train")
    follows = len(r) > 0 and rms(r) <= MOTION_PITCH_SHARE * 2 * np.pi / enc.ppr
    if not follows:
        enc.__dict__.pop("_knots", None)     # the knots of a reference it will not use: not reported
    return follows


def _alone_cannot_tell(an, entry, inp):
    """A sensor with no partner on its wheel: the findings one sensor cannot tell from true wheel motion
    move from ``findings`` to ``ambiguous`` (with the reason), and the text says so instead of blaming the
    sensor. They are, in the angle residual (the Sin-Cos radius, which motion never distorts, keeps all):
    every finding of a motion-limited log (the residual is the motion the reference misses: a Sin-Cos log
    in radius mode, a tone wheel off by more than MOTION_PITCH_SHARE of a pitch); a line at a fixed
    frequency in time (motion - a torsional oscillation - or a disturbance, not an error locked to the
    angle); and at constant speed a line at a fractional order, which is that same time line."""
    findings = entry.get("findings") or []
    if not findings:
        return
    res = np.asarray(inp.get("res_angle", []), float)
    if an.kind == "sincos":
        limited = entry.get("fit_mode") == "radius"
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
        return
    entry["findings"], entry["ambiguous"] = keep, _jsonable(moved)
    reasons = list(dict.fromkeys(f["why"] for f in moved))
    said = ("What one sensor cannot tell from true wheel motion (a second sensor on this wheel would): " +
            describe(moved) + " - " + "; ".join(reasons) + ". No sensor effect is read from it.")
    entry["unexplained"] = _unexplained_text(an, keep, entry.get("ambiguity"), said)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _sensor_speed(an, sel, calibrated: bool, part="test"):
    """Speed of a sensor on the bus clock from the gateway's estimator: (t_bus, |speed|) for nominal or
    calibrated processing, over the held-out pieces (cached with the metrics)."""
    final, ft = sel.active, sel.fit_train
    eff = final if calibrated else []
    fit = ft if calibrated else None
    ppm = fit.params.get("clock_ppm", 0.0) if (fit is not None and "clock_ppm" in fit.params) else 0.0
    if isinstance(an, SinCosAnalysis):
        corr = an.correction([e for e in eff if e.sensor == "sincos"], fit, ppm)
        ts, vs = [], []
        for p in metric_pieces(an.pieces(part), SINCOS_RATE):   # the gateway's estimator (cached with the metrics)
            t_p = an.t_ecu[p.sel]
            s, c = corr.apply_arrays(an.s[p.sel], an.c[p.sel], an.stream.segment[p.sel])
            b = an.speed_batch(p, corr, t_p, s, c)
            ok = np.isfinite(b["speed"])
            ts.append(b["t"][ok])
            vs.append(np.abs(b["speed"][ok]) * (1 + ppm * 1e-6))
        t = np.concatenate(ts) if ts else np.zeros(0)
        v = np.concatenate(vs) if vs else np.zeros(0)
    else:
        corr = an.correction(eff, fit, ppm)
        b = an.corrected_batch(corr)
        ok = np.isfinite(b["speed"]) & ~b["stale"]
        if part != "all":
            edges = an.edges
            blk = np.clip(np.searchsorted(edges, an.stream.t, side="right") - 1, 0, len(edges) - 2)
            ok &= (blk % 2 == 1) if part == "test" else (blk % 2 == 0)
        t = b["t"][ok] * (1 + ppm * 1e-6)
        v = b["speed"][ok]
    return an.bus_time(t), v


def _between_sensors(sc, sc_sel, enc, enc_sel, edges):
    out = {}
    for label, cal in (("error_before", False), ("error_after", True)):
        ts, vs = _sensor_speed(sc, sc_sel, cal)
        te, ve = _sensor_speed(enc, enc_sel, cal)
        if len(ts) < 10 or len(te) < 10:
            return None
        o = np.argsort(ts)
        vi = np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan)
        blk = np.clip(np.searchsorted(edges, te, side="right") - 1, 0, len(edges) - 2)
        held = blk % 2 == 1
        out[label] = {"speed_rms": rms((ve - vi)[held]), "speed_mean": float(np.nanmean((ve - vi)[held]))}
    # a speed ratio far from 1 is a configuration error (periods or ppr), not a sensor effect
    ts, vs = _sensor_speed(sc, sc_sel, True, "all")
    te, ve = _sensor_speed(enc, enc_sel, True, "all")
    if len(ts) > 10 and len(te) > 10:
        o = np.argsort(ts)
        vi = np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan)
        moving = np.isfinite(vi) & (ve > 2.0)
        if moving.sum() > 20:
            # ratio of the mean speeds = of the angles travelled (a median would miss a missing tooth, which
            # shortens one interval in a revolution); both sensors see one wheel: 1 within the clocks' ppm
            r = float(np.mean(vi[moving]) / np.mean(ve[moving]))
            out["speed_ratio"] = r
            if abs(r - 1.0) > CONFIG_RATIO:
                out["configuration"] = (
                    f"the Sin-Cos speed is {r:.3f} x the tone wheel's: a configuration error, not a sensor "
                    f"effect - periods = {sc.periods} and ppr = {enc.ppr} cannot both be right (periods = "
                    f"{sc.periods * r:.2f} or ppr = {enc.ppr / r:.1f} would agree; a missing or broken tooth "
                    f"counts one edge fewer per revolution; set them with --wheel)")
    parts = _pair_parts(sc, sc_sel, enc, enc_sel)
    if parts is None:
        return out
    delay = relative_delay(parts["train"], parts["test"])
    if delay is not None:
        out["relative_delay"] = delay
        out["effects"] = [delay] if delay["eligible"] else []
    return out


CONFIG_RATIO = 0.015   # Sin-Cos / tone-wheel speed beyond 1 +- this: periods or ppr wrong (a tooth is 1/ppr)


class _Sel:
    def __init__(self, active, fit_train):
        self.active, self.fit_train = active, fit_train


def _pair_parts(sc, sc_sel, enc, enc_sel, enc_calibrated=True):
    parts = {}
    for part in ("train", "test"):
        ts, vs = _sensor_speed(sc, sc_sel, True, part)
        te, ve = _sensor_speed(enc, enc_sel, enc_calibrated, part)
        if len(ts) < 10 or len(te) < 10:
            return None
        o, oe = np.argsort(ts), np.argsort(te)
        parts[part] = (te[oe], ve[oe], ts[o], vs[o])
    return parts


def _refine_lag_on_angles(enc, lag0, half_width=5e-4, step=5e-5) -> float:
    """The shift of the Sin-Cos motion that best explains the tone wheel's edges (nominal model, training
    blocks): the raw angles' latency, without the two estimators' own timing that the speed-based lag
    carries (0.04-0.25 ms on clean data; at ABS speed changes 0.07 ms is 1 mrad of edge angle)."""
    pa = enc.partner_angle
    grid = lag0 + np.arange(-half_width, half_width + step / 2, step)
    cost = []
    for L in grid:
        pa.shift = float(L)
        enc.__dict__.pop("_partner_ref", None)
        cost.append(enc.fit_signal([], "train").nuisance["rms"])
    cost = np.array(cost)
    i = int(np.argmin(cost))
    best = float(grid[i])
    if 0 < i < len(grid) - 1 and cost[i - 1] - 2 * cost[i] + cost[i + 1] > 0:
        a, b, c = cost[i - 1], cost[i], cost[i + 1]
        best += 0.5 * step * (a - c) / (a - 2 * b + c)
    pa.shift = best
    enc.__dict__.pop("_partner_ref", None)
    return best


def _nominal_lag(sc, sc_sel, enc) -> float:
    """The sensors' relative delay from the calibrated Sin-Cos and the nominal tone-wheel speeds (before the
    tone wheel is analysed against the Sin-Cos motion, which must not carry the latency); 0 unless found."""
    parts = _pair_parts(sc, sc_sel, enc, _Sel([], None), enc_calibrated=False)
    d = relative_delay(parts["train"], parts["test"]) if parts else None
    return float(d["params"]["sincos_lag_s"]) if d is not None and d["eligible"] else 0.0


def _disagreement(sc, sc_sel, enc, enc_sel):
    ts, vs = _sensor_speed(sc, sc_sel, True)
    te, ve = _sensor_speed(enc, enc_sel, True)
    if len(ts) < 10 or len(te) < 10:
        return math.nan
    o = np.argsort(ts)
    return rms(ve - np.interp(te, ts[o], vs[o], left=np.nan, right=np.nan))


def _veto_true_motion(sc, sc_sel, enc, enc_sel, edges, say):
    """Never correct true wheel motion: an angle-locked tone-wheel effect must make the wheel's two sensors
    agree better (held-out). If the calibrated Sin-Cos sensor sees the same once-per-revolution motion,
    removing it from the tone wheel makes them disagree more: then it is the wheel, and the effect is dropped."""
    locked = [e for e in enc_sel.active if isinstance(e, ToneWheelEffect)]
    if not locked:
        return []
    rest = [e for e in enc_sel.active if not isinstance(e, ToneWheelEffect)]
    d_with = _disagreement(sc, sc_sel, enc, enc_sel)
    d_without = _disagreement(sc, sc_sel, enc, _Sel(rest, enc_sel.fit_train))
    if not (math.isfinite(d_with) and math.isfinite(d_without)) or d_with <= 1.1 * d_without:
        return []
    say(f"  veto: {[e.name for e in locked]} would make the two sensors disagree more "
        f"({d_without:.4g} -> {d_with:.4g} rad/s): true wheel motion, not corrected")
    enc_sel.active = rest
    for e in locked:
        enc_sel.gains.pop(e.name, None)
    enc_sel.fit_train = enc.fit(rest, "train")
    enc_sel.fit_all = enc.fit(rest, "all")
    return [{"name": e.name, "reason": "the Sin-Cos sensor of the same wheel sees the same motion",
             "disagreement_with": d_with, "disagreement_without": d_without} for e in locked]


def _vehicle_from_gateway(inp, specs, analyses, selections):
    """Each wheel's calibrated speed (m/s) on the VEHICLE_REF grid, or a 100 Hz grid without a reference."""
    if inp.ref_t is not None and len(inp.ref_t) > 50:
        grid, ref = inp.ref_t, inp.ref_speed
    else:
        grid, ref = np.arange(inp.t0, inp.t0 + inp.duration, 0.01), None
    speeds, radius = {}, {}
    for w, spec in specs.items():
        an = analyses.get((w, "sincos")) or analyses.get((w, "encoder"))
        if an is None:
            continue
        # the wheel's true speed as best known: the zero-phase motion reference of its calibrated sensor
        t, v = an.reference_speed(selections[(w, an.kind)].active, selections[(w, an.kind)].fit_train)
        if len(t) < 10:
            continue
        speeds[w] = np.interp(grid, t, v, left=np.nan, right=np.nan) * spec.radius
        # no value across gaps between pieces
        gap = np.diff(t) > 0.05
        if gap.any():
            idx = np.clip(np.searchsorted(t, grid) - 1, 0, len(t) - 2)
            speeds[w][gap[idx]] = np.nan
        radius[w] = spec.radius
    if not speeds or (ref is None and len(speeds) < 2):
        return None
    return VehicleData(grid, speeds, radius, ref, None, None, source="gateway",
                       ref_name="VEHICLE_REF" if ref is not None else "mean of the wheels")


def _vehicle_entry(va, sel):
    final, ft, fa = sel.active, sel.fit_train, sel.fit_all
    before = va.metrics_by_wheel([], None)
    after = va.metrics_by_wheel(final, ft)
    findings, spectra = vehicle_structure(va.series(final, ft), va.wheels)
    shared = []
    sel.implausible_final = {}
    for e in final:
        p, s = fa.of(e, va)
        gain, z = sel.gains[e.name]
        item = {"name": e.name, "params": p, "uncertainty": s, "heldout_gain": gain, "heldout_z": z,
                "tied_to": e.tied_to, "signature": e.signature, "corrects": e.corrects,
                "action": e.action, "summary": e.summary(p, s)}
        if e.name in sel.joint:
            item["joint_with"] = sel.joint[e.name]
        bad = e.implausible(p, va)
        if bad:      # plausible on the training blocks, not on the whole log: reported, never calibrated
            item["implausible"] = bad
            sel.implausible_final[e.name] = bad
        shared.append(item)
    # effects that would have paid but whose parameters are physically impossible: which input looks wrong
    # (``Effect.implausible_after`` blames an input only from a fit that passed its own test, and says
    # "not identifiable" otherwise)
    rejected, unidentified = {}, {}
    for t in sel.trials:
        said = [x for x in t.implausible if "not identifiable in this log" in x]
        if said:        # what this log cannot tell, whatever the trial gained: said once per effect
            unidentified.setdefault(t.effect.name, said[0])
        elif t.implausible and t.gain >= MIN_GAIN and t.effect.name not in rejected:
            rejected[t.effect.name] = {"name": t.effect.name, "heldout_gain": t.gain, "z": t.z,
                                       "params": t.params, "problems": t.implausible}
    per_wheel = {}
    for w in va.wheels:
        mine = []
        for item in shared:
            keep = {k: v for k, v in item["params"].items() if not k.startswith("scale_") or k == f"scale_{w}"}
            axle = "front" if w[0] == "F" else "rear"
            keep = {k: v for k, v in keep.items() if not (k.endswith("_front") or k.endswith("_rear"))
                    or k.endswith(axle)}
            mine.append({**item, "params": keep,
                         "uncertainty": {k: item["uncertainty"][k] for k in keep}})
        fw = [f for f in findings if f.get("channel", "").startswith(w)]
        text = ("Structure remains that no catalogued effect explains: " + describe(fw) + "."
                if fw else "Nothing left to explain: no significant dependence of the residual mean on speed, "
                "acceleration, yaw rate or time, and no spectral line.")
        per_wheel[w] = {"effects": mine, "error_before": before[w], "error_after": after[w], "unexplained": text,
                        "findings": _jsonable(fw)}
    trials = [{"round": t.round, "effect": t.effect.name, "heldout_gain": t.gain, "z": t.z, "wald": t.wald,
               "wald_limit": t.wald_limit, "eligible": t.eligible, "implausible": t.implausible}
              for t in sel.trials]
    return per_wheel, {"effects": shared, "trials": trials, "reference": va.ref_name,
                       "rows": int(len(va.y)), "wheels": va.wheels,
                       "implausible": _jsonable(list(rejected.values())),
                       "not_identifiable": [unidentified[k] for k in sorted(unidentified)]}, spectra


def analyze(input_log, report_dir, dbc=None, wheel_specs=(), map_file=None, blocks=None, plots=True,
            log=None, detail=None) -> dict:
    """Analyse ``input_log``; write the report into ``report_dir``; return the report dict. ``log`` gets the
    progress lines, ``detail`` every candidate of every selection round (``analyze -v``)."""
    t_start = time.monotonic()
    say = log or (lambda *_: None)
    frames = read_frames(input_log)
    say(f"read {sum(len(f) for f in frames.values())} frames, {len(frames)} ids "
        f"({time.monotonic() - t_start:.1f} s)")
    result = {"input": str(input_log), "wheels": {}, "between_sensors": {}, "vehicle": None}
    sensor_ctx = {}
    analyses, selections = {}, {}
    vd = None
    if map_file:
        m = load_map(map_file)
        dbc_path = dbc or m.get("dbc")
        if not dbc_path:
            raise ValueError("--map needs a DBC: give --dbc or dbc = ... in the map")
        db, dbc_warnings = load_foreign_dbc(dbc_path, mapped_signals(m))
        for w_ in dbc_warnings:
            say(f"warning: {w_}")
        vd = vehicle_from_map(frames, db, m, notes=dbc_warnings)
        result["buses"] = vd.buses
        result["notes"] = list(vd.notes)
        result["dbc_dropped"] = len(dbc_warnings)
        roles = {f"{w} {'speed' if 'speed' in t else 'pulses'}": t.get("speed") or t.get("pulses")
                 for w, t in m["wheels"].items()}
        roles.update(m.get("vehicle", {}))
        result["roles"] = {k: {kk: v for kk, v in r.items() if kk != "signal" and kk != "message"} |
                           {"signal": f"{r['message']}.{r['signal']}"} for k, r in roles.items()}
        t0, dur = float(vd.t[0]), float(vd.t[-1] - vd.t[0])
        n_blocks = choose_blocks(dur, blocks)
        edges = block_edges(t0, t0 + dur, n_blocks)
        specs = {}
    else:
        db = load_dbc(dbc)
        inp = gateway_inputs(frames, db)
        present = sorted(set(inp.sincos) | set(inp.encoder), key=WHEELS.index)
        if not present:
            raise ValueError(f"{input_log}: no SINCOS_<W> or ENC_<W> frames of the gateway DBC; for another "
                             f"vehicle's log give --map FILE (and --dbc)")
        specs = _specs(wheel_specs, present)
        n_blocks = choose_blocks(inp.duration, blocks)
        edges = block_edges(inp.t0, inp.t0 + inp.duration, n_blocks)
        for w, spec in specs.items():
            built = {}
            for kind, streams, cls in (("sincos", inp.sincos, SinCosAnalysis),
                                       ("encoder", inp.encoder, EncoderAnalysis)):
                if w not in streams or not (spec.has_sincos if kind == "sincos" else spec.has_encoder):
                    continue
                an = cls(streams[w], spec, edges)
                if not an.pieces("train") or not an.pieces("test"):
                    say(f"{w} {kind}: too little data for a train/held-out split; skipped")
                    continue
                built[kind] = an
            if "sincos" in built and "encoder" in built:
                built["sincos"].partner = built["encoder"]   # a motion reference free of Sin-Cos errors
                if built["sincos"].motion_limited:
                    # an ECU latency would leave speed x latency in the comparison of the two angles
                    none = _Sel([], None)
                    parts = _pair_parts(built["sincos"], none, built["encoder"], none, enc_calibrated=False)
                    d = relative_delay(parts["train"], parts["test"]) if parts else None
                    if d is not None and d["eligible"]:
                        built["sincos"].partner_shift = float(d["params"]["sincos_lag_s"])
            for kind, an in built.items():
                if kind == "encoder" and "sincos" in built and built["sincos"].motion_limited \
                        and not _follows_itself(an):
                    an.follow_motion = False
                    # ABS cycling swamps the one-revolution reference: measure the teeth against the
                    # calibrated Sin-Cos motion instead
                    sc_sel = selections[(w, "sincos")]
                    lag = _nominal_lag(built["sincos"], sc_sel, an)
                    an.partner_angle = built["sincos"].angle_on_bus(sc_sel.active, sc_sel.fit_train, lag)
                    if an.partner_angle is not None and lag:    # a latency was found: refine it on the angles
                        lag = _refine_lag_on_angles(an, lag)
                    if an.partner_angle is not None:
                        say(f"{w} encoder: motion-limited log, teeth measured against the Sin-Cos motion"
                            f" (shifted by the sensors' relative delay {lag * 1e3:+.2f} ms)")
                say(f"{w} {kind}: selecting effects")
                analyses[(w, kind)], selections[(w, kind)] = an, select(an, effects_for(kind), log=detail)
            vetoed = []
            if (w, "sincos") in analyses and (w, "encoder") in analyses:
                vetoed = _veto_true_motion(analyses[(w, "sincos")], selections[(w, "sincos")],
                                           analyses[(w, "encoder")], selections[(w, "encoder")], edges, say)
            entries = {}
            for kind in ("sincos", "encoder"):
                if (w, kind) in analyses:
                    entries[kind] = _entry(analyses[(w, kind)], selections[(w, kind)], detail)
            common = None
            if len(entries) == 2:
                enc_an, enc_sel = analyses[(w, "encoder")], selections[(w, "encoder")]
                enc_own = (enc_an.structure_inputs(enc_sel.active, enc_sel.fit_train, standalone=True)
                           if enc_an.partner_angle is not None else entries["encoder"][2])
                common = common_residual(entries["sincos"][2], enc_own, spec.periods)
            for kind in ("sincos", "encoder"):
                if (w, kind) not in analyses:
                    continue
                an, sel = analyses[(w, kind)], selections[(w, kind)]
                entry, spectra, _ = entries[kind]
                if len(entries) == 1:
                    _alone_cannot_tell(an, entry, entries[kind][2])
                jit = None
                if kind == "sincos" and common is not None and entry.get("fit_mode") == "radius" \
                        and abs(common["correlation"]) < 0.3 and common.get("coverage", 1.0) >= COMMON_COVERAGE:
                    # tangential excess the tone wheel does not share: not wheel motion but angle noise
                    jit = _tangential_excess(an, entry, entries["sincos"][2])
                if jit is not None:
                    entry["timing_noise"] = jit
                    entry["fit_note"] = entry["fit_note"].replace(
                        "i.e. the wheel's motion changes faster than the one-period reference follows (ABS "
                        "cycling)", "not shared by the tone wheel (correlation "
                        f"{common['correlation']:+.2f}), so it is not the wheel's motion but noise on the "
                        f"angle: sample-timing jitter of about {jit['jitter_us']:.0f} us RMS at the log's "
                        f"{jit['omega_e']:.0f} rad/s electrical (or angle noise the model lacks)").replace(
                        "is dominated by the motion it misses", "is dominated by that noise")
                    entry["findings"].append({"kind": "timing_noise", "channel": "angle", **jit})
                    entry["unexplained"] = ("Structure remains that no catalogued effect explains: " +
                                            describe(entry["findings"]) + ".")
                if common is not None:
                    entry["common_with_other_sensor"] = common
                    if common["common"] and entry["findings"]:
                        other = "tone wheel" if kind == "sincos" else "Sin-Cos sensor"
                        entry["unexplained"] = ("Structure remains, but it is wheel motion: " +
                                                describe_common(common, other) + " Found: " +
                                                describe(entry["findings"]) + ".")
                if kind == "encoder" and vetoed:
                    entry["vetoed"] = vetoed
                    entry["unexplained"] = (
                        "Angle-locked structure the tone-wheel model attributes to "
                        f"{', '.join(v['name'] for v in vetoed)} was NOT corrected: the Sin-Cos sensor of the same "
                        "wheel sees the same motion (correcting it made the two sensors disagree more: "
                        f"{vetoed[0]['disagreement_without']:.3g} -> {vetoed[0]['disagreement_with']:.3g} rad/s), so it is "
                        "true wheel motion, not a sensor error. " + entry["unexplained"])
                result["wheels"].setdefault(w, {})[kind] = entry
                sensor_ctx[(w, kind)] = (an, sel, spectra)
                key, unit = headline_metric(entry)
                say(f"{w} {kind}: {[e['name'] for e in entry['effects']] or 'nothing added'}; {key} "
                    f"{entry['error_before'][key]:.4g} -> {entry['error_after'][key]:.4g} {unit}")
            if (w, "sincos") in analyses and (w, "encoder") in analyses:
                bs = _between_sensors(analyses[(w, "sincos")], selections[(w, "sincos")],
                                      analyses[(w, "encoder")], selections[(w, "encoder")], edges)
                if bs:
                    result["between_sensors"][w] = bs
                    if bs.get("configuration"):
                        say(f"{w}: CONFIGURATION: {bs['configuration']}")
        vd = _vehicle_from_gateway(inp, specs, analyses, selections)
    vctx = []
    if vd is not None:
        modes = [False] + ([True] if vd.ref is not None else [])
        ref_check = reference_from_wheels(vd) if vd.ref is not None else None
        if ref_check is not None:
            say(f"reference {vd.ref_name}: {ref_check['scale']:.4f} x the {ref_check['wheels']} mean "
                f"(lag {ref_check['lag_s'] * 1e3:+.0f} ms, residual {ref_check['relative_residual']:.2%}, shared "
                f"noise {ref_check['noise_correlation']:+.2f}): "
                + ("derived from the wheels" if ref_check["from_wheels"] else "an independent measurement"))
        for against_ref in modes:
            if not against_ref and len(vd.speed) < 2:
                continue
            from_wheels = bool(against_ref and ref_check is not None and ref_check["from_wheels"])
            va = VehicleAnalysis(vd, edges, against_reference=against_ref,
                                 ref_scale=ref_check["scale"] if from_wheels else 1.0)
            va.ref_check = ref_check if against_ref else None
            va.ref_from_wheels = from_wheels
            if not (va.pieces("train") and va.pieces("test") and len(va.y) > 100):
                say(f"{va.kind}: not enough moving time for a train/held-out split")
                continue
            say(f"{va.kind}: selecting effects (V = {va.ref_name})")
            vsel = select(va, effects_for("vehicle"), log=detail)
            per_wheel, shared, vspectra = _vehicle_entry(va, vsel)
            shared["band"] = _jsonable(va.band)
            shared["input_checks"] = _jsonable(va.input_checks)
            shared["gross_slip"] = _jsonable(va.gross_slip)
            if va.ref_check is not None:
                shared["reference_check"] = _jsonable(va.ref_check)
            for w, e in per_wheel.items():
                result["wheels"].setdefault(w, {})[va.kind] = e
            result.setdefault("vehicle", None)
            if result["vehicle"] is None:
                result["vehicle"] = {}
            result["vehicle"][va.kind] = shared
            vctx.append((va, vsel, vspectra))
    if not map_file:
        # the gateway's own WHEEL_DIAG (recorded outputs) against this analysis' fit of the same effects
        from .learned import compare, gateway_learned
        from .report import calibration_dict
        section = compare(gateway_learned(frames, db, inp.t0), calibration_dict(result, sensor_ctx, vctx)[0],
                          {w for (w, kind) in sensor_ctx if kind == "sincos"})
        result["learned_vs_offline"] = section
        say(f"online calibration: {section['summary']}")
        for w, e in section["wheels"].items():
            say(f"{w} learned by the gateway vs found offline: {e['verdict']}")
    result["method"] = {"blocks": int(n_blocks), "train": "even blocks", "heldout": "odd blocks",
                        "block_edges": [float(x) for x in edges]}
    result["elapsed_s"] = time.monotonic() - t_start
    from .report import write_report
    write_report(Path(report_dir), result, sensor_ctx, vctx, specs, plots=plots)
    result["elapsed_s"] = time.monotonic() - t_start
    return result
