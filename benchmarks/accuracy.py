"""Accuracy benchmark of every Sin-Cos estimator (and, merged, the tone-wheel ones) against the simulator's truth.

    .venv/bin/python benchmarks/accuracy.py [--quick] --json PATH [--md docs/accuracy.md] [--img docs/img]
    .venv/bin/python benchmarks/accuracy.py --from-json PATH --md docs/accuracy.md     # tables only

What is run
-----------
Sin-Cos samples are made directly by ``gateway.sim.SinCosSensor.sample`` (4.5 V, 6 mV
noise, 2.5 mV ADC step, P = 1) at 1 kHz for the front-left wheel of each scenario, and
given to each method's ``batch`` (accuracy) and to its streaming object sample by
sample (cost, and a check that both forms agree). Scenarios: the paper's ``linear``
(omega = 100 - 100 t), ``parabolic`` (100 - 100 t^2) and ``abs`` (Fig. 10 manoeuvre),
``lock``, ``crawl`` (0.1 .. 1 rad/s), ``reverse`` (through zero), ``highspeed``
(230 rad/s) and constant-speed points ``const-<w>`` from 0.1 to 400 rad/s.

Methods: ``sg`` (paper, 5 side points, cubic), ``sg-offline`` (15 side points; its
streaming form is 15 ms late by construction), ``pll`` (Fig. 8, published gains),
the default (``DEFAULT_SINCOS``), the default re-tuned to the PLL's delay
(``<default>@pll``, the equal-delay comparison with the PLL) and ``phase-kf`` (fixed-lag
Kalman smoother, also at the PLL's delay).

Metrics (per scenario and method)
---------------------------------
speed_rmse, accel_rmse  RMS of value - truth, truth = ``scenario.wheels["FL"].at(Estimate.t)``,
                        i.e. after shifting by the method's *declared* delay; outputs that
                        describe t < 0.1 s are left out for every method (PLL acquisition).
bias                    mean speed error, same samples.
delay_s                 declared (``Estimate.t`` = sample time - delay_s);
                        accel_delay_s where a method declares a different one (PLL).
delay_measured_s        the method's measured delay: the time shift tau minimising
                        sum (speed - omega(t_sample - tau))^2 on a noise-free ramp (the
                        ``linear`` braking, ideal A sin / A cos samples, so the measurement
                        is not limited by noise); accel_delay_measured_s the same for the
                        acceleration on the ``parabolic`` braking (a ramp in acceleration);
                        delay_fit_here_s the same speed fit on this scenario's noisy data
                        where the speed changes enough to tell (linear, parabolic, abs, lock);
                        delay_flag = a measured delay differs from the declared one by more
                        than max(0.5 ms, 15 %). Also collected in ``delays``.
us_per_sample           wall time of the streaming run / samples, same run (a noisy shared
                        machine: compare ratios, not absolute numbers; --quick streams the
                        first 2000 samples of each record).
stream_batch_maxdiff    max |batch - streaming| over the record (must be ~1e-9 or less).

bounds                  the Cramer-Rao bound for the *default's own estimator class*: unbiased
                        estimators of the derivative of a polynomial phase model of the default's
                        order over the default's window, evaluated at its lag, with phase noise
                        sqrt(sigma^2 + LSB^2/12) / A (``gateway.estimators.bounds``). It is a
                        noise-only bound: on manoeuvres the RMSE also contains model bias.
delay_table             the default at 2, 5, 10, 15, 20 and 50 ms, speed and acceleration both at
                        that delay: worst constant-speed RMSE against the same bound at each delay,
                        and RMSE and bias on ``abs``; ``sg`` with S = delay * fs side points and
                        ``phase-kf`` at the same delays for comparison.
default_accel           the default as configured (its own speed and acceleration delays) beside
                        the acceleration at the speed's delay (before issue 15): the accel-delay
                        default's justification in docs/accuracy.md.
lock                    the ``lock`` scenario through the real pipeline (``GatewayCore`` +
                        ``replay_frames`` on ``generate_frames``), first WHEEL_LOCK_FL with
                        Locked = 1 against ``scenario.lock_time["FL"]``.

If ``benchmarks/accuracy_encoder.py`` (tone-wheel methods) is importable its
``encoder_results(quick)`` scenarios are merged in, and its Fig. 6 data plotted.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from gateway.estimators import DEFAULT_SINCOS, ESTIMATORS, run_streaming  # noqa: E402
from gateway.estimators.bounds import kalman_bcrb, phase_noise_sigma, polyfit_crb  # noqa: E402
from gateway.sim import SinCosSensor, ToneWheel, make_scenario  # noqa: E402
from gateway.sim.sensors import ADC_LSB  # noqa: E402

FS = 1000.0
WHEEL = "FL"
SETTLE_S = 0.1
CONST_SPEEDS_FULL = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 60.0, 100.0, 150.0, 200.0, 231.0, 300.0, 400.0)
CONST_SPEEDS_QUICK = (0.1, 1.0, 10.0, 100.0, 231.0, 400.0)
DYNAMIC = ("linear", "parabolic", "abs", "lock", "crawl", "reverse", "highspeed")
DELAY_FIT = ("linear", "parabolic", "abs", "lock")        # where the speed changes enough to fit a shift
DELAY_TABLE_DURATION = {True: 4.0, False: 10.0}            # s per constant-speed point (quick, full)
TABLE_DELAYS = (0.002, 0.005, 0.010, 0.015, 0.020, 0.050)   # the delays a user can choose, and the default accel's
GOAL_DELAYS = (0.002, 0.005, 0.010, 0.020)                  # the bound-ratio goal (issue 4)
GOAL_ACCEL_RMSE = 10.0      # rad/s^2, default acceleration at constant speed, every point (issue 15)
GOAL_SPEED_RMSE = 0.15      # rad/s, default at <= 5 ms, every constant-speed point
GOAL_BOUND_RATIO = 1.3
GOAL_LOCK_LATENCY = 0.020   # s
LOCK_METHODS = (("sg", "sincos"), (None, "sincos"), ("mt", "encoder"), ("pll", "sincos"),
                ("phase-kf", "sincos"), ("fused", "sincos+encoder"))


# ----------------------------------------------------------------------------- data
def scenario_list(quick: bool) -> list[tuple[str, str, dict]]:
    """(key, scenario name, make_scenario kwargs)."""
    speeds = CONST_SPEEDS_QUICK if quick else CONST_SPEEDS_FULL
    short = {"crawl": 5.0, "reverse": 4.0} if quick else {}   # quick: 0.1 -> 1 rad/s; both zero crossings
    out = [(name, name, {"duration": short[name]} if name in short else {}) for name in DYNAMIC]
    # long enough that the RMSE's own sampling error (~4 % at 3 s) stays well inside the goals' margins
    out += [(f"const-{w:g}", "constant", {"speed": w, "duration": 3.0 if quick else 5.0}) for w in speeds]
    return out


def _seed(key: str) -> int:
    # stable across runs and modes (no hash randomisation)
    return sum((i + 1) * ord(ch) for i, ch in enumerate(key)) % 100_000


def sincos_data(key: str, name: str, kwargs: dict, sensor: SinCosSensor | None = None):
    sc = make_scenario(name, **kwargs)
    motion = sc.wheels[WHEEL]
    t = np.arange(int(round(sc.duration * FS))) / FS
    rs, rc, _ = (sensor or SinCosSensor()).sample(motion, t, np.random.default_rng(_seed(key)))
    return sc, motion, t, rs * ADC_LSB, rc * ADC_LSB


def encoder_columns(motion, duration: float, ppr: int = 48, period: float = 0.005, first: float = 0.0013):
    """ENC frame columns as the ECU latches them (1 us ticks), on the true clock."""
    edges = ToneWheel(ppr=ppr).edge_times(motion)
    ft = np.arange(first, duration, period)
    n = np.searchsorted(edges, ft, side="right")
    last = np.where(n > 0, np.floor(edges[np.maximum(n - 1, 0)] * 1e6) * 1e-6, 0.0)
    return n.astype(np.int64), last, np.floor(ft * 1e6) * 1e-6


# ----------------------------------------------------------------------------- methods
def method_table() -> dict[str, tuple[str, dict]]:
    """label -> (registry name, parameters). Equal-delay partners: default vs sg, default@pll vs pll."""
    pll_delay = ESTIMATORS["pll"]().delay_s
    d = DEFAULT_SINCOS
    table = {
        "sg": ("sg", {}),
        "sg-offline": ("sg-offline", {}),
        "pll": ("pll", {}),
        d: (d, {}),
        f"{d}@pll": (d, {"delay": pll_delay}),
    }
    for extra in ("phase-fit", "phase-kf"):
        if extra != d and extra in ESTIMATORS:
            table[extra] = (extra, {})
            table[f"{extra}@pll"] = (extra, {"delay": pll_delay})
    return table


def _rms(x) -> float:
    x = np.asarray(x)
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def _fit_shift(t_rows, values, truth, lo=-0.020, hi=0.080, t_max=np.inf) -> float:
    """LS time shift; NaN when the minimum is at an end of the search range (no delay explains the data)."""
    ok = np.isfinite(values) & (t_rows - hi >= SETTLE_S) & (t_rows <= t_max)
    if ok.sum() < 20:
        return float("nan")
    tr, v = t_rows[ok], values[ok]
    res = minimize_scalar(lambda tau: float(np.mean((v - truth(tr - tau)) ** 2)), bounds=(lo, hi),
                          method="bounded", options={"xatol": 1e-6})
    x = float(res.x)
    return float("nan") if min(x - lo, hi - x) < 1e-4 else x


def ideal_data(name: str):
    """Noise-free, unquantised A sin / A cos of a scenario's front-left wheel (the delay instrument)."""
    sc = make_scenario(name)
    motion = sc.wheels[WHEEL]
    t = np.arange(int(round(sc.duration * FS))) / FS
    th = motion.at(t)[0]
    a = SinCosSensor().amplitude
    return sc, motion, t, a * np.sin(th), a * np.cos(th)


