"""``analyze``: one recorded log -> per wheel and sensor, what the nominal model leaves and why.

Steps per sensor (Sin-Cos, tone wheel) and for the wheels against the vehicle:
fit the nominal model, select effects greedily on held-out gain (``selection.py``),
refit the selected set on the whole log for the calibration, measure the error
before/after on held-out time, look for structure left (``structure.py``), then
write report.md, report.json, PNG plots and calibration.toml (``report.py``).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..codec import WHEELS, load_dbc
from ..config import WheelSpec, parse_wheel_spec
from . import findings
from .blas import single_blas_thread
from .common import block_edges, choose_blocks
from .drift import fit_drift, remove_from_structure as remove_drift
from .effects import NotIdentifiable, effects_for
from .io import gateway_inputs, read_frames
from .mapping import load_foreign_dbc, load_map, mapped_signals, vehicle_from_map
from .pair import between_sensors, tonewheel_for, veto_true_motion
from .report import headline_metric
from .revolution import fit_revolution, remove_from_structure
from .selection import MIN_GAIN, select
from .sincos import SinCosAnalysis
from .structure import common_residual, sensor_structure, vehicle_structure
from .tonewheel import EncoderAnalysis
from .vehicle import GATEWAY_MIN_SPEED, VehicleAnalysis, VehicleData, reference_from_wheels

def _specs(wheel_specs, present):
    specs = {}
    for text in wheel_specs:
        s = parse_wheel_spec(text)
        specs[s.position] = s
    if not specs:
        specs = {w: WheelSpec(w) for w in present}
    return specs


def _measure(an, sel, log=None):
    """A sensor's section without its sentences: the effects, the error before and after on held-out time,
    drift and once-per-revolution amplitude (Sin-Cos), what structure remains and what the log cannot
    separate; also the spectra and the residual series (``structure_inputs``) the sentences depend on."""
    final, ft = sel.active, sel.fit_train
    before = an.metrics([], None, final, ft)
    after = an.metrics(final, ft, final, ft)
    effects = [findings.effect_item(e, an, sel) for e in final]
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
    found, spectra, stats = sensor_structure(inp, an.kind, getattr(an, "periods", 1), getattr(an, "ppr", 48))
    ambiguity = an.followed_motion()
    if ambiguity is not None:
        ambiguity["text"] = findings.ambiguity_text(ambiguity, an.kind)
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
        mode = {"fit_mode": "against_sincos"}
    if an.kind == "sincos":
        mode = {"fit_mode": "radius" if an.motion_limited else "channels", "motion_ratio": float(an.motion_ratio)}
    return {"effects": effects, "error_before": before, "error_after": after, **mode, "findings": _jsonable(found),
            "trials": trials, "ambiguity": ambiguity, "residual_lag1": stats,
            "samples": int(sum(len(p.sel) for p in an.pieces("all")))}, spectra, inp


def _write_sentences(an, entry, inp, alone: bool, common, vetoed):
    """The section's notes and "what remains", each written once (``findings``), from its measurements, the
    other sensor of the wheel (``common``: their shared residual) or its absence (``alone``), and the
    effects vetoed as true wheel motion."""
    alone_said = ""
    if alone:
        keep, moved, alone_said = findings.alone_cannot_tell(an, entry["findings"], inp,
                                                             entry.get("fit_mode") == "radius")
        if moved:
            entry["findings"], entry["ambiguous"] = keep, _jsonable(moved)
    jitter = None
    if an.kind == "sincos" and findings.shows_timing_noise(entry, common):
        # tangential excess the tone wheel does not share: not wheel motion but angle noise
        jitter = findings.timing_noise(an, entry["error_after"], inp)
    if jitter is not None:
        entry["timing_noise"] = jitter
        entry["findings"].append({"kind": "timing_noise", "channel": "angle", **jitter})
    if entry.get("fit_mode") == "against_sincos":
        entry["fit_note"] = findings.TONEWHEEL_AGAINST_SINCOS
    elif entry.get("fit_mode") == "radius":
        entry["fit_note"] = findings.sincos_fit_note(an, jitter, common["correlation"] if jitter else None)
    entry["unexplained"] = findings.unexplained(an, entry["findings"], entry.get("ambiguity"), alone_said,
                                                timing=jitter is not None, common=common, vetoed=vetoed)
    if common is not None:
        entry["common_with_other_sensor"] = common
    if vetoed:
        entry["vetoed"] = vetoed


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
                       ref_name="VEHICLE_REF" if ref is not None else "mean of the wheels",
                       min_speed=GATEWAY_MIN_SPEED)


def _vehicle_entry(va, sel):
    final = sel.active
    before = va.metrics_by_wheel([], None)
    after = va.metrics_by_wheel(final, sel.fit_train)
    found, spectra = vehicle_structure(va.series(final, sel.fit_train), va.wheels)
    shared = []
    sel.implausible_final = {}
    for e in final:
        item = findings.effect_item(e, va, sel)
        bad = e.implausible(item["params"], va)
        if bad:      # plausible on the training blocks, not on the whole log: reported, never calibrated
            item["implausible"] = bad
            sel.implausible_final[e.name] = bad
        shared.append(item)
    # effects that would have paid but whose parameters are physically impossible: which input looks wrong
    # (``Effect.implausible_after`` blames an input only from a fit that passed its own test, and says
    # what it cannot identify otherwise)
    rejected, unidentified = {}, {}
    for t in sel.trials:
        said = [x for x in t.implausible if isinstance(x, NotIdentifiable)]
        if said:        # what this log cannot tell, whatever the trial gained: said once per effect
            unidentified.setdefault(t.effect.name, str(said[0]))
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
        fw = [f for f in found if f.get("channel", "").startswith(w)]
        per_wheel[w] = {"effects": mine, "error_before": before[w], "error_after": after[w],
                        "unexplained": findings.vehicle_unexplained(fw), "findings": _jsonable(fw)}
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
    progress lines, ``detail`` every candidate of every selection round (``analyze -v``). BLAS runs on one
    thread meanwhile (``blas.single_blas_thread``: its threads cost more than they gain on these sizes)."""
    with single_blas_thread():
        return _analyze(input_log, report_dir, dbc, wheel_specs, map_file, blocks, plots, log, detail)


