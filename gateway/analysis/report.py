"""Writing the analysis: report.md (for a test engineer), report.json, PNG plots, calibration.toml."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..calibration import dump_calibration
from .pair import describe_delay
from .structure import order_spectrum

SENSOR_TITLE = {"sincos": "Sin-Cos encoder", "encoder": "tone wheel (ABS encoder)",
                "wheel_speed": "wheel speeds between the wheels", "wheel_speed_vs_ref": "wheel speeds against the reference speed"}


def _structure_verdict(e) -> str:
    if not e["unexplained"].startswith("Structure"):
        return "no"
    if (e.get("common_with_other_sensor") or {}).get("common"):
        return "wheel motion (seen by both sensors)"
    return "yes"


def headline_metric(e) -> tuple[str, str]:
    """(metric, unit) that judges this sensor entry: on a motion-limited Sin-Cos log speed_rms is against a
    one-period reference that cannot follow the motion, so the tone-wheel comparison or the radius leads."""
    if e.get("fit_mode") == "radius":
        if "speed_rms_vs_tonewheel" in e["error_before"]:
            return "speed_rms_vs_tonewheel", "rad/s"
        return "radius_rms", "V"
    return "speed_rms", "rad/s"


def _f(v, nd=4):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.{nd}g}"


def calibration_dict(result, sensor_ctx, vctx):
    cal = {"version": 1, "source": result["input"], "wheels": {}}
    comments = {}
    for (w, kind), (an, sel, _) in sensor_ctx.items():
        fa = sel.fit_all
        sec = {}
        for e in sel.active:
            if not e.corrects:
                continue
            p = fa.params
            entries = e.calibration({k: p[k] for k in e.param_names(an) if k in p}, an)
            for k, v in entries.items():
                if k == "tooth_error" and "tooth_error" in sec:
                    sec[k] = list(np.add(sec[k], v))
                elif k == "harmonic":
                    sec.setdefault("harmonic", []).extend(v)
                else:
                    sec[k] = v
        if not sec:
            continue
        if kind == "sincos" and "harmonic" in sec:
            sec["amplitude"] = float(fa.params.get("amplitude", an.amplitude0))
        if kind == "encoder":
            sec = {"ppr": an.ppr, **sec}
            if "tooth_error" in sec:
                sec["tooth_error"] = [float(x) for x in sec["tooth_error"]]
                comments[f"wheels.{w}.encoder.tooth_error"] = ("rad, index = gateway edge count mod ppr; valid "
                                                                "for this power-up of the ECU")
        cal["wheels"].setdefault(w, {})[kind] = sec
        comments[f"wheels.{w}.{kind}"] = f"{w} {SENSOR_TITLE[kind]}: " + ", ".join(e.name for e in sel.active
                                                                                   if e.corrects)
    for w, d in offset_drift_entries(result).items():
        sec = cal["wheels"].setdefault(w, {}).setdefault("sincos", {})
        for k in ("offset_sin", "offset_cos"):
            sec.pop(k, None)            # the drift table's offsets replace the constant ones (they include them)
        sec["offset_drift"] = d
        comments[f"wheels.{w}.sincos.offset_drift"] = (
            "sincos_offset_drift, this run only: offset = offset_*_v + rate_*_v_per_s x (t - t_ref_s), t = s since\n"
            "the first sample (analysed: the log's; the gateway: its start); another run, another drift")
    for w, d in radius_revolution_entries(result).items():
        cal["wheels"].setdefault(w, {}).setdefault("sincos", {})["radius_revolution"] = d
        comments[f"wheels.{w}.sincos.radius_revolution"] = (
            "sincos_amplitude_revolution: expected radius amplitude x (1 + cos cos(phi/P) + sin sin(phi/P)),\n"
            "phi = corrected electrical angle unwrapped since the first sample, P = periods; the health checks\n"
            "(LOSS_OF_SIGNAL, DEGRADED_SIGNAL) judge r / that factor; the angle is not touched")
    for w, bs in result.get("between_sensors", {}).items():
        for e in bs.get("effects", []):
            if e["name"] == "sensor_relative_delay":
                cal["wheels"].setdefault(w, {})["sensor_lag_s"] = float(e["params"]["sincos_lag_s"])
                comments[f"wheels.{w}.sensor_lag_s"] = ("s, the Sin-Cos speed behind the tone wheel's: the "
                                                         "cross-check compares matching instants")
    info = {}
    for va, vsel, _ in vctx:
        bad = getattr(vsel, "implausible_final", {})
        for e in vsel.active:
            if e.name in bad:
                continue      # outside its physical range: an input is wrong, nothing to calibrate
            if e.name == "rolling_radius" and va.has_reference and not getattr(va, "ref_from_wheels", False):
                for w in va.wheels:
                    k = f"scale_{w}"
                    cal["wheels"].setdefault(w, {})["radius_scale"] = 1.0 + float(vsel.fit_all.params[k])
                    comments[f"wheels.{w}.radius_scale"] = (f"effective rolling radius / configured, against "
                                                             f"{va.ref_name} (informational)")
        for e in vsel.active:
            if e.name in bad:
                continue
            for k, v in vsel.fit_all.params.items():
                if k in e.param_names(va):
                    info[f"{va.kind}.{k}"] = float(v)
    if info:
        cal["vehicle"] = {k.replace(".", "_"): v for k, v in info.items()}
        comments["vehicle"] = ("vehicle-level findings (informational: the kinematics are true wheel motion, "
                               "reported, never applied as a correction)")
    return cal, comments


def radius_revolution_entries(result) -> dict:
    """wheel -> the ``radius_revolution`` table of a found once-per-revolution amplitude (expected radius)."""
    out = {}
    for w, sensors in result.get("wheels", {}).items():
        for e in (sensors.get("sincos") or {}).get("effects", []):
            if e["name"] == "sincos_amplitude_revolution":
                out[w] = {"amplitude": e["amplitude"], "periods": e["periods"],
                          "cos": e["params"]["amp_cos"], "sin": e["params"]["amp_sin"]}
    return out


def offset_drift_entries(result) -> dict:
    """wheel -> the ``offset_drift`` table of a found drifting offset (raw ADC volts, units in the key names)."""
    out = {}
    for w, sensors in result.get("wheels", {}).items():
        for e in (sensors.get("sincos") or {}).get("effects", []):
            if e["name"] == "sincos_offset_drift":
                raw = e["raw"]
                out[w] = {"t_ref_s": float(e["t_ref_s"]), "offset_sin_v": raw["offset_sin"],
                          "offset_cos_v": raw["offset_cos"], "rate_sin_v_per_s": raw["rate_sin"],
                          "rate_cos_v_per_s": raw["rate_cos"]}
    return out


# ---------------------------------------------------------------- plots
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _sub(n, k=20000):
    return np.arange(n) if n <= k else np.linspace(0, n - 1, k).astype(int)


def _binned(x, y, nb=72, lo=0.0, hi=2 * np.pi):
    b = np.clip(((x - lo) / (hi - lo) * nb).astype(int), 0, nb - 1)
    cnt = np.bincount(b, minlength=nb)
    s = np.bincount(b, y, minlength=nb)
    c = lo + (np.arange(nb) + 0.5) * (hi - lo) / nb
    with np.errstate(invalid="ignore", divide="ignore"):
        return c, s / cnt


def _margins(fig, left=1.0, right=0.15, bottom=0.6, top=0.55, **space):
    """Fixed margins in inches (room for tick labels, axis labels and the title) instead of matplotlib's
    constrained layout, which measured every text of a figure twice and cost as much as drawing it."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h, **space)