def measure_delays(cls, params, ideal) -> dict:
    """Speed delay on the noise-free linear ramp, acceleration delay on the noise-free parabolic braking;
    the last 50 ms (where omega is clipped at zero) are left out."""
    est = cls(**params)
    declared = float(est.delay_s)
    declared_a = float(getattr(est, "accel_delay_s", est.delay_s))
    sc, m, t, s, c = ideal["linear"]
    ms = _fit_shift(t, cls.batch(t, s, c, **params)["speed"], lambda x: m.at(x)[1], t_max=sc.duration - 0.05)
    sc, m, t, s, c = ideal["parabolic"]
    ma = _fit_shift(t, cls.batch(t, s, c, **params)["accel"], lambda x: m.at(x)[2], t_max=sc.duration - 0.05)
    tol = lambda d: max(0.0005, 0.15 * abs(d))
    flag = bool(not np.isfinite(ms) or abs(ms - declared) > tol(declared) or
                not np.isfinite(ma) or abs(ma - declared_a) > tol(declared_a))
    return {"declared_s": declared, "accel_declared_s": declared_a, "speed_measured_s": ms,
            "accel_measured_s": ma, "flag": flag}


def evaluate(key, name, motion, t, out, est) -> dict:
    ok = np.isfinite(out["speed"]) & np.isfinite(out["t"]) & (out["t"] >= SETTLE_S)
    te = out["t"][ok]
    declared = float(est.delay_s)
    declared_a = float(getattr(est, "accel_delay_s", est.delay_s))
    _, w, _ = motion.at(te)
    _, _, a = motion.at(te - (declared_a - declared))     # the acceleration describes its own instant
    es = out["speed"][ok] - w
    ea = out["accel"][ok] - a
    ea = ea[np.isfinite(ea)]
    r = {"speed_rmse": _rms(es), "accel_rmse": _rms(ea), "delay_s": declared,
         "bias": float(np.mean(es)) if len(es) else float("nan"),
         "accel_bias": float(np.mean(ea)) if len(ea) else float("nan"), "n": int(ok.sum())}
    if declared_a != declared:
        r["accel_delay_s"] = declared_a
    r["delay_fit_here_s"] = _fit_shift(t, out["speed"], lambda x: motion.at(x)[1]) if name in DELAY_FIT else None
    return r


def run_method(cls, params, t, s, c, stream_limit=None):
    """Batch (accuracy) and timed streaming run of one method; returns (batch rows, us/sample, maxdiff, est).
    ``stream_limit``: stream only the first samples (quick mode), enough for the cost and the agreement check."""
    est = cls(**params)
    out = cls.batch(t, s, c, **params)
    n = len(t) if stream_limit is None else min(len(t), stream_limit)
    t0 = time.perf_counter()
    st = run_streaming(est, t[:n], s[:n], c[:n])
    us = (time.perf_counter() - t0) / n * 1e6
    diff = 0.0
    for k in ("t", "speed", "accel", "radius"):
        a, b = out[k][:n], st[k]
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            diff = float("inf")
            break
        m = np.isfinite(a)
        if m.any():
            diff = max(diff, float(np.max(np.abs(a[m] - b[m]))))
    return out, us, diff, est


# ----------------------------------------------------------------------------- bounds
def bound_of(est, sigma_phi) -> dict:
    """The CRB the estimator's own class attains (see the module docstring); None where it has none."""
    if hasattr(est, "speed_len"):        # polynomial phase fit
        return {"speed_rmse": polyfit_crb(est.speed_len, est.speed_order, est.lag, 1, est.dt, sigma_phi, est.periods),
                "accel_rmse": polyfit_crb(est.accel_len, est.accel_order, getattr(est, "accel_lag", est.lag), 2,
                                          est.dt, sigma_phi, est.periods),
                "kind": "CRB, unbiased for the polynomial phase model over the window at the lag",
                "speed_window_samples": est.speed_len, "speed_order": est.speed_order,
                "accel_window_samples": est.accel_len, "accel_order": est.accel_order,
                "lag_samples": est.lag, "accel_lag_samples": getattr(est, "accel_lag", est.lag)}
    if hasattr(est, "gains"):            # fixed-lag Kalman: Bayesian bound of its prior
        sv, sa = kalman_bcrb(est.q * est.periods ** 2, est.lag_int, est.dt, sigma_phi, est.periods)
        return {"speed_rmse": sv, "accel_rmse": sa,
                "kind": "Bayesian CRB for motions drawn from the white-jerk prior (not a bound for a given motion)",
                "q": est.q, "lag_samples": est.lag_int}
    return None


# ----------------------------------------------------------------------------- lock through the pipeline
def lock_results(methods=LOCK_METHODS, seed: int = 5) -> dict:
    from gateway.config import GatewayConfig, WheelSpec
    from gateway.core import GatewayCore
    from gateway.outputs import decode_outputs
    from gateway.replay import replay_frames
    from gateway.sim import generate_frames
    from gateway.sim.ecu import sensors_for

    sc = make_scenario("lock")
    t_lock = float(sc.lock_time[WHEEL])
    res = {}
    for name, sensors in methods:
        name = name or DEFAULT_SINCOS
        if name not in ESTIMATORS:
            continue
        cfg = GatewayConfig(wheels={WHEEL: WheelSpec(WHEEL, sensors=sensors, estimator=name)})
        frames = generate_frames(sc, sensors_for(cfg), seed=seed)
        core = GatewayCore(cfg)
        outs = []
        t0 = time.perf_counter()
        replay_frames(core, frames, outs.append)
        wall = time.perf_counter() - t0
        d = decode_outputs(outs).get(WHEEL, {})
        lt, locked = d.get("lock_t", np.zeros(0)), d.get("locked", np.zeros(0))
        on = np.nonzero(locked == 1)[0]
        first = float(lt[on[0]]) if len(on) else None
        latency = None if first is None else first - t_lock
        res[name] = {"sensors": sensors, "true_lock_s": t_lock, "first_locked_s": first, "latency_s": latency,
                     "detected": first is not None and latency >= 0.0,
                     "false_lock": first is not None and latency < 0.0,
                     "within_goal": latency is not None and 0.0 <= latency <= GOAL_LOCK_LATENCY,
                     "frames": len(frames), "us_per_frame": wall / max(1, len(frames)) * 1e6}
    return res