def _analyze(input_log, report_dir, dbc, wheel_specs, map_file, blocks, plots, log, detail) -> dict:
    t_start = time.monotonic()
    say = log or (lambda *_: None)
    frames = read_frames(input_log)
    if not any(len(f) for f in frames.values()):
        raise ValueError(f"{input_log}: empty log: no CAN frames in it, nothing to analyse")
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
            tw = None
            for kind, streams, cls in (("encoder", inp.encoder, EncoderAnalysis),
                                       ("sincos", inp.sincos, SinCosAnalysis)):
                if w not in streams or not (spec.has_sincos if kind == "sincos" else spec.has_encoder):
                    continue
                # the Sin-Cos analysis is given the tone wheel of its wheel: a motion reference free of its errors
                an = cls(streams[w], spec, edges) if kind == "encoder" else cls(streams[w], spec, edges, tw)
                if not an.pieces("train") or not an.pieces("test"):
                    say(f"{w} {kind}: too little data for a train/held-out split; skipped")
                    continue
                built[kind] = an
                tw = built.get("encoder")
            for kind in ("sincos", "encoder"):
                if kind not in built:
                    continue
                an = built[kind]
                if kind == "encoder" and "sincos" in built:
                    an = tonewheel_for(an, built["sincos"], selections[(w, "sincos")], say)
                say(f"{w} {kind}: selecting effects")
                analyses[(w, kind)], selections[(w, kind)] = an, select(an, effects_for(kind), log=detail)
            vetoed = []
            if (w, "sincos") in analyses and (w, "encoder") in analyses:
                vetoed = veto_true_motion(analyses[(w, "sincos")], selections[(w, "sincos")],
                                          analyses[(w, "encoder")], selections[(w, "encoder")], say)
            entries = {}
            for kind in ("sincos", "encoder"):
                if (w, kind) in analyses:
                    entries[kind] = _measure(analyses[(w, kind)], selections[(w, kind)], detail)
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
                entry, spectra, inputs = entries[kind]
                _write_sentences(an, entry, inputs, alone=len(entries) == 1, common=common,
                                 vetoed=vetoed if kind == "encoder" else None)
                result["wheels"].setdefault(w, {})[kind] = entry
                sensor_ctx[(w, kind)] = (an, sel, spectra)
                key, unit = headline_metric(entry)
                say(f"{w} {kind}: {[e['name'] for e in entry['effects']] or 'nothing added'}; {key} "
                    f"{entry['error_before'][key]:.4g} -> {entry['error_after'][key]:.4g} {unit}")
            if (w, "sincos") in analyses and (w, "encoder") in analyses:
                bs = between_sensors(analyses[(w, "sincos")], selections[(w, "sincos")],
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
