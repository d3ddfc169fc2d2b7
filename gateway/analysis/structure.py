"""Is what is left unstructured? Spectral lines in angle and time, dependence on speed/accel/time.

* angle domain: the residual is projected on ``exp(-j m angle)`` for the orders an
  effect locked to the sensor would show (integer and half-integer orders up to
  ``max_order``) and compared with a noise floor from off-grid probe orders; a line
  is significant when its power exceeds ``LINE_FACTOR`` times the floor and its
  amplitude a practical minimum;
* time domain: Welch spectrum against its running median (a line at a fixed
  frequency: interference, a vibration);
* dependence: residual power (sensors) or residual mean (vehicle) in quintiles of
  speed, acceleration, time (and yaw rate), tested with batch-mean standard errors;
* whiteness: lag-1 autocorrelation, reported for information.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import median_filter
from scipy.signal import welch
from scipy.stats import chi2

LINE_FACTOR = 30.0
DEP_P = 1e-4


MAX_SPECTRUM = 50_000   # samples: a random subset beyond (random, so no aliasing in the angle domain)


def order_spectrum(angle, res, orders):
    """|2/N sum res exp(-j m angle)| for each order m; orders on a regular grid are computed by recursion
    (one complex multiplication per order instead of an exponential)."""
    angle = np.asarray(angle, float)
    res = np.asarray(res, float) - np.mean(res)
    if len(res) > MAX_SPECTRUM:
        idx = np.sort(np.random.default_rng(0).choice(len(res), MAX_SPECTRUM, replace=False))
        angle, res = angle[idx], res[idx]
    orders = np.asarray(orders, float)
    out = np.empty(len(orders))
    n = max(len(res), 1)
    steps = np.diff(orders)
    if len(orders) > 2 and np.allclose(steps, steps[0]):
        z = res * np.exp(-1j * orders[0] * angle)
        w = np.exp(-1j * steps[0] * angle)
        for i in range(len(orders)):
            out[i] = abs(2.0 / n * z.sum())
            z *= w
        return out
    for i, m in enumerate(orders):
        out[i] = abs(2.0 / n * np.sum(res * np.exp(-1j * m * angle)))
    return out


def _probes(max_order):
    return np.arange(0.43, max_order + 0.5, 0.25)     # off the half-integer grid, regular for the recursion


def angle_lines(angle, res, max_order=8.0, min_amp=0.0, step=0.5, unit=""):
    orders = np.arange(step, max_order + 1e-9, step)
    amp = order_spectrum(angle, res, orders)
    probe = order_spectrum(angle, res, _probes(max_order))
    floor = float(np.median(probe ** 2) / math.log(2)) if len(probe) else 0.0
    found = []
    for m, a in zip(orders, amp):
        if floor > 0 and a * a > LINE_FACTOR * floor and a > min_amp:
            found.append({"kind": "order_line", "order": float(m), "amplitude": float(a), "unit": unit,
                          "snr": float(a * a / floor)})
    return found, {"orders": orders, "amplitude": amp, "floor": math.sqrt(floor)}


def time_lines(t, res, fs, min_amp=0.0, unit=""):
    """Welch spectrum averaged over the contiguous runs of ``t`` (no spectral leakage from the joins)."""
    res = np.asarray(res, float)
    t = np.asarray(t, float)
    if len(res) < 256:
        return [], None
    cuts = np.flatnonzero(np.diff(t) > 5.0 / fs) + 1
    runs = [r for r in np.split(res, cuts) if len(r) >= 128]
    if not runs:
        return [], None
    nper = int(min(2048, 2 ** int(math.log2(min(len(r) for r in runs)))))
    acc, wsum = None, 0
    for r in runs:
        f, p = welch(r - r.mean(), fs=fs, nperseg=nper)
        acc = p * len(r) if acc is None else acc + p * len(r)
        wsum += len(r)
    p = acc / wsum
    med = median_filter(p, size=31, mode="nearest")
    found = []
    df = f[1] - f[0]
    ratio = p / np.maximum(med, 1e-300)
    for i in np.argsort(ratio)[::-1][:5]:
        if f[i] <= 3 * df or ratio[i] < LINE_FACTOR:
            continue
        amp = math.sqrt(2 * p[i] * df * 1.5)   # Hann window ENBW ~1.5 bins
        if amp > min_amp:
            found.append({"kind": "time_line", "freq": float(f[i]), "amplitude": amp, "unit": unit,
                          "snr": float(ratio[i])})
    return found, {"f": f, "psd": p}


def _binned(x, v, nb=5, chunks=8):
    """Per quantile bin of x: mean of v and its standard error from contiguous chunk means."""
    ok = np.isfinite(x) & np.isfinite(v)
    x, v = x[ok], v[ok]
    if len(x) < nb * chunks * 4 or np.ptp(x) == 0:
        return None
    qs = np.quantile(x, np.linspace(0, 1, nb + 1))
    b = np.clip(np.searchsorted(qs, x, side="right") - 1, 0, nb - 1)
    means, ses, centers = [], [], []
    for k in range(nb):
        vk = v[b == k]
        if len(vk) < chunks * 3:
            return None
        cm = np.array([c.mean() for c in np.array_split(vk, chunks)])
        means.append(vk.mean())
        ses.append(cm.std(ddof=1) / math.sqrt(chunks))
        centers.append(float(np.median(x[b == k])))
    return np.array(centers), np.array(means), np.maximum(np.array(ses), 1e-300)


def dependence(x, v, name, what, min_ratio=1.5, min_abs=0.0):
    """Significant variation of v across quantile bins of x? (chi-square of bin means around their mean)."""
    r = _binned(np.asarray(x, float), np.asarray(v, float))
    if r is None:
        return None
    c, m, se = r
    w = 1 / se ** 2
    mu = float(np.sum(w * m) / np.sum(w))
    stat = float(np.sum((m - mu) ** 2 / se ** 2))
    p = float(chi2.sf(stat, len(m) - 1))
    spread = float(np.max(m) - np.min(m))
    if what == "power":
        lo, hi = float(np.sqrt(max(np.min(m), 0))), float(np.sqrt(max(np.max(m), 0)))
        practical = hi > min_ratio * max(lo, 1e-300) and hi - lo > min_abs
    else:
        practical = spread > min_abs
    if p < DEP_P and practical:
        return {"kind": "dependence", "on": name, "what": what, "p": p, "bins": c.tolist(), "values": m.tolist()}
    return None


OUTLIER_SIGMA = 8.0      # robust sigmas: Gaussian noise exceeds it once in 1e15 samples
OUTLIER_MIN = 5


def outliers(res):
    """Impulsive samples (EMI, ADC glitches, a spurious edge): beyond OUTLIER_SIGMA robust sigmas (MAD)."""
    res = np.asarray(res, float)
    if len(res) < 1000:
        return None
    med = float(np.median(res))
    sigma = 1.4826 * float(np.median(np.abs(res - med)))
    if sigma <= 0:
        return None
    dev = np.abs(res - med) / sigma
    n = int(np.sum(dev > OUTLIER_SIGMA))
    if n < OUTLIER_MIN or n / len(res) < 1e-4:
        return None
    return {"kind": "outliers", "count": n, "fraction": n / len(res), "max_sigma": float(dev.max()),
            "sigma": sigma}


def lag1(res):
    res = np.asarray(res, float) - np.mean(res)
    d = float(res @ res)
    return float(res[1:] @ res[:-1]) / d if d > 0 else 0.0


def describe(findings, units_note="") -> str:
    parts = []
    for f in findings:
        if f["kind"] == "order_line":
            P = f.get("periods", 1)
            mech = f" = mechanical order {f['order'] * P:g}" if P > 1 and f["domain"] == "electrical" else ""
            parts.append(f"{f['channel']} residual has a line at {f['domain']} order {f['order']:g}{mech} "
                         f"(amplitude {f['amplitude']:.3g} {f['unit']}, {f['snr']:.0f}x the noise floor)")
        elif f["kind"] == "timing_noise":
            parts.append(f"angle noise {f['angle_excess_rad']:.3g} rad RMS beyond what the radius shows, not shared "
                         f"by the tone wheel: sample-timing jitter of about {f['jitter_us']:.0f} us RMS at "
                         f"{f['omega_e']:.0f} rad/s electrical")
        elif f["kind"] == "outliers":
            parts.append(f"{f['channel']} residual has {f['count']} impulsive outliers ({f['fraction']:.2%} of the "
                         f"samples, up to {f['max_sigma']:.0f} robust sigmas of {f['sigma']:.3g} {f['unit']}): EMI or "
                         f"ADC/capture glitches, not a model effect")
        elif f["kind"] == "time_line":
            parts.append(f"{f['channel']} residual has a line at {f['freq']:.2f} Hz "
                         f"(amplitude {f['amplitude']:.3g} {f['unit']}, {f['snr']:.0f}x the local floor)")
        elif f["kind"] == "dependence":
            vals = ", ".join(f"{v:.3g}" for v in (np.sqrt(np.maximum(f["values"], 0)) if f["what"] == "power"
                                                  else f["values"]))
            parts.append(f"{f['channel']} residual {'RMS' if f['what'] == 'power' else 'mean'} depends on "
                         f"{f['on']} (quintile bins: {vals}; p = {f['p']:.1e})")
    return "; ".join(parts)


def sensor_structure(inp, kind, periods=1, ppr=48, speed_rate=1000.0):
    """Findings on a sensor's held-out residual (after the selected effects)."""
    findings, spectra = [], {}
    if len(inp.get("t", [])) < 200:
        return findings, spectra, {}
    chans = [("radius", inp["res_radius"], "V", 1e-3), ("angle", inp["res_angle"], "rad", 3e-4)] \
        if kind == "sincos" else [("angle", inp["res_angle"], "rad", 1e-4)]
    max_order = 8.0 if kind == "sincos" else float(min(ppr // 2, 24))
    domain = "electrical" if kind == "sincos" else "mechanical"
    # with several electrical periods per revolution, the mechanical orders too (an eccentric magnet, a
    # wobbling wheel modulate the Sin-Cos once per revolution: electrical order 1/P)
    step = min(0.5, 1.0 / periods) if kind == "sincos" and periods > 1 else 0.5
    stats = {}
    for name, res, unit, min_amp in chans:
        lines, spec = angle_lines(inp["angle"], res, max_order=max_order, min_amp=min_amp, unit=unit, step=step)
        for f in lines:
            f.update(channel=name, domain=domain, periods=periods if kind == "sincos" else 1)
        findings += lines
        if name == "radius" or kind == "encoder":
            out = outliers(res)
            if out:
                out.update(channel=name, unit=unit)
                findings.append(out)
        spectra[f"{name}_orders"] = spec
        fs = speed_rate
        if kind == "sincos":
            tl, tspec = time_lines(inp["t_ecu"], res, fs, min_amp=min_amp, unit=unit)
        else:
            tg, rg = _uniform(inp["t"], res, 200.0)
            tl, tspec = time_lines(tg, rg, 200.0, min_amp=min_amp, unit=unit)
        # a time line that is an angle line at (near) constant speed is the same thing: keep the angle one
        w_mean = float(np.median(np.abs(inp["speed"]))) * (periods if kind == "sincos" else 1)
        for f in tl:
            order_equiv = 2 * math.pi * f["freq"] / w_mean if w_mean > 0 else math.inf
            if any(abs(order_equiv - g["order"]) < max(0.15, 0.1 * g["order"]) for g in lines):
                continue
            f.update(channel=name)
            findings.append(f)
        spectra[f"{name}_time"] = tspec
        for on, x in (("speed", np.abs(inp["speed"])), ("acceleration", inp["accel"]), ("time", inp["t"])):
            d = dependence(x, res * res, on, "power", min_abs=min_amp)
            if d:
                d.update(channel=name)
                findings.append(d)
        stats[f"{name}_lag1"] = lag1(res)
    return findings, spectra, stats


def _uniform(t, res, fs):
    """Resample each contiguous run (gaps > 0.1 s split) on a uniform grid."""
    t = np.asarray(t, float)
    if len(t) < 2:
        return t, res
    cuts = np.flatnonzero(np.diff(t) > 0.1) + 1
    gs, rs = [], []
    for tt, rr in zip(np.split(t, cuts), np.split(res, cuts)):
        if len(tt) < 2:
            continue
        g = np.arange(tt[0], tt[-1], 1.0 / fs)
        gs.append(g)
        rs.append(np.interp(g, tt, rr))
    return (np.concatenate(gs), np.concatenate(rs)) if gs else (t, res)


def vehicle_structure(series, wheels, min_amp=0.01):
    findings, spectra = [], {}
    res = series["res"]
    for j, w in enumerate(wheels):
        m = series["wheel"] == j
        if m.sum() < 200:
            continue
        rw = res[m]
        regs = [("speed", series["V"][m]), ("longitudinal acceleration", series["ax"][m]),
                ("time", series["t"][m])]
        if series.get("yaw") is not None:
            regs.append(("yaw rate", series["yaw"][m]))
            regs.append(("yaw rate x speed", series["yaw"][m] * series["V"][m]))
        for on, x in regs:
            d = dependence(x, rw, on, "mean", min_abs=min_amp)
            if d:
                d.update(channel=f"{w} wheel-speed")
                findings.append(d)
        dt = float(np.median(np.diff(series["t"][m]))) if m.sum() > 2 else 0.02
        tl, spec = time_lines(series["t"][m], rw, 1.0 / dt, min_amp=min_amp, unit="m/s")
        for f in tl:
            f.update(channel=f"{w} wheel-speed")
        findings += tl
        spectra[w] = spec
    return findings, spectra


COMMON_CORRELATION = 0.7    # above: most of the residual is one signal seen by both sensors
COMMON_MAX_GAP = 0.02       # s: an encoder residual interpolated only between edges this close


def common_residual(sincos_inp, encoder_inp, periods=1):
    """How much of the two sensors' held-out angle residuals of one wheel is the same signal.

    Both residuals are measured against each sensor's own zero-phase motion reference; an error of a
    sensor is locked to that sensor (its channels, its teeth) and the other does not see it, while wheel
    motion the reference cannot follow (knots one revolution apart: ABS cycling, a kerb) appears in both,
    in mechanical radians. Returns the correlation, the regression slope (1 for a common signal), the share
    of the Sin-Cos residual it explains and both RMS values, or None with too little overlap."""
    ts, rs = np.asarray(sincos_inp.get("t", []), float), np.asarray(sincos_inp.get("res_angle", []), float)
    te, re = np.asarray(encoder_inp.get("t", []), float), np.asarray(encoder_inp.get("res_angle", []), float)
    if len(ts) < 200 or len(te) < 50:
        return None
    rs = rs / max(periods, 1)                          # electrical -> mechanical radians
    o = np.argsort(te)
    te, re = te[o], re[o]
    k = np.clip(np.searchsorted(te, ts), 1, len(te) - 1)
    ok = (ts >= te[0]) & (ts <= te[-1]) & (te[k] - te[k - 1] <= COMMON_MAX_GAP)
    if ok.sum() < 200:
        return None
    # how much of the Sin-Cos residual the comparison sees: where the tone wheel's edges are sparse (a slow
    # wheel) it is not compared, and "not shared" says nothing about the residual there
    coverage = float(np.sum((rs[ok] - rs.mean()) ** 2) / max(np.sum((rs - rs.mean()) ** 2), 1e-300))
    x, y = np.interp(ts[ok], te, re), rs[ok]
    x, y = x - x.mean(), y - y.mean()
    sx, sy = float(np.sqrt(x @ x / len(x))), float(np.sqrt(y @ y / len(y)))
    if sx == 0 or sy == 0:
        return None
    r = float(x @ y / len(x) / (sx * sy))
    return {"correlation": r, "slope": float(x @ y / (x @ x)), "share": r * r, "samples": int(ok.sum()),
            "coverage": coverage,
            "sincos_rms_mech_rad": sy, "encoder_rms_rad": sx,
            "common": bool(r > COMMON_CORRELATION and 0.5 < x @ y / (x @ x) < 2.0)}


def describe_common(c, other: str) -> str:
    return (f"{c['share']:.0%} of this residual is the same signal the {other} of this wheel shows (correlation "
            f"{c['correlation']:.3f}, slope {c['slope']:.2f}, {c['sincos_rms_mech_rad']:.3g} rad mechanical): "
            "wheel motion the zero-phase reference (knots one revolution apart) does not follow - ABS cycling, "
            "a kerb - not an error of either sensor. The lines and dependences listed are dominated by it and "
            "are not evidence of a missing sensor effect; tone-wheel effects smaller than it cannot be identified "
            "here (analyse a steadier stretch of the log); Sin-Cos channel effects still can, from the radius.")