# ----------------------------------------------------------------------------- the benchmark
def run(quick: bool = False, include_encoder: bool = True, include_lock: bool = True, keep_series: bool = False):
    sensor = SinCosSensor()
    sigma_phi = phase_noise_sigma(sensor.noise, sensor.amplitude, ADC_LSB)
    methods = method_table()
    results: dict = {"scenarios": {}, "bounds": {}}
    series: dict = {}
    const_data = {}
    default_est = ESTIMATORS[DEFAULT_SINCOS]()
    b_default = bound_of(default_est, sigma_phi)
    ideal = {n: ideal_data(n) for n in ("linear", "parabolic")}
    results["delays"] = {label: measure_delays(ESTIMATORS[reg], params, ideal) for label, (reg, params) in methods.items()}
    for key, name, kwargs in scenario_list(quick):
        sc, motion, t, s, c = sincos_data(key, name, kwargs, sensor)
        if name == "constant":
            # the delay table uses longer records of the same points (the RMSE of a 1-2 s record of a
            # 41-sample fit has a sampling error of ~10 %)
            kw = dict(kwargs, duration=DELAY_TABLE_DURATION[quick])
            const_data[key] = sincos_data(key + "-long", name, kw, sensor)[1:]
        row = {}
        for label, (reg, params) in methods.items():
            cls = ESTIMATORS[reg]
            out, us, diff, est = run_method(cls, params, t, s, c, 2000 if quick else None)
            r = evaluate(key, name, motion, t, out, est)
            dm = results["delays"][label]
            r.update(delay_measured_s=dm["speed_measured_s"], accel_delay_measured_s=dm["accel_measured_s"],
                     delay_flag=dm["flag"], us_per_sample=us, stream_batch_maxdiff=diff)
            row[label] = r
            if keep_series and name in ("linear", "parabolic", "abs"):
                series.setdefault(key, {"t": t, "motion": motion, "sin": s, "cos": c})[label] = out
        results["scenarios"][key] = row
        results["bounds"][key] = dict(b_default, estimator=DEFAULT_SINCOS, delay_s=default_est.delay_s,
                                      sigma_phase_rad=sigma_phi)
    results["delay_table"] = delay_table(const_data, results, sigma_phi, quick)
    results["default_accel"] = default_accel(results)
    if include_lock:
        results["lock"] = lock_results()
    if include_encoder:
        enc = _encoder_module()
        if enc is not None:
            er = enc.encoder_results(quick)
            for scen, rows in er.get("scenarios", {}).items():
                results["scenarios"].setdefault(scen, {}).update(rows)
            if er.get("fig6") is not None:
                results["encoder_fig6"] = er["fig6"]
            results["encoder_settings"] = er.get("settings")
    results["settings"] = {
        "quick": quick, "sample_rate_hz": FS, "wheel": WHEEL, "settle_s": SETTLE_S, "periods": 1,
        "sensor": {"amplitude_v": sensor.amplitude, "noise_v": sensor.noise, "adc_lsb_v": ADC_LSB},
        "sigma_phase_rad": sigma_phi, "default": DEFAULT_SINCOS,
        "delay_table_duration_s": DELAY_TABLE_DURATION[quick],
        "methods": {k: {"estimator": v[0], "params": v[1]} for k, v in methods.items()},
    }
    results["goals"] = check_goals(results)
    return (results, series) if keep_series else results


def delay_table(const_data, results, sigma_phi, quick) -> list[dict]:
    """The default at each delay: worst constant-speed RMSE vs its bound; sg and phase-kf alongside."""
    rows = []
    abs_key = "abs"
    sc_abs = None
    for d in TABLE_DELAYS:
        entry = {"delay_s": d}
        both = ESTIMATORS[DEFAULT_SINCOS].delay_parameters(d, d, FS)   # speed and acceleration at d
        cands = [(DEFAULT_SINCOS, DEFAULT_SINCOS, both), ("sg", "sg", {"side_points": int(round(d * FS))})]
        if "phase-kf" in ESTIMATORS and DEFAULT_SINCOS != "phase-kf":
            cands.append(("phase-kf", "phase-kf", {"delay": d}))
        if "phase-fit" in ESTIMATORS and DEFAULT_SINCOS != "phase-fit":
            cands.append(("phase-fit", "phase-fit", {"delay": d}))
        for label, reg, params in cands:
            cls = ESTIMATORS[reg]
            est = cls(**params)
            sp, ac = [], []
            for key, (motion, t, s, c) in const_data.items():
                r = evaluate(key, "constant", motion, t, cls.batch(t, s, c, **params), est)
                sp.append(r["speed_rmse"])
                ac.append(r["accel_rmse"])
            if sc_abs is None:
                sc_abs = sincos_data(abs_key, "abs", {})
            _, m_abs, t_abs, s_abs, c_abs = sc_abs
            ra = evaluate(abs_key, "abs", m_abs, t_abs, cls.batch(t_abs, s_abs, c_abs, **params), est)
            b = bound_of(est, sigma_phi)
            e = {"speed_rmse_max": max(sp), "speed_rmse_rms": _rms(np.asarray(sp)),
                 "accel_rmse_max": max(ac), "accel_rmse_rms": _rms(np.asarray(ac)),
                 "abs_speed_rmse": ra["speed_rmse"], "abs_accel_rmse": ra["accel_rmse"],
                 "abs_accel_bias": ra["accel_bias"], "delay_s": est.delay_s,
                 "accel_delay_s": float(getattr(est, "accel_delay_s", est.delay_s))}
            if b is not None:
                e.update(speed_bound=b["speed_rmse"], accel_bound=b["accel_rmse"],
                         speed_ratio=max(sp) / b["speed_rmse"], accel_ratio=max(ac) / b["accel_rmse"],
                         bound_kind=b["kind"])
                for k in ("speed_window_samples", "speed_order", "accel_window_samples", "accel_order", "q"):
                    if k in b:
                        e[k] = b[k]
            entry[label] = e
        rows.append(entry)
    return rows


def default_accel(results) -> dict:
    """The default as configured (its own accel-delay) against its acceleration at the speed's delay (the
    gateway before issue 15): worst constant-speed accel RMSE, RMSE and bias on ``abs``, from the runs above."""
    d = DEFAULT_SINCOS
    est = ESTIMATORS[d]()
    consts = {k: v[d] for k, v in results["scenarios"].items() if k.startswith("const-")}
    worst = max(consts.items(), key=lambda kv: kv[1]["accel_rmse"])
    before = next((row[d] for row in results["delay_table"] if abs(row["delay_s"] - est.delay_s) < 1e-12), {})
    ab = results["scenarios"]["abs"][d]
    return {"estimator": d, "delay_s": est.delay_s, "accel_delay_s": float(getattr(est, "accel_delay_s", est.delay_s)),
            "accel_window_s": (getattr(est, "accel_len", 1) - 1) / FS,
            "accel_rmse_max": worst[1]["accel_rmse"], "worst_at": worst[0],
            "accel_bound": results["bounds"][worst[0]]["accel_rmse"], "speed_rmse_max":
            max(r["speed_rmse"] for r in consts.values()),
            "abs_accel_rmse": ab["accel_rmse"], "abs_accel_bias": ab["accel_bias"], "abs_speed_rmse": ab["speed_rmse"],
            "before": {"accel_delay_s": est.delay_s, "accel_rmse_max": before.get("accel_rmse_max"),
                       "abs_accel_rmse": before.get("abs_accel_rmse"), "abs_accel_bias": before.get("abs_accel_bias")}}