def _save(fig, path):
    """PNG at 90 dpi, zlib level 1 (the default level 6 cost 40-50 ms more per figure here, a fifth of the
    figure's save, for files 15 % smaller)."""
    fig.savefig(path, dpi=90, pil_kwargs={"compress_level": 1})


def _plain(axx):
    """No offset on a linear axis (a '+6e1' corner label reads as a misprint); log axes keep theirs."""
    for which in ("x", "y"):
        try:
            axx.ticklabel_format(axis=which, useOffset=False)
        except AttributeError:      # a log axis has no ScalarFormatter
            pass


def _legend(axx, **kw):
    """A legend only when something is labelled (matplotlib warns on the console otherwise)."""
    if axx.get_legend_handles_labels()[0]:
        axx.legend(**kw)


def _series_to_draw(sel, b, a, nominal, calibrated):
    """(series, colour, label) to draw: with nothing added the calibrated series is the nominal one and would
    hide it, so only the nominal is drawn and the label says why."""
    if not sel.active:
        return ((b, "tab:red", f"{nominal} (nothing added)"),)
    return ((b, "tab:red", nominal), (a, "tab:blue", calibrated))


def plot_sensor(out: Path, w, kind, an, sel):
    plt = _plt()
    final, ft = sel.active, sel.fit_train
    _, b = an.metrics([], None, final, ft, series=True)
    _, a = an.metrics(final, ft, final, ft, series=True)
    files = []
    name = f"{w}_{kind}_residuals.png"
    if kind == "sincos":
        fig, ax = plt.subplot_mosaic([["radius", "angle"], ["time", "speed"]], figsize=(11, 7))
        _margins(fig, wspace=0.25, hspace=0.32)
        panels = [("radius_res", "radius residual [V]", ax["radius"]),
                  ("angle_res", "angle residual [rad el.]", ax["angle"])]
        xlab = "electrical angle [rad]"
    else:
        # one residual only: it takes the whole top row instead of leaving an empty panel
        fig, ax = plt.subplot_mosaic([["angle", "angle"], ["time", "speed"]], figsize=(11, 7))
        _margins(fig, wspace=0.25, hspace=0.32)
        panels = [("angle_res", "edge-angle residual [rad]", ax["angle"])]
        xlab = "tooth (edge count mod N)"
    for key, lab, axx in panels:
        for ser, col, lbl in _series_to_draw(sel, b, a, "nominal model", "with selected effects"):
            if len(ser[key]) == 0:
                continue
            x = ser["angle"] if kind == "sincos" else ser["angle"] * an.ppr / (2 * np.pi)
            i = _sub(len(ser[key]), 2000)
            axx.plot(x[i], ser[key][i], ".", ms=1, color=col, alpha=0.25)
            if kind == "sincos":
                c, mval = _binned(x, ser[key])
            else:
                c, mval = _binned(np.floor(x + 0.5) % an.ppr, ser[key], nb=an.ppr, lo=-0.5, hi=an.ppr - 0.5)
            ok = np.isfinite(mval)       # a bin without samples is skipped, not drawn as a gap in the line
            axx.plot(c[ok], mval[ok], "-" if kind == "sincos" else ".-", color=col,
                     lw=2 if kind == "sincos" else 1, label=lbl)
        axx.set_xlabel(xlab)
        axx.set_ylabel(lab)
        _legend(axx, fontsize=8)
        axx.grid(alpha=0.3)
    axx = ax["time"]
    timed = True
    for ser, col, lbl in _series_to_draw(sel, b, a, "nominal", "calibrated"):
        if len(ser["speed_err"]):
            i = _sub(len(ser["speed_err"]), 4000)
            tt = ser["speed_t"] if "speed_t" in ser else ser["t"]
            timed = len(tt) == len(ser["speed_err"])
            axx.plot(tt[i] - an.t_bus[0] if timed else i, ser["speed_err"][i], ".", ms=1.5, color=col, label=lbl)
    # without the estimates' times the axis is their index, and says so
    axx.set_xlabel("time [s] (held-out blocks)" if timed else "held-out speed estimate (index)")
    axx.set_ylabel("speed error [rad/s]")
    _legend(axx, fontsize=8, markerscale=6)
    axx.grid(alpha=0.3)
    axx = ax["speed"]
    for ser, col, lbl in _series_to_draw(sel, b, a, "nominal", "calibrated"):
        if len(ser["speed_err"]) and len(ser["speed"]) == len(ser["speed_err"]):
            i = _sub(len(ser["speed_err"]), 3000)
            axx.plot(ser["speed"][i], ser["speed_err"][i], ".", ms=1.5, color=col, label=lbl)
    axx.set_xlabel("reference speed [rad/s]")
    axx.set_ylabel("speed error [rad/s]")
    axx.grid(alpha=0.3)
    for axx in fig.axes:
        _plain(axx)
    fig.suptitle(f"{w} {SENSOR_TITLE[kind]}: residuals on held-out time")
    _save(fig, out / name)
    plt.close(fig)
    files.append(name)

    name = f"{w}_{kind}_spectrum.png"
    max_o = 8.0 if kind == "sincos" else float(min(an.ppr // 2, 24))
    orders = np.arange(0.25, max_o + 1e-9, 0.25)
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    _margins(fig, wspace=0.25)
    keys = ["radius_res", "angle_res"] if kind == "sincos" else ["angle_res"]
    for key, axx in zip(keys, ax):
        for ser, col, lbl in _series_to_draw(sel, b, a, "nominal", "calibrated"):
            if len(ser[key]) > 10:
                axx.semilogy(orders, np.maximum(order_spectrum(ser["angle_u"], ser[key], orders), 1e-9), "o-",
                             ms=3, color=col, label=lbl)
        axx.set_xlabel(("electrical" if kind == "sincos" else "mechanical") + " order")
        axx.set_ylabel(f"amplitude of {key.replace('_res', '')} residual")
        axx.grid(alpha=0.3, which="both")
        _legend(axx, fontsize=8)
    if kind != "sincos":
        axx = ax[1]
        for ser, col, lbl in _series_to_draw(sel, b, a, "nominal", "calibrated"):
            e = ser["speed_err"]
            if len(e) > 64:
                from scipy.signal import welch
                f, p = welch(e - e.mean(), fs=100.0, nperseg=min(512, len(e) // 2))
                axx.semilogy(f, np.maximum(p, 1e-12), color=col, label=lbl)
        if not axx.lines:        # say why the panel is empty rather than leave it blank
            axx.text(0.5, 0.5, f"too few held-out speed errors for a spectrum ({len(b['speed_err'])} < 65)",
                     ha="center", va="center", transform=axx.transAxes)
        axx.set_xlabel("frequency [Hz]")
        axx.set_ylabel("speed error PSD [(rad/s)^2/Hz]")
        axx.grid(alpha=0.3, which="both")
        _legend(axx, fontsize=8)
    for axx in fig.axes:
        _plain(axx)
    fig.suptitle(f"{w} {SENSOR_TITLE[kind]}: residual spectrum in the angle domain (held-out)")
    _save(fig, out / name)
    plt.close(fig)
    files.append(name)
    return files


def plot_vehicle(out: Path, va, vsel):
    plt = _plt()
    sb = va.series([], None)
    sa = va.series(vsel.active, vsel.fit_train)
    files = []
    name = f"{va.kind}_residuals.png"
    n = len(va.wheels)
    fig, ax = plt.subplots(n, 1, figsize=(11, 2.0 * n + 1), sharex=True, squeeze=False)
    _margins(fig, left=1.05, hspace=0.15)
    t0 = va.data.t[0]
    for j, w in enumerate(va.wheels):
        axx = ax[j, 0]
        for s, col, lbl in _series_to_draw(vsel, sb, sa, "all wheels at vehicle speed", "with selected effects"):
            m = s["wheel"] == j
            i = np.flatnonzero(m)[_sub(int(m.sum()), 4000)]
            axx.plot(s["t"][i] - t0, s["res"][i], ".", ms=1.5, color=col, label=lbl)
        axx.set_ylabel(f"{w} v_w - V [m/s]")
        axx.grid(alpha=0.3)
    _legend(ax[0, 0], fontsize=8, markerscale=6)
    ax[-1, 0].set_xlabel("time [s] (held-out blocks)")
    fig.suptitle(f"wheel speed minus {va.ref_name}")
    for axx in fig.axes:
        _plain(axx)
    _save(fig, out / name)
    plt.close(fig)
    files.append(name)
    name = f"{va.kind}_dependence.png"
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    _margins(fig, wspace=0.3)
    regs = [("V", "speed [m/s]"), ("ax", "longitudinal accel [m/s^2]")]
    if sb["yaw"] is not None:
        regs.append(("yaw", "yaw rate [rad/s]"))
    for (key, lab), axx in zip(regs, ax):
        for s, col, lbl in _series_to_draw(vsel, sb, sa, "nominal", "with effects"):
            if key == "yaw" and len(va.wheels) > 1:
                # right minus left at each instant: the cornering signature
                nt = len(va.time_idx)
                full = np.full(len(va.y), np.nan)
                rows = va.rows("test")
                full[rows] = s["res"]
                M = full.reshape(len(va.wheels), nt)
                right = [j for j, w in enumerate(va.wheels) if w[1] == "R"]
                left = [j for j, w in enumerate(va.wheels) if w[1] == "L"]
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    d = np.nanmean(M[right], axis=0) - np.nanmean(M[left], axis=0)
                x = va.yaw[: nt]
                i = np.isfinite(d)
                axx.plot(x[i], d[i], ".", ms=1.5, color=col, label=lbl)
                axx.set_ylabel("right - left residual [m/s]")
            else:
                i = _sub(len(s["res"]), 4000)
                axx.plot(s[key][i], s["res"][i], ".", ms=1.5, color=col, label=lbl)
                axx.set_ylabel("v_w - V [m/s]")
        axx.set_xlabel(lab)
        axx.grid(alpha=0.3)
        _legend(axx, fontsize=8, markerscale=6)
    for axx in ax[len(regs):]:
        axx.remove()        # no yaw rate in the log: no empty panel
    fig.suptitle(f"wheel speed minus {va.ref_name} against speed, acceleration and yaw rate (held-out)")
    for axx in fig.axes:
        _plain(axx)
    _save(fig, out / name)
    plt.close(fig)
    files.append(name)
    return files


# ---------------------------------------------------------------- markdown
def _reading_section(result):
    """How a foreign log was read: buses (used / ignored), what the DBC loader dropped, unit notes."""
    L = []
    buses = result.get("buses") or {}
    notes = result.get("notes") or []
    if not buses and not notes:
        return L
    L += ["## Reading the log", ""]
    if buses:
        L.append("The same id on two buses is two messages: each mapped message is read from one bus only "
                 "(`bus` in the map; default the only bus it occurs on).")
        L.append("")
        L.append("| bus | frames | used (message: signals) | ignored ids |")
        L.append("|---|---|---|---|")
        for bus, d in buses.items():
            used = "; ".join(f"{m}: {', '.join(sg)}" for m, sg in d["used"].items()) or "nothing"
            ign = d["ignored"]
            ign_txt = (", ".join(ign[:12]) + (f" and {len(ign) - 12} more" if len(ign) > 12 else "")) if ign else "none"
            L.append(f"| {bus} | {d['frames']} | {used} | {len(ign)}: {ign_txt} |")
        L.append("")
    for n in notes:
        L.append(f"* {n}")
    if notes:
        L.append("")
    return L


def _foreign_checklist(result):
    """For a log read through --map: what was done about each way a foreign log misleads (issue 11)."""
    if "roles" not in result:
        return []
    veh = result.get("vehicle") or {}
    vr = veh.get("wheel_speed_vs_ref") or veh.get("wheel_speed") or {}
    buses = result.get("buses") or {}
    L = ["## How this foreign log was read and judged", ""]
    L.append(f"1. **Buses**: {len(buses)} in the log ({', '.join(buses) or 'no channel names'}); every mapped "
             "message read from one bus (table below), the rest ignored.")
    n = result.get("dbc_dropped", 0)
    L.append("2. **DBC**: loaded as it is (`strict=False`)" + (f"; {n} line(s) cantools refuses and no mapped signal "
             "needs were dropped (listed below)" if n else "; nothing had to be dropped") + ".")
    parts = []
    for role, r in result["roles"].items():
        extra = ", ".join(f"{k} {v}" for k, v in r.items() if k not in ("signal", "unit"))
        parts.append(f"{role} = `{r['signal']}`" + (f" [{r['unit']}]" if r.get("unit") else "") +
                     (f" ({extra})" if extra else ""))
    L.append("3. **Roles and units**: " + "; ".join(parts) + ".")
    checks = [c for v in veh.values() for c in v.get("input_checks", [])]
    first = {}
    for c in checks:                       # the same check of both vehicle analyses: report it once
        first.setdefault((c["input"], c["against"]), c)
    bad = [c["verdict"] for c in first.values() if not c["ok"]]
    rej = sorted({f"`{r['name']}`" for v in veh.values() for r in v.get("implausible", [])})
    unid = sorted({t.split(":")[0] for v in veh.values() for t in v.get("not_identifiable", [])})
    unjudged = [c["verdict"] for c in first.values() if c["ok"] and c.get("judged") is False]
    L.append("4. **Plausibility and sign**: an input is judged only from a fit that passes its own test on a "
             "regressor excited well above its resolution; every fitted parameter checked against its physical "
             "range; " + (f"rejected as implausible: {', '.join(rej)}" if rej else "none outside") +
             (f"; not identifiable in this log: {', '.join(unid)}" if unid else "") + "; inputs: " +
             ("; ".join(bad) if bad else "no check found an inconsistency") +
             (" (not judged: " + "; ".join(unjudged) + ")" if unjudged else "") + ".")
    rc = vr.get("reference_check")
    if rc:
        L.append("5. **Reference**: " + (f"derived from the wheels ({rc['scale']:.4f} x the {rc['wheels']} mean, "
                 f"{'declared' if rc.get('declared') else 'found'}): a common scale is the speedometer's, no "
                 "radius_scale written" if rc["from_wheels"] else
                 f"an independent measurement (best match {rc['scale']:.4f} x the {rc['wheels']} mean, shared noise "
                 f"{rc['noise_correlation']:+.2f}): a common scale would be the tyres'") + ".")
    else:
        L.append("5. **Reference**: none mapped; only differences between the wheels are analysed.")
    joint = sorted({e["name"] for v in veh.values() for e in v.get("effects", []) if e.get("joint_with")})
    L.append("6. **Joint selection**: " + (f"added as a pair: {', '.join(joint)}" if joint else
             "pairs tried when no single effect paid; none was needed or none paid") + ".")
    band = vr.get("band") or {}
    L.append("7. **Bandwidth**: " + (f"judged after a {band['band_hz']:g} Hz zero-phase low-pass, decimated "
             f"{band['from_hz']:.0f} -> {band['rate_hz']:.0f} Hz" if band.get("applied") else "signals already at "
             "the vehicle's bandwidth, used as they are") + ".")
    L.append("8-10. **Sensor-level checks** (self-made findings on clean logs, time-dependent Sin-Cos offsets, "
             "once-per-revolution amplitude): apply to Sin-Cos/tone-wheel sensors, which this log does not carry.")
    L.append("")
    return L


def _vehicle_checks(v):
    """The vehicle analysis' judgement of its inputs: bandwidth, reference, signs/scales, implausible fits."""
    L = []
    g = v.get("gross_slip") or {}
    if g.get("excluded_s"):
        L.append(f"* **Not rolling**: {g['excluded_s']:.2f} s where {', '.join(g['wheels'])} differed from V by more "
                 f"than {g['threshold']:.0%} (locked, sliding or spinning) were left out of every fit here, "
                 "rolling radius included: such a span says nothing about the tyre.")
    band = v.get("band") or {}
    if band.get("applied"):
        L.append(f"* **Bandwidth**: every signal (wheels, reference, yaw rate, accelerations) was low-passed "
                 f"zero-phase at {band['band_hz']:g} Hz and decimated {band['from_hz']:.0f} -> "
                 f"{band['rate_hz']:.0f} Hz before the fit and the held-out test, both sides of the model alike: "
                 "vehicle effects live there, the signals' quantisation noise does not.")
    rc = v.get("reference_check")
    if rc:
        how = ("declared in the map" if rc.get("declared") is not None else "found from the data")
        if rc["from_wheels"]:
            L.append(f"* **Reference**: {v['reference']} = {rc['scale']:.4f} x the {rc['wheels']} mean (lag "
                     f"{rc['lag_s'] * 1e3:+.0f} ms, residual {rc['relative_residual']:.2%} of speed, its "
                     f"content above 5 Hz correlates {rc['noise_correlation']:+.2f} with the wheels'"
                     + (": it carries their measurement noise" if rc.get("found") else "") +
                     f") - derived from the wheels ({how}): a speedometer that reads "
                     f"{(rc['scale'] - 1):+.2%}. A common scale of all wheels is the reference's, not the tyres': "
                     "the reference was divided by it, so only differences between the wheels are fitted, and no "
                     "radius_scale is written.")
        else:
            L.append(f"* **Reference**: {v['reference']} is an independent measurement ({how}: best match "
                     f"{rc['scale']:.4f} x the {rc['wheels']} mean, residual {rc['relative_residual']:.2%}, "
                     f"shared noise {rc['noise_correlation']:+.2f}); a common scale of the wheels against it is "
                     "the tyres'.")
    for c in v.get("input_checks") or []:
        L.append(f"* **Input check** {c['input']} against {c['against']}: correlation {c['correlation']:+.2f}, "
                 f"slope {c['slope']:.3f} - {c['verdict']}" + ("" if c["ok"] else
                 (" (d(speed)/dt used for the slip instead)" if c["input"] == "accel_long" else "")) + ".")
    for text in v.get("not_identifiable") or []:
        L.append(f"* **Not identifiable in this log**: {text}.")
    for r in v.get("implausible") or []:
        L.append(f"* **Rejected as physically implausible**: `{r['name']}` (held-out gain {r['heldout_gain']:.1%}): "
                 + "; ".join(r["problems"]) + ". Not added, not in calibration.toml.")
    for e in v.get("effects", []):
        if e.get("implausible"):
            L.append(f"* `{e['name']}` refitted on the whole log is implausible: " + "; ".join(e["implausible"]) +
                     ". Not in calibration.toml.")
    joint = sorted({tuple(sorted((e["name"], e["joint_with"]))) for e in v.get("effects", []) if e.get("joint_with")})
    for a, b in joint:
        L.append(f"* **Joint selection**: `{a}` and `{b}` were added together - neither paid alone on held-out "
                 "time (each absorbs the other's signature on the training blocks), together they do.")
    if L:
        L.append("")
    return L


def _effects_table(effects):
    if not effects:
        return "_No effect earned its place: the nominal model is kept._\n"
    lines = ["| effect | parameters (±1 sigma) | held-out gain | z | tied to | what is done with it |",
             "|---|---|---|---|---|---|"]
    for e in effects:
        lines.append(f"| `{e['name']}` | {e['summary']} | {100 * e['heldout_gain']:.1f} % | {e['heldout_z']:.0f} | "
                     f"{e['tied_to']} | {e.get('action', '')} |")
    return "\n".join(lines) + "\n"


def _metrics_table(before, after):
    keys = [k for k in before if k in after]
    lines = ["| metric (held-out) | nominal model | with effects | ratio |", "|---|---|---|---|"]
    for k in keys:
        b, a = before[k], after[k]
        ratio = b / a if (isinstance(a, float) and a and math.isfinite(a) and math.isfinite(b)) else math.nan
        lines.append(f"| `{k}` | {_f(b)} | {_f(a)} | {_f(ratio, 3)}x |")
    return "\n".join(lines) + "\n"


def _trials_table(trials, limit=12):
    if not trials:
        return ""
    lines = ["| round | candidate | held-out gain | z | Wald chi2 / limit | eligible |", "|---|---|---|---|---|---|"]
    for t in trials[: limit * 4]:
        lines.append(f"| {t['round']} | `{t['effect']}` | {100 * t['heldout_gain']:+.2f} % | {t['z']:.1f} | "
                     f"{t['wald']:.1f} / {t['wald_limit']:.1f} | {'yes' if t['eligible'] else 'no'} |")
    return "\n".join(lines) + "\n"


def write_markdown(out: Path, result, plots_by_key, specs):
    L = [f"# Sensor and vehicle analysis of `{Path(result['input']).name}`", ""]
    L.append("What the gateway's nominal model leaves in this log, which physical effect explains it, how sure that "
             "is, and the error before and after, measured on **held-out time** (the log is cut into "
             f"{result['method']['blocks']} alternating blocks: effects are fitted on the even blocks and judged on "
             "the odd ones).")
    L.append("")
    L.append("## Summary")
    L.append("")
    L.append("| wheel | sensor | effects added | metric (held-out) | before | after | unexplained structure? |")
    L.append("|---|---|---|---|---|---|---|")
    limited = []
    for w, sensors in result["wheels"].items():
        for s, e in sensors.items():
            names = ", ".join(x["name"] for x in e["effects"]) or "none"
            key, unit = headline_metric(e)
            if key != "speed_rms":
                limited.append(f"{w} {s}")
            L.append(f"| {w} | {s} | {names} | `{key}` | {_f(e['error_before'].get(key))} {unit} | "
                     f"{_f(e['error_after'].get(key))} {unit} | "
                     f"{_structure_verdict(e)} |")
    L.append("")
    if limited:
        L.append(f"Motion-limited ({', '.join(limited)}): the wheel's motion (ABS cycling) changes faster than the "
                 "one-period reference follows, so `speed_rms` against it measures that motion, not the sensor; "
                 "these rows show the metric that applies (`speed_rms_vs_tonewheel`: the gateway's estimator "
                 "against the tone wheel's edges, or `radius_rms`). See \"How it was fitted\" below.")
        L.append("")
    for kind, v in (result.get("vehicle") or {}).items():
        L.append(f"{SENSOR_TITLE[kind]} (V = {v['reference']}): "
                 + (", ".join(f"`{e['name']}` ({e['summary']})" for e in v["effects"]) or "nothing added") + ".")
        L.append("")
    for w, bs in result.get("between_sensors", {}).items():
        L.append(f"{w}: disagreement of the two sensors (tone wheel minus Sin-Cos, held-out): "
                 f"{_f(bs['error_before']['speed_rms'])} rad/s RMS nominal, {_f(bs['error_after']['speed_rms'])} "
                 f"rad/s calibrated (mean {_f(bs['error_before']['speed_mean'])} -> {_f(bs['error_after']['speed_mean'])}).")
        if bs.get("configuration"):
            L.append("")
            L.append(f"**Configuration error:** {bs['configuration']}.")
        d = bs.get("relative_delay")
        if d is not None and d["eligible"]:
            L.append("")
            L.append(f"**Relative delay found** (`sensor_relative_delay`): {describe_delay(d)}. It is reported, not "
                     "applied: only the difference is in the log, not which ECU is late.")
        elif d is not None:
            L.append("")
            L.append(f"No relative delay between the two sensors: fitted {d['params']['sincos_lag_s'] * 1e3:.2f} +- "
                     f"{d['uncertainty']['sincos_lag_s'] * 1e3:.2f} ms, held-out gain {d['heldout_gain']:.1%} "
                     f"(needs >= 2 %, z >= 3 and 5 sigma).")
        L.append("")
    L += _foreign_checklist(result)
    L += _reading_section(result)
    if "learned_vs_offline" in result:
        from .learned import markdown as learned_markdown
        L += learned_markdown(result["learned_vs_offline"])
    L.append("## Method")
    L.append("")
    L.append("* **Nominal model** = what the gateway assumes: Sin-Cos `Sin = A sin th, Cos = A cos th`; tone-wheel "
             "edges equally spaced (2 pi / N); ECU clocks exact; every wheel at the vehicle's speed.")
    L.append("* **Reference for true motion**: a zero-phase least-squares cubic spline of the measured angle against "
             "time with knots one electrical period (Sin-Cos) or one wheel revolution (tone wheel) apart, so that "
             "errors locked to the sensor's angle stay in the residual and are not taken for motion. Speed errors "
             "are the gateway's estimator (same code, batch form) against this reference.")
    L.append("* **Selection**: greedy forward, largest held-out gain first; an effect is added only if its held-out "
             "gain is >= 2 %, consistent over held-out batches (z >= 3 on the batch log-ratios of squared error) and "
             "its parameters differ from 'absent' (Wald test, p < 1e-4); a Sin-Cos effect must in addition reduce the "
             "held-out *radius* residual (true motion never distorts the circle); every fitted physical parameter must "
             "lie in its plausible range (e.g. track 0.8-2.5 m, rolling radius +-8 %, latencies up to 500 ms). For "
             "the (linear) vehicle model, when no single effect pays, every pair is tried jointly by the same rules. "
             "Parameter uncertainties are LS "
             "covariances widened by a block-robust estimate; the parameters shown are refitted on the whole log "
             "(what calibration.toml carries); held-out gains and errors come from the train-only fit.")
    L.append("* **Physical tie**: every catalogued effect is locked to the sensor's channels, angle or clock, or is "
             "vehicle kinematics. Kinematics (cornering, slip) are reported but never corrected. An angle-locked "
             "tone-wheel effect is dropped when correcting it would make the wheel's two sensors disagree more "
             "(then the wheel really moves that way). Between the wheels (V = their mean) only differences between "
             "wheels/axles are identifiable: e.g. `radius_growth` front = -rear there is a front/rear difference.")
    L.append("* **What remains** is searched for spectral lines (angle orders, time), and for dependence on speed, "
             "acceleration and time; anything found is reported as unexplained instead of being forced into an effect.")
    L.append("")
    for w, sensors in result["wheels"].items():
        for s, e in sensors.items():
            if s.startswith("wheel_speed"):
                continue
            L.append(f"## {w} - {SENSOR_TITLE.get(s, s)}")
            L.append("")
            L.append(_effects_table(e["effects"]))
            L.append(_metrics_table(e["error_before"], e["error_after"]))
            if e.get("fit_note"):
                L.append(f"**How it was fitted.** {e['fit_note']}")
                L.append("")
            L.append(f"**What remains.** {e['unexplained']}")
            L.append("")
            for eff in e["effects"]:
                if eff["name"] == "sincos_offset_drift":
                    b, a = eff.get("speed_rms_heldout", [math.nan, math.nan])
                    L.append(f"**Time-dependent.** The offsets drift ({eff['summary']}): the constant offset is "
                             f"their mean, right only mid-log. Undone as a function of the time since the ECU's "
                             f"first sample, the gateway's estimator's held-out speed error goes {_f(b)} -> "
                             f"{_f(a)} rad/s; `replay --calibration` applies it as the same function of the time "
                             f"since the gateway's first sample (`offset_drift` in calibration.toml). This line "
                             f"holds for this run only (a restart, another temperature "
                             "history: another drift); a live tracker would re-estimate the offsets online - an "
                             "ellipse fit with forgetting over a few revolutions, validated against the radius, as "
                             "the gateway's online Sin-Cos calibration (`gateway/engine/learn.py`) does - instead "
                             "of replaying this line.")
                    L.append("")
                if eff["name"] == "sincos_amplitude_revolution":
                    b, a = eff.get("radius_rms_vs_expected", [math.nan, math.nan])
                    L.append(f"**Expected radius.** The amplitude varies once per mechanical revolution "
                             f"({eff['summary']}); the angle is exact and nothing is corrected. Against the expected "
                             f"radius the held-out radius residual is {_f(a)} V instead of {_f(b)} V: the health "
                             "checks (DEGRADED_SIGNAL, LOSS_OF_SIGNAL) of `replay`/`run --calibration` judge the "
                             "radius against it (`radius_revolution` in calibration.toml: both channels divided "
                             "by the expected factor, the angle untouched).")
                    L.append("")
            for eff in e["effects"]:
                L.append(f"* `{eff['name']}`: {eff['signature']}.")
            if e["effects"]:
                L.append("")
            for p in plots_by_key.get((w, s), []):
                L.append(f"![{p}]({p})")
            L.append("")
            if e.get("trials"):
                L.append("<details><summary>all candidates tried</summary>\n")
                L.append(_trials_table(e["trials"]))
                L.append("</details>\n")
    for kind, v in (result.get("vehicle") or {}).items():
        L.append(f"## {SENSOR_TITLE[kind][0].upper() + SENSOR_TITLE[kind][1:]}: the vehicle model")
        L.append("")
        L.append(f"Residual `v_w - V` with V = {v['reference']}, over moving time. The effects are fitted jointly "
                 "for all wheels:")
        L.append("")
        L.append(_effects_table(v["effects"]))
        L += _vehicle_checks(v)
        L.append("| wheel | metric (held-out) | nominal | with effects | ratio |")
        L.append("|---|---|---|---|---|")
        for w, sens in result["wheels"].items():
            if kind in sens:
                for mk in ("speed_rms", "speed_rms_mps", "between_wheels_rms_mps"):
                    b, a = sens[kind]["error_before"].get(mk), sens[kind]["error_after"].get(mk)
                    if b is not None:
                        L.append(f"| {w} | `{mk}` | {_f(b)} | {_f(a)} | {_f(b / a if a else math.nan, 3)}x |")
        L.append("")
        for w, sens in result["wheels"].items():
            if kind in sens:
                L.append(f"* {w}: {sens[kind]['unexplained']}")
        L.append("")
        for p in plots_by_key.get(("vehicle", kind), []):
            L.append(f"![{p}]({p})")
        L.append("")
        L.append("<details><summary>all candidates tried</summary>\n")
        L.append(_trials_table(v["trials"]))
        L.append("</details>\n")
    L.append("## Using the calibration")
    L.append("")
    L.append("`calibration.toml` holds the sensor corrections (never the vehicle kinematics):")
    L.append("`can-gateway replay LOG --out OUT.log --calibration calibration.toml` (or `run --calibration`).")
    L.append("The tone-wheel tooth table is indexed by the gateway's edge count of this power-up of the sensor ECU; "
             "the Sin-Cos clock-rate entry needs the pipeline's `wrap_sincos` hook (see docs/analysis.md).")
    L.append("")
    L.append(f"_Analysis took {result.get('elapsed_s', 0):.1f} s._")
    (out / "report.md").write_text("\n".join(L) + "\n")


def write_report(out: Path, result, sensor_ctx, vctx, specs, plots=True):
    out.mkdir(parents=True, exist_ok=True)
    plots_by_key = {}
    if plots:
        for (w, kind), (an, sel, _) in sensor_ctx.items():
            plots_by_key[(w, kind)] = plot_sensor(out, w, kind, an, sel)
        for va, vsel, _ in vctx:
            plots_by_key[("vehicle", va.kind)] = plot_vehicle(out, va, vsel)
    cal, comments = calibration_dict(result, sensor_ctx, vctx)
    (out / "calibration.toml").write_text(
        "# Written by can-gateway analyze: sensor corrections for --calibration.\n" + dump_calibration(cal, comments))
    result["calibration"] = str(out / "calibration.toml")
    write_markdown(out, result, plots_by_key, specs)
    (out / "report.json").write_text(json.dumps(result, indent=1, default=_default))


def _default(o):
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