def _encoder_module():
    """benchmarks/accuracy_encoder.py if present (written by the tone-wheel work), else None."""
    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    try:
        import accuracy_encoder  # noqa: F401
    except Exception as exc:  # absent or broken: report, do not fail the Sin-Cos benchmark
        print(f"accuracy_encoder not merged: {exc!r}", file=sys.stderr)
        return None
    return accuracy_encoder if hasattr(accuracy_encoder, "encoder_results") else None


# ----------------------------------------------------------------------------- goals
def check_goals(results) -> list[dict]:
    """The issue's acceptance criteria, evaluated on the results (never hard-coded)."""
    d = results["settings"]["default"] if "settings" in results else DEFAULT_SINCOS
    sc = results["scenarios"]
    goals = []
    consts = {k: v[d] for k, v in sc.items() if k.startswith("const-") and d in v}
    delay = next(iter(consts.values()))["delay_s"] if consts else float("nan")
    worst = max(consts.items(), key=lambda kv: kv[1]["speed_rmse"]) if consts else (None, {"speed_rmse": math.nan})
    goals.append({"goal": f"{d} at <= 5 ms: speed RMSE <= {GOAL_SPEED_RMSE} rad/s at every constant-speed point",
                  "passed": bool(delay <= 0.005 + 1e-12 and worst[1]["speed_rmse"] <= GOAL_SPEED_RMSE),
                  "detail": f"delay {1e3 * delay:.2f} ms, worst {worst[1]['speed_rmse']:.4f} rad/s at {worst[0]}"})
    for partner, mine in (("sg", d), ("pll", f"{d}@pll")):
        losses = []
        n = 0
        for key, rows in sc.items():
            if partner not in rows or mine not in rows:
                continue
            n += 1
            a, b = rows[mine], rows[partner]
            if abs(a["delay_s"] - b["delay_s"]) > 1e-9:
                losses.append(f"{key}: delays differ")
            elif not a["speed_rmse"] < b["speed_rmse"]:
                losses.append(f"{key}: {a['speed_rmse']:.3f} vs {b['speed_rmse']:.3f}")
        goals.append({"goal": f"{mine} speed RMSE lower than {partner} on every scenario at equal delay",
                      "passed": n > 0 and not losses,
                      "detail": f"{n} scenarios; " + ("; ".join(losses) if losses else "lower on all")})
    da = results.get("default_accel")
    if da:
        goals.append({"goal": f"{d} acceleration at its default delay: RMSE <= {GOAL_ACCEL_RMSE:g} rad/s^2 at every "
                              "constant-speed point",
                      "passed": bool(da["accel_rmse_max"] <= GOAL_ACCEL_RMSE),
                      "detail": f"accel delay {1e3 * da['accel_delay_s']:g} ms, worst {da['accel_rmse_max']:.2f} "
                                f"rad/s^2 at {da['worst_at']}"})
    bad = []
    for row in results.get("delay_table", []):
        if not any(abs(row["delay_s"] - g) < 1e-12 for g in GOAL_DELAYS):
            continue
        e = row.get(d, {})
        for q in ("speed", "accel"):
            ratio = e.get(f"{q}_ratio", math.nan)
            if not ratio <= GOAL_BOUND_RATIO:
                bad.append(f"{1e3 * row['delay_s']:g} ms {q}: {ratio:.3f}")
    goals.append({"goal": f"{d} within {GOAL_BOUND_RATIO} x the bound at 2, 5, 10, 20 ms (speed and acceleration)",
                  "passed": bool(results.get("delay_table")) and not bad,
                  "detail": "; ".join(bad) if bad else "all ratios <= %.2f" % max(
                      [row[d][f"{q}_ratio"] for row in results.get("delay_table", []) for q in ("speed", "accel")
                       if any(abs(row["delay_s"] - g) < 1e-12 for g in GOAL_DELAYS)]
                      or [math.nan])})
    lock = results.get("lock")
    if lock:
        me, mt = lock.get(d), lock.get("mt")
        goals.append({"goal": f"lock: {d} flags lock within {1e3 * GOAL_LOCK_LATENCY:g} ms of true lock",
                      "passed": bool(me and me["within_goal"]),
                      "detail": "not run" if not me else (
                          f"latency {1e3 * me['latency_s']:.1f} ms" if me["latency_s"] is not None else "never")})
        goals.append({"goal": f"lock: mt does not (within {1e3 * GOAL_LOCK_LATENCY:g} ms)",
                      "passed": bool(mt and not mt["within_goal"]),
                      "detail": "not run" if not mt else (
                          "never flagged" if mt["latency_s"] is None else f"latency {1e3 * mt['latency_s']:.1f} ms")})
    return goals


# ----------------------------------------------------------------------------- report
def _f(x, fmt="{:.3f}"):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return fmt.format(x)


def _ms(x):
    return _f(None if x is None else 1e3 * x, "{:.2f}")


def _sincos_labels(results):
    return list(results["settings"]["methods"])


def _scenario_order(results):
    keys = list(results["scenarios"])
    consts = sorted((k for k in keys if k.startswith("const-")), key=lambda k: float(k[6:]))
    dyn = [k for k in DYNAMIC if k in keys]
    rest = [k for k in keys if k not in consts and k not in dyn]
    return dyn + consts, rest


def markdown(results: dict, json_path: str = "docs/accuracy.json") -> str:
    """docs/accuracy.md, generated from the benchmark's JSON (``--from-json`` regenerates it)."""
    st = results["settings"]
    d = st["default"]
    labels = _sincos_labels(results)
    mine, others = _scenario_order(results)
    L = []
    a = L.append
    a("# Accuracy of the wheel-speed estimators")
    a("")
    a("Generated by `benchmarks/accuracy.py` from its JSON; do not edit by hand. Regenerate with")
    a("")
    a("```")
    a(f".venv/bin/python benchmarks/accuracy.py {'--quick ' if st['quick'] else ''}--json {json_path} "
      "--md docs/accuracy.md --img docs/img")
    a(f".venv/bin/python benchmarks/accuracy.py --from-json {json_path} --md docs/accuracy.md   # tables only")
    a("```")
    a("")
    a(f"Run: {'quick' if st['quick'] else 'full'}; Sin-Cos sampled at {st['sample_rate_hz']:g} Hz by "
      f"`SinCosSensor.sample` (A = {st['sensor']['amplitude_v']} V, noise {1e3 * st['sensor']['noise_v']:g} mV, "
      f"ADC step {1e3 * st['sensor']['adc_lsb_v']:g} mV, P = {st['periods']}), wheel {st['wheel']}; phase noise "
      f"sigma_phi = sqrt(sigma^2 + LSB^2/12)/A = {st['sigma_phase_rad'] * 1e3:.4f} mrad. RMSE against "
      f"`scenario.wheels[W].at(Estimate.t)` (i.e. after the declared delay), outputs describing t < "
      f"{st['settle_s']:g} s excluded for every method. Default Sin-Cos estimator: **`{d}`**.")
    a("")
    a("## Goals")
    a("")
    a("| goal | result | detail |")
    a("|---|---|---|")
    for g in results.get("goals", []):
        a(f"| {g['goal']} | {'**met**' if g['passed'] else '**NOT MET**'} | {g['detail']} |")
    a("")
    a("## Methods")
    a("")
    a("- `sg` - the paper's real-time Savitzky-Golay Sin-Cos method (eqs. 7-11): cubic fits of sine and cosine "
      "over 2S+1 = 11 samples, evaluated at the centre, 5 ms. Bends at speed (a cubic cannot follow a sinusoid "
      "over omega * 10 ms of arc).")
    a("- `sg-offline` - the paper's post-processing reference, 15 side points, zero delay offline "
      "(`SavitzkyGolayOffline.offline`); its streaming form emits each value 15 samples late. With a 31-sample "
      "window it bends from about 50 rad/s on.")
    a("- `pll` - the dual PLL of Fig. 8 with the published gains (Kp1 = 60, Ki1 = 0.1, Kp2 = 400, Ki2 = 0.1, "
      "tau = 5 ms), reconstructed: phase detector y cos(th) - x sin(th) in volts (not normalised, so the loop "
      "gain is Kp1 A = 270 1/s), PI, integrator; second loop PI -> first-order low-pass (inside the loop) -> "
      "integrator; forward-Euler integrators, ZOH low-pass. Declared delays from the linearised discrete loops "
      "(speed 3.2 ms, acceleration 5.2 ms); it can only follow |omega| P < Kp1 A = 270 rad/s, so it slips cycles at "
      "300 and 400 rad/s.")
    a(f"- `phase-fit` (default) - least-squares polynomial fit of the *unwrapped electrical phase* (atan2 with "
      "speed-aided unwrapping), from one ring of phases in one pass: speed (order 2 over max(2 d, 10 ms)) evaluated "
      "at its delay d (`delay`, default 5 ms) before the newest sample, acceleration (order 3 over max(2 d_a, d_a + "
      "11 ms)) at its own delay d_a (`accel-delay`, default 15 ms). Attains the CRB of its windows; no dependence "
      "on speed.")
    a("- `phase-kf` - fixed-lag Kalman smoother of the unwrapped phase, white-jerk model (q = 1e7 rad^2/s^5), "
      "lag d. A model-based alternative: an infinite, exponentially fading memory instead of a window.")
    a("- `X@pll` - the same method with its delay set to the PLL's declared speed delay.")
    a("")
    kf_vs = [(r["phase-kf"]["speed_rmse"] / r[d]["speed_rmse"]) for k, r in results["scenarios"].items()
             if "phase-kf" in r and d in r and d != "phase-kf"]
    kf_note = "" if not kf_vs else (
        f"although the Kalman smoother has the lower speed RMSE at 5 ms on {sum(v < 1 for v in kf_vs)} of "
        f"{len(kf_vs)} scenarios here (its RMSE is {min(kf_vs):.2f} .. {max(kf_vs):.2f} x the default's): ")
    a(f"Why `{d}` is the default and not `phase-kf`, {kf_note}the smoother's advantage "
      "rests on a motion prior (q) tuned on the same ABS manoeuvre it is judged on, it keeps that prior at every "
      "delay (so a longer delay budget buys it little, see the delay table) and its only bound is a Bayesian one "
      "for motions drawn from that prior; `phase-fit` has finite memory (an acceleration step or a restart is "
      "forgotten after one window), exact unbiasedness for constant acceleration at any lag and a bound it "
      "provably attains. `estimator = phase-kf` selects the smoother per wheel.")
    a("")
    a("## Speed RMSE [rad/s] per scenario (Sin-Cos methods)")
    a("")
    a("Declared delay in the header. `X@pll` = method X re-tuned to the PLL's declared delay (equal-delay "
      "comparison with `pll`); `sg-offline` is the paper's zero-delay post-processing reference, whose streaming "
      "form is necessarily 15 ms late.")
    a("")
    any_row = results["scenarios"][mine[0]]
    a("| scenario | " + " | ".join(f"{m} ({_ms(any_row[m]['delay_s'])} ms)" for m in labels) + " |")
    a("|---|" + "---|" * len(labels))
    for k in mine:
        row = results["scenarios"][k]
        best = min((row[m]["speed_rmse"] for m in labels if m in row), default=None)
        cells = []
        for m in labels:
            v = row.get(m, {}).get("speed_rmse")
            s = _f(v, "{:.3f}" if v is None or v < 100 else "{:.0f}")
            cells.append(f"**{s}**" if v == best else s)
        a(f"| {k} | " + " | ".join(cells) + " |")
    a("")
    a("## Acceleration RMSE [rad/s^2] per scenario (Sin-Cos methods)")
    a("")
    a("Against the truth at the instant the acceleration describes (its own declared delay: "
      + ", ".join(f"{m} {_ms(results.get('delays', {}).get(m, {}).get('accel_declared_s'))} ms" for m in labels)
      + ").")
    a("")
    a("| scenario | " + " | ".join(labels) + " |")
    a("|---|" + "---|" * len(labels))
    for k in mine:
        row = results["scenarios"][k]
        a(f"| {k} | " + " | ".join(_f(row.get(m, {}).get("accel_rmse"), "{:.1f}") for m in labels) + " |")
    a("")
    a("## Speed bias [rad/s] (mean error, same samples)")
    a("")
    a("| scenario | " + " | ".join(labels) + " |")
    a("|---|" + "---|" * len(labels))
    for k in mine:
        row = results["scenarios"][k]
        a(f"| {k} | " + " | ".join(_f(row.get(m, {}).get("bias"), "{:+.3f}") for m in labels) + " |")
    a("")
    b = results["bounds"][mine[0]]
    a("## Bound")
    a("")
    a(f"`bounds[SCENARIO]` is the Cramer-Rao bound of the default's own estimator class: unbiased estimators of "
      f"the 1st (2nd) time derivative of a polynomial phase model of order {b.get('speed_order')} "
      f"({b.get('accel_order')}) over the default's window of {b.get('speed_window_samples')} "
      f"({b.get('accel_window_samples')}) samples, evaluated at its lag of {_f(b.get('lag_samples'), '{:g}')} "
      f"({_f(b.get('accel_lag_samples', b.get('lag_samples')), '{:g}')}) "
      f"samples, white phase noise sigma_phi. The least-squares fit attains it, so the ratio RMSE/bound measures "
      f"implementation loss (atan2 at finite SNR, non-white quantisation, unwrapping) at constant speed and the "
      f"model bias on manoeuvres. Speed {b['speed_rmse']:.4f} rad/s, acceleration {b['accel_rmse']:.2f} rad/s^2 "
      f"(the same for every scenario: it depends on noise, window and lag only). It is not a bound for estimators "
      f"with longer memory or a motion prior (e.g. `phase-kf`, whose Bayesian bound is in the delay table).")
    a("")
    a("## Delay / accuracy")
    a("")
    a("Worst constant-speed RMSE over the constant-speed points (0.1 .. 400 rad/s), the default re-tuned to each "
      "delay with its default windows, against the bound of the same window and lag; `sg` with S = delay * fs side "
      "points (cubic) and the fixed-lag Kalman smoother at the same delays for comparison; `abs` = the paper's ABS "
      "manoeuvre at that delay.")
    a("")
    a(f"| delay | {d} speed | bound | ratio | {d} accel | bound | ratio | {d} abs speed / accel | windows (speed, accel)"
      " | sg speed | sg accel | sg abs speed | other speed / accel | other abs speed |")
    a("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for row in results.get("delay_table", []):
        e = row[d]
        sg = row.get("sg", {})
        other_name = next((k for k in row if k not in ("delay_s", d, "sg")), None)
        o = row.get(other_name, {}) if other_name else {}
        other = "-" if not o else (f"{other_name}: {_f(o['speed_rmse_max'])} / {_f(o['accel_rmse_max'], '{:.1f}')}"
                                   + (f" (Bayesian bound {_f(o.get('speed_bound'))} / "
                                      f"{_f(o.get('accel_bound'), '{:.1f}')})" if o.get("speed_bound") else ""))
        a(f"| {1e3 * row['delay_s']:g} ms | {_f(e['speed_rmse_max'], '{:.4f}')} | {_f(e.get('speed_bound'), '{:.4f}')}"
          f" | {_f(e.get('speed_ratio'), '{:.2f}')} | {_f(e['accel_rmse_max'], '{:.1f}')} | "
          f"{_f(e.get('accel_bound'), '{:.1f}')} | {_f(e.get('accel_ratio'), '{:.2f}')} | "
          f"{_f(e['abs_speed_rmse'])} / {_f(e['abs_accel_rmse'], '{:.0f}')} | "
          f"{e.get('speed_window_samples', '-')}/{e.get('speed_order', '-')}, "
          f"{e.get('accel_window_samples', '-')}/{e.get('accel_order', '-')} | "
          f"{_f(sg.get('speed_rmse_max'))} | {_f(sg.get('accel_rmse_max'), '{:.0f}')} | {_f(sg.get('abs_speed_rmse'))}"
          f" | {other} | {_f(o.get('abs_speed_rmse'))} |")
    a("")
    a(f"Windows are `samples/order`. Each constant-speed point is a {results['settings'].get('delay_table_duration_s', '?')} s "
      "record; the worst of the points is compared with the bound, so ratios scatter a few % above 1 by sampling "
      "error alone (the RMSE of a finite record of correlated errors). `phase-kf` keeps its prior (q) at every delay; "
      "its Bayesian bound is for motions drawn from that prior, not for constant speed, where it does better.")
    a("")
    choose_delays_section(a, results)
    a("## Declared and measured delays")
    a("")
    a("Measured = the time shift minimising the squared error against the truth: speed on the `linear` ramp and "
      "acceleration on the `parabolic` braking (a ramp in acceleration), both with ideal noise-free A sin / A cos "
      "samples so the measurement is not noise-limited; also the speed fit on each noisy manoeuvre "
      "(`delay_fit_here_s`). Flag = a noise-free measurement differs from the declared delay by more than "
      "max(0.5 ms, 15 %).")
    a("")
    a("| method | declared speed [ms] | measured (ramp) | noisy linear | noisy parabolic | noisy abs | noisy lock | "
      "declared accel [ms] | measured accel (ramp) | flag |")
    a("|---|---|---|---|---|---|---|---|---|---|")
    sc = results["scenarios"]
    for m in labels:
        dm = results.get("delays", {}).get(m, {})
        a(f"| {m} | {_ms(dm.get('declared_s'))} | {_ms(dm.get('speed_measured_s'))} | " +
          " | ".join(_ms(sc[k][m].get("delay_fit_here_s")) if k in sc else "-"
                     for k in ("linear", "parabolic", "abs", "lock")) +
          f" | {_ms(dm.get('accel_declared_s'))} | {_ms(dm.get('accel_measured_s'))} | "
          f"{'**yes**' if dm.get('flag') else 'no'} |")
    a("")
    notes = {
        "sg": "`sg` acceleration: eq. 8 on cubic fits of the sinusoids has a speed-dependent bias (a few rad/s^2 "
              "on this braking); the time shift that best absorbs it is not its time stamp, which is right "
              "(its speed delay measures 5.0 ms).",
        "sg-offline": "`sg-offline`: the 31-sample cubic bends at speed (bias +0.8 rad/s at 100 rad/s), which "
                      "reads as extra delay on the ramp; the acceleration bias is not explained by any shift "
                      "(\"-\": the fit ran to the end of its search range).",
        "pll": "`pll`: the sin() phase detector lowers the loop gain as the tracking error grows, so the delay "
               "grows with speed (3.2 ms linearised).",
        "phase-kf": "`phase-kf` acceleration: the white-jerk model lags a constant jerk (constant error, here "
                    "0.07 rad/s^2 at -200 rad/s^3), which reads as a fraction of a millisecond.",
        "phase-kf@pll": "`phase-kf@pll`: a fractional lag propagates the speed but not the acceleration (the model "
                        "has no jerk state): its acceleration describes the next whole lag (4 ms), and the "
                        "white-jerk model lags a constant jerk by a further fraction of a millisecond.",
    }
    shown = [notes[m] for m in labels if m in notes and results.get("delays", {}).get(m, {}).get("flag")]
    if shown:
        a("Known causes of the flags: " + " ".join(shown))
        a("")
    lock = results.get("lock")
    if lock:
        a("## Lock detection through the pipeline")
        a("")
        a(f"`lock` scenario, front-left wheel decelerating at 400 rad/s^2 to a stop at "
          f"{next(iter(lock.values()))['true_lock_s']:.3f} s while the vehicle moves; `GatewayCore` + `replay_frames` "
          "on `generate_frames` (CAN frames, ECU clocks, VEHICLE_REF), default lock thresholds (0.3 m/s at R = "
          "0.30 m = 1 rad/s). Latency = first WHEEL_LOCK_FL with Locked = 1 minus the true lock time.")
        a("")
        a("| method | sensors | detected | latency [ms] | within 20 ms | false lock before | us per frame (pipeline) |")
        a("|---|---|---|---|---|---|---|")
        for m, r in lock.items():
            a(f"| {m} | {r['sensors']} | {'yes' if r['detected'] else 'no'} | {_ms(r['latency_s'])} | "
              f"{'yes' if r['within_goal'] else 'no'} | {'yes' if r['false_lock'] else 'no'} | "
              f"{r['us_per_frame']:.0f} |")
        a("")
    a("## Cost")
    a("")
    a("Streaming wall time per sample (median over the scenarios, same run; Python on a shared 2-core machine: "
      "compare ratios). `stream_batch_maxdiff` = largest |batch - streaming| seen.")
    a("")
    a("| method | us/sample | stream_batch_maxdiff |")
    a("|---|---|---|")
    for m in labels:
        us = [sc[k][m]["us_per_sample"] for k in mine if m in sc[k]]
        md = max(sc[k][m]["stream_batch_maxdiff"] for k in mine if m in sc[k])
        a(f"| {m} | {np.median(us):.1f} | {md:.1e} |")
    a("")
    if others:
        enc_labels = []
        for k in others + mine:
            for m in sc[k]:
                if m not in enc_labels and m not in labels:
                    enc_labels.append(m)
        a("## Tone-wheel methods (merged from `benchmarks/accuracy_encoder.py`)")
        a("")
        a("Their own metrics (see that module): speed RMSE [rad/s] / acceleration RMSE [rad/s^2] at the declared "
          "instant; tone wheels measure speed magnitude.")
        a("")
        a("| scenario | " + " | ".join(enc_labels) + " |")
        a("|---|" + "---|" * len(enc_labels))
        for k in others + [k for k in mine if any(m in sc[k] for m in enc_labels)]:
            a(f"| {k} | " + " | ".join(
                "-" if m not in sc[k] else f"{_f(sc[k][m]['speed_rmse'])} / {_f(sc[k][m]['accel_rmse'], '{:.0f}')}"
                for m in enc_labels) + " |")
        a("")
    a("## Figures")
    a("")
    a("Redraws of the paper's comparison figures from our simulator (values plotted at the time they are output, "
      "so delays show; `mt` from the 48-ppr tone wheel, 5 ms ENC frames, 100 Hz calculation):")
    a("")
    a("- Fig. 7, linear braking omega = 100 - 100 t: ![fig7](img/fig7_linear.png)")
    a("- Fig. 9, parabolic braking omega = 100 - 100 t^2, incl. the zero-delay offline S-G: "
      "![fig9](img/fig9_parabolic.png)")
    a("- Fig. 10, ABS manoeuvre, speed and acceleration (S-G acceleration with 6 side points as in the paper): "
      "![fig10](img/fig10_abs.png)")
    a("- Delay / accuracy of the default against the bound: ![delay](img/delay_accuracy.png)")
    if results.get("encoder_fig6") is not None:
        a("- Aguado-Rojas et al. 2020 Fig. 6 (tone wheel, from the encoder benchmark): "
          "![fig6](img/encoder_fig6.png)")
    a("")
    return "\n".join(L)


def choose_delays_section(a, results) -> None:
    """The user's trade-off (``delay``, ``accel-delay`` per wheel) and the accel-delay default, from the numbers."""
    d = results["settings"]["default"]
    rows = results.get("delay_table", [])
    da = results.get("default_accel")
    if not rows or not da:
        return
    a("## Choosing the delays: `delay` and `accel-delay`")
    a("")
    a(f"Each wheel's `delay` (speed) and `accel-delay` (acceleration) are the user's choice (`--wheel "
      f"FL:delay=10ms,accel-delay=20ms`, or `[wheels.FL]`); {d} fits both from the same phases in one pass, each "
      f"over its own window. {d} with both delays at each value (worst of the constant-speed points, 6 mV on 4.5 V; "
      "bound = Cramer-Rao bound of that window and lag; `abs` = the paper's ABS manoeuvre, acceleration steps of "
      "about 2000 rad/s^2, where a longer window smooths the steps: bias = mean error):")
    a("")
    a("| delay | speed RMSE [rad/s] | bound | accel RMSE [rad/s^2] | bound | abs speed RMSE | abs accel RMSE | "
      "abs accel bias |")
    a("|---|---|---|---|---|---|---|---|")
    for row in rows:
        e = row[d]
        a(f"| {1e3 * row['delay_s']:g} ms | {_f(e['speed_rmse_max'], '{:.4f}')} | {_f(e.get('speed_bound'), '{:.4f}')}"
          f" | {_f(e['accel_rmse_max'], '{:.2f}')} | {_f(e.get('accel_bound'), '{:.2f}')} | "
          f"{_f(e['abs_speed_rmse'])} | {_f(e['abs_accel_rmse'], '{:.0f}')} | {_f(e.get('abs_accel_bias'), '{:+.1f}')} |")
    a("")
    b = da["before"]
    ok = da["accel_rmse_max"] <= GOAL_ACCEL_RMSE
    shorter = [row for row in rows if row["delay_s"] < da["accel_delay_s"] - 1e-12]
    why_not_shorter = (f"; the next shorter delay in the table, {1e3 * shorter[-1]['delay_s']:g} ms, gives "
                       f"{shorter[-1][d]['accel_rmse_max']:.1f}" if shorter else "")
    best_abs = min(rows, key=lambda r: r[d]["abs_speed_rmse"])
    a(f"**Default `accel-delay` = {1e3 * da['accel_delay_s']:g} ms.** A braking controller's wheel-deceleration "
      f"threshold (about -50 rad/s^2 for a 0.30 m wheel at -1.6 g) needs an acceleration whose noise is a small part "
      f"of it: the goal is at most {GOAL_ACCEL_RMSE:g} rad/s^2 RMS at constant speed. Measured at the default: "
      f"{da['accel_rmse_max']:.2f} rad/s^2 at worst ({da['worst_at']}; bound {da['accel_bound']:.2f})"
      f"{why_not_shorter}; {'goal met' if ok else '**goal NOT met**'}: the shortest delay of the table that meets "
      f"it, with room for the sampling error of a finite record. Its price on the ABS manoeuvre: acceleration RMSE "
      f"{da['abs_accel_rmse']:.0f} rad/s^2 and bias (mean error) {da['abs_accel_bias']:+.1f} rad/s^2 - the RMSE is "
      f"each 2000 rad/s^2 step spread over the {1e3 * da['accel_window_s']:g} ms window, on both sides of the "
      f"step in turn, so it does not add up to a bias; the estimate has settled on a step's new level "
      f"{1e3 * da['accel_window_s']:g} ms after the step. Before (acceleration at the speed's "
      f"{1e3 * b['accel_delay_s']:g} ms): {_f(b.get('accel_rmse_max'), '{:.1f}')} rad/s^2 at constant speed, "
      f"{_f(b.get('abs_accel_rmse'), '{:.0f}')} on `abs` (bias {_f(b.get('abs_accel_bias'), '{:+.1f}')}).")
    a("")
    a(f"**Speed `delay` stays {1e3 * da['delay_s']:g} ms**: its noise, {da['speed_rmse_max']:.3f} rad/s at worst, "
      f"meets its goal, and on the ABS manoeuvre the table's lowest speed RMSE is at "
      f"{1e3 * best_abs['delay_s']:g} ms ({best_abs[d]['abs_speed_rmse']:.3f} rad/s; a shorter delay lets more noise "
      "through, a longer one lags the steps). Longer delays are quieter and slower: doubling a fit's window divides "
      "its acceleration noise by about 5.7 (2^2.5) and its speed noise by about 2.8 (2^1.5).")
    a("")


# ----------------------------------------------------------------------------- figures
def plots(results, series, img_dir: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img_dir.mkdir(parents=True, exist_ok=True)
    d = results["settings"]["default"]
    written = []
    colors = {"truth": "k", "sg": "tab:orange", "sg-offline": "tab:purple", "pll": "tab:green", d: "tab:blue",
              "mt": "tab:red", "m": "tab:olive", "t": "tab:cyan", "dlmt": "tab:brown"}

    def enc_runs(key, names):
        out = {}
        s = series[key]
        motion = s["motion"]
        dur = float(s["t"][-1]) + 1e-3
        cols = encoder_columns(motion, dur)
        for n in names:
            if n in ESTIMATORS and ESTIMATORS[n].sensor == "encoder":
                o = ESTIMATORS[n].batch(*cols, ppr=48)
                out[n] = (cols[2], o)
        return out

    def speed_panel(ax, key, labels, enc, accel=False, sg_accel6=False):
        s = series[key]
        t = s["t"]
        _, w, al = s["motion"].at(t)
        ax.plot(t, al if accel else w, color="k", lw=1.4, label="truth")
        for m in labels:
            if m not in s:
                continue
            o = s[m]
            ax.plot(t, o["accel" if accel else "speed"], color=colors.get(m), lw=0.9,
                    label=f"{m} (delay {1e3 * results['scenarios'][key][m]['delay_s']:.1f} ms)")
        for n, (ft, o) in enc.items():
            ok = np.isfinite(o["speed"])
            ax.step(ft[ok], (o["accel"] if accel else o["speed"])[ok], where="post", color=colors.get(n), lw=0.9,
                    label=f"{n} (tone wheel, 100 Hz)")
        if sg_accel6:
            o6 = ESTIMATORS["sg"].batch(t, s["sin"], s["cos"], side_points=6)
            ax.plot(t, o6["accel"], color="tab:orange", lw=0.6, ls="--", label="sg, 6 side points (paper's Fig. 10)")

    # Fig. 7: linear
    if "linear" in series:
        enc = enc_runs("linear", ("m", "t", "mt", "dlmt"))
        fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
        speed_panel(ax[0], "linear", ("sg", "pll", d), enc)
        ax[0].set_ylabel("speed [rad/s]")
        ax[0].set_title("Linear braking, omega = 100 - 100 t (cf. Alcazar Vargas et al. 2021, Fig. 7)")
        ax[0].legend(fontsize=7, loc="upper right")
        s = series["linear"]
        for m in ("sg", "pll", d):
            o = s[m]
            ax[1].plot(s["t"], o["speed"] - s["motion"].at(o["t"])[1], color=colors.get(m), lw=0.7,
                       label=f"{m} error at declared instant")
        for n, (ft, o) in enc.items():
            ok = np.isfinite(o["speed"])
            ax[1].plot(ft[ok], o["speed"][ok] - np.abs(s["motion"].at(o["t"][ok])[1]), color=colors.get(n), lw=0.7,
                       label=f"{n} error")
        ax[1].set_ylim(-3, 3)
        ax[1].set_ylabel("error [rad/s]")
        ax[1].set_xlabel("t [s]")
        ax[1].legend(fontsize=7, ncol=2)
        for x in ax:
            x.grid(alpha=0.3)
        fig.tight_layout()
        p = img_dir / "fig7_linear.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    # Fig. 9: parabolic, with the zero-delay offline S-G
    if "parabolic" in series:
        enc = enc_runs("parabolic", ("mt",))
        s = series["parabolic"]
        off = ESTIMATORS["sg-offline"].offline(s["t"], s["sin"], s["cos"])
        fig, ax = plt.subplots(2, 1, figsize=(10, 7), sharex=False)
        for a_, (lo, hi) in zip(ax, ((0.0, 1.0), (0.60, 0.70))):
            speed_panel(a_, "parabolic", ("pll", "sg", d), enc)
            a_.plot(off["t"], off["speed"], color="tab:purple", lw=0.9, ls="--",
                    label="sg-offline, 15 side points, convolution (zero delay)")
            a_.set_xlim(lo, hi)
            a_.set_ylabel("speed [rad/s]")
            a_.grid(alpha=0.3)
        _, w, _ = s["motion"].at(np.array([0.60, 0.70]))
        ax[1].set_ylim(w[1] - 3, w[0] + 3)
        ax[0].set_title("Parabolic braking, omega = 100 - 100 t^2 (cf. Fig. 9); bottom: zoom")
        ax[0].legend(fontsize=7, loc="lower left")
        ax[1].set_xlabel("t [s]")
        fig.tight_layout()
        p = img_dir / "fig9_parabolic.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    # Fig. 10: ABS manoeuvre, speed and acceleration
    if "abs" in series:
        enc = enc_runs("abs", ("mt",))
        fig, ax = plt.subplots(3, 1, figsize=(10, 10), sharex=True)
        speed_panel(ax[0], "abs", ("pll", "sg", d), enc)
        ax[0].set_ylabel("speed [rad/s]")
        ax[0].set_title("ABS braking, A = 4.5 V, noise 6 mV (cf. Fig. 10)")
        ax[0].legend(fontsize=7, loc="upper right")
        speed_panel(ax[1], "abs", ("pll", d), enc, accel=True, sg_accel6=True)
        ax[1].set_ylabel("acceleration [rad/s$^2$]")
        ax[1].set_ylim(-1500, 2500)
        ax[1].legend(fontsize=7, loc="upper right")
        speed_panel(ax[2], "abs", ("pll", "sg", d), enc)
        ax[2].set_xlim(1.3, 1.7)
        ax[2].set_ylim(10, 80)
        ax[2].set_ylabel("speed [rad/s] (zoom)")
        ax[2].set_xlabel("t [s]")
        for x in ax:
            x.grid(alpha=0.3)
        ax[2].set_xlim(1.3, 1.7)
        fig.tight_layout()
        p = img_dir / "fig10_abs.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    # Delay / accuracy with the bound on a fine grid of delays
    rows = results.get("delay_table", [])
    if rows:
        sigma = results["settings"]["sigma_phase_rad"]
        cls = ESTIMATORS[d]
        grid = np.geomspace(0.0015, 0.055, 60)
        bv, ba = [], []
        for g in grid:
            b = bound_of(cls(**cls.delay_parameters(float(g), float(g), FS)), sigma)
            bv.append(b["speed_rmse"] if b else np.nan)
            ba.append(b["accel_rmse"] if b else np.nan)
        fig, ax = plt.subplots(1, 2, figsize=(11, 4.5))
        for i, q in enumerate(("speed", "accel")):
            ax[i].semilogy(1e3 * grid, bv if q == "speed" else ba, color="k", lw=1, label=f"bound ({d} window/lag)")
            x = [1e3 * r["delay_s"] for r in rows]
            ax[i].semilogy(x, [r[d][f"{q}_rmse_max"] for r in rows], "o-", color="tab:blue", label=f"{d} (worst const.)")
            ax[i].semilogy(x, [r[d][f"abs_{q}_rmse"] for r in rows], "o--", color="tab:blue", alpha=0.5,
                           label=f"{d} on abs")
            ax[i].semilogy(x, [r["sg"][f"{q}_rmse_max"] for r in rows], "s-", color="tab:orange",
                           label="sg, S = delay fs (worst const.)")
            for other in [k for k in rows[0] if k not in ("delay_s", d, "sg")]:
                ax[i].semilogy(x, [r[other][f"{q}_rmse_max"] for r in rows], "^-", color="tab:green",
                               label=f"{other} (worst const.)")
            ax[i].set_xlabel("delay [ms]")
            ax[i].set_ylabel("speed RMSE [rad/s]" if q == "speed" else "acceleration RMSE [rad/s$^2$]")
            ax[i].grid(alpha=0.3, which="both")
            ax[i].legend(fontsize=7)
        fig.suptitle("Delay / accuracy at 1 kHz, 6 mV on 4.5 V")
        fig.tight_layout()
        p = img_dir / "delay_accuracy.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    if results.get("encoder_fig6") is not None:
        enc = _encoder_module()
        if enc is not None and hasattr(enc, "plot_fig6"):
            try:
                p = img_dir / "encoder_fig6.png"
                enc.plot_fig6(results["encoder_fig6"], p)
                written.append(p)
            except Exception as exc:   # their plot, their data: report and go on
                print(f"encoder Fig. 6 not drawn: {exc!r}", file=sys.stderr)
    return written


# ----------------------------------------------------------------------------- CLI
def _clean(o):
    """JSON-safe: numpy scalars to Python, NaN/inf to null."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return [_clean(v) for v in o.tolist()]
    if isinstance(o, (np.floating, float)):
        f = float(o)
        return f if math.isfinite(f) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def print_summary(results) -> None:
    d = results["settings"]["default"]
    labels = _sincos_labels(results)
    mine, _ = _scenario_order(results)
    print("speed RMSE [rad/s]      " + " ".join(f"{m:>16s}" for m in labels))
    for k in mine:
        row = results["scenarios"][k]
        print(f"{k:22s} " + " ".join(f"{row[m]['speed_rmse']:16.4f}" for m in labels))
    print(f"delay table ({d}):")
    for r in results["delay_table"]:
        e = r[d]
        print(f"  {1e3 * r['delay_s']:4.0f} ms speed {e['speed_rmse_max']:.4f} / bound {e['speed_bound']:.4f} "
              f"= {e['speed_ratio']:.2f}; accel {e['accel_rmse_max']:.1f} / {e['accel_bound']:.1f} "
              f"= {e['accel_ratio']:.2f}")
    for m, r in results.get("lock", {}).items():
        print(f"lock {m:10s} detected={r['detected']} latency={_ms(r['latency_s'])} ms")
    for g in results["goals"]:
        print(("MET     " if g["passed"] else "NOT MET ") + g["goal"] + " - " + g["detail"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer and shorter constant-speed points")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--md", metavar="PATH", help="write the Markdown report (e.g. docs/accuracy.md)")
    ap.add_argument("--img", metavar="DIR", help="write the PNG figures (e.g. docs/img)")
    ap.add_argument("--from-json", metavar="PATH", help="no run: regenerate --md from an earlier --json")
    ap.add_argument("--no-encoder", action="store_true", help="do not merge benchmarks/accuracy_encoder.py")
    ap.add_argument("--no-lock", action="store_true", help="skip the pipeline lock runs")
    args = ap.parse_args(argv)
    if args.from_json:
        results = json.loads(Path(args.from_json).read_text())
        if args.md:
            Path(args.md).write_text(markdown(results, args.from_json))
        return 0
    if not args.json:
        ap.error("--json PATH is required (or --from-json)")
    t0 = time.perf_counter()
    out = run(quick=args.quick, include_encoder=not args.no_encoder, include_lock=not args.no_lock,
              keep_series=bool(args.img))
    results, series = out if isinstance(out, tuple) else (out, {})
    results["settings"]["wall_s"] = time.perf_counter() - t0
    # the Fig. 6 arrays (several MB) are drawn, not stored
    clean = _clean({k: v for k, v in results.items() if k != "encoder_fig6"})
    if "encoder_fig6" in results:
        clean["encoder_fig6"] = "drawn to <img>/encoder_fig6.png; arrays not stored"
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(clean, indent=1))
    if args.img:
        for p in plots(results, series, Path(args.img)):
            print(f"wrote {p}")
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(markdown(clean, args.json))
    print_summary(results)
    return 0 if all(g["passed"] for g in results["goals"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
