"""Accuracy and cost of the tone-wheel estimators against the simulator's truth.

    .venv/bin/python benchmarks/accuracy_encoder.py [--quick] [--json PATH] [--plot PNG]

``encoder_results(quick)`` returns::

    {"scenarios": {SCENARIO: {METHOD: {"speed_rmse", "accel_rmse", "delay_s", "bias", "us_per_sample", ...}}},
     "fig6": {...arrays for a redraw of Aguado-Rojas et al. 2020 Fig. 6...},
     "variants": {...tsa-nrls with the literal n-event window (full run only)...},
     "settings": {...}}

Frames are made by the simulated ECU itself (``gateway.sim.ecu._encoder_frames``:
random ECU clock offset, random power-up edge count, 1 us ticks, 24-bit/16-bit
wrap) and decoded by the gateway's codec (``gateway.codec.InputDecoder``), so the
estimators see exactly the (edge count, last edge time, frame time) the gateway's
pipeline passes them.

Metrics, per scenario and method (outputs from the first estimate on):

speed_rmse, accel_rmse  RMS of value - truth, the truth taken at the instant each output
                        declares (``Estimate.t``, i.e. shifted by the method's declared
                        delay; ECU clock mapped to true time), over every output (stale
                        holds included; m/t/mt/dlmt give one per calculation, none between)
                        after ``converge_s`` (enc60 scenarios: the
                        first 3 s, while tsa-nrls converges; others: none).
                        ``*_all``: the same over the whole record.
bias                    mean speed error (same samples as speed_rmse).
delay_s                 median of frame_time - Estimate.t over fresh outputs: how old
                        the value is when the frame that produced it is received.
lag_fit_s               the lag that minimises the speed RMSE against the truth at
                        frame_time - lag (independent check of the declared delay;
                        only where the speed varies, NaN at constant speed).
speed_rmse_at_frame     value vs truth at the frame time (what a consumer that ignores
                        ``Estimate.t`` gets: includes every delay).
us_per_sample           wall time of the streaming run / frames, same run (each frame from
                        Python through the class into its njit kernel; depends on the machine
                        and its load).

Scenarios
---------
enc60-constant  Aguado-Rojas et al.'s bench: 60-ppr encoder at 1020 rpm (106.8 rad/s).
enc60-varying   the same encoder, a time-varying speed like their Fig. 6: 3 s at 1020 rpm,
                then ramps at -/+30 rad/s^2 between 106.8 and 66.8 rad/s with plateaus
                (acceleration blended over 0.2 s), i.e. intervals of constant speed and
                of constant acceleration.
    Imperfections of both (sizes from the paper's sec. III): random tooth-edge errors
    0.02 cycles RMS (transition noise is 0.002-0.05 cycles [22]) and a once-per-revolution
    eccentricity of 0.005 rad (0.25 mm on a 50 mm code-track radius, the top of the
    0.05-0.25 mm of [23]): an exact derivative of the measured angle would carry 0.53 rad/s
    and 57 rad/s^2 of once-per-revolution ripple at 1020 rpm.
linear, abs, crawl  Alcazar Vargas et al.'s braking cases with the default ideal 48-ppr
                wheel (``gateway/sim/scenarios.py``), front-left wheel, for m, t, mt, dlmt, tsa.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import can  # noqa: E402

from gateway.codec import EncoderFrame, InputDecoder, load_dbc  # noqa: E402
from gateway.estimators import ESTIMATORS, run_streaming  # noqa: E402
from gateway.sim.ecu import BUS_LATENCY, _encoder_frames  # noqa: E402
from gateway.sim.scenarios import FINE_RATE, WheelMotion, make_scenario  # noqa: E402
from gateway.sim.sensors import ToneWheel  # noqa: E402

RPM1020 = 1020.0 * 2.0 * math.pi / 60.0      # 106.81 rad/s
ENC60 = dict(ppr=60, pitch_error=0.02, eccentricity=0.005, seed=7)
CONVERGE_S = 3.0
ENC60_METHODS = ("tsa", "tsa-nrls", "notch")
CLASSIC_METHODS = ("m", "t", "mt", "dlmt", "tsa")

_DB = None


def _db():
    global _DB
    if _DB is None:
        _DB = load_dbc()
    return _DB


# ----------------------------------------------------------------------------- motions
def motion_from_alpha(t: np.ndarray, omega0: float, alpha: np.ndarray) -> WheelMotion:
    """WheelMotion with a prescribed acceleration (trapezoidal integration for omega)."""
    dt = np.diff(t)
    omega = omega0 + np.concatenate(([0.0], np.cumsum(0.5 * (alpha[1:] + alpha[:-1]) * dt)))
    return WheelMotion(t, omega, alpha)


def _smooth_segments(t, segments, blend=0.2):
    """Sum of acceleration plateaus (t0, t1, level) with raised-cosine edges of ``blend`` s."""
    a = np.zeros_like(t)
    for t0, t1, level in segments:
        up = np.clip((t - t0) / blend + 0.5, 0.0, 1.0)
        down = np.clip((t - t1) / blend + 0.5, 0.0, 1.0)
        a += level * (0.5 - 0.5 * np.cos(np.pi * up) - (0.5 - 0.5 * np.cos(np.pi * down)))
    return a


def enc60_motion(kind: str, duration: float) -> WheelMotion:
    t = np.arange(int(round(duration * FINE_RATE)) + 1) / FINE_RATE
    if kind == "constant":
        return motion_from_alpha(t, RPM1020, np.zeros_like(t))
    # 3 s at 1020 rpm, then repeated: down 40 rad/s at -30 rad/s^2, hold 2 s, up, hold 2 s.
    ramp = 40.0 / 30.0
    segs, t0 = [], 3.0
    while t0 < duration:
        segs.append((t0, t0 + ramp, -30.0))
        segs.append((t0 + ramp + 2.0, t0 + 2 * ramp + 2.0, 30.0))
        t0 += 2 * ramp + 4.0
    return motion_from_alpha(t, RPM1020, _smooth_segments(t, segs))


# ----------------------------------------------------------------------------- frames
def enc_frames(motion: WheelMotion, wheel: ToneWheel, duration: float, seed: int = 0) -> dict[str, np.ndarray]:
    """ENC frames of one wheel made by the simulated ECU and decoded by the gateway's codec.

    Returns the estimator inputs (``edge_count``, ``last_edge_time``, ``frame_time`` on the
    ECU clock), the frames' true latch times ``t_true`` and ``ecu_offset`` (ECU time -
    true time; the ECU runs without drift here, so the map is a constant shift).
    """
    db = _db()
    raw = _encoder_frames(db, "FL", motion, wheel, 0.0, duration, np.random.default_rng(seed))
    dec = InputDecoder(db)
    cols = {"edge_count": [], "last_edge_time": [], "frame_time": [], "t_true": []}
    for t, fid, data in raw:
        f = dec.decode(can.Message(timestamp=t, arbitration_id=fid, data=data, is_extended_id=False))
        if not isinstance(f, EncoderFrame):
            raise RuntimeError(f"codec rejected a simulated ENC frame: {f!r}")
        cols["edge_count"].append(f.edge_count)
        cols["last_edge_time"].append(f.last_edge_time)
        cols["frame_time"].append(f.frame_time)
        cols["t_true"].append(t - BUS_LATENCY)
    out = {k: np.asarray(v, dtype=np.int64 if k == "edge_count" else float) for k, v in cols.items()}
    # ECU ticks = floor((offset + t) * 1e6): offset = sup(frame_time - t_true), within 1 us.
    out["ecu_offset"] = float(np.max(out["frame_time"] - out["t_true"])) + 0.5e-6
    return out


# ----------------------------------------------------------------------------- metrics
def _rms(x):
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if len(x) else float("nan")


def evaluate(motion: WheelMotion, frames: dict, out: dict, converge_s: float = 0.0) -> dict[str, float]:
    """Error metrics of one method's per-frame output (see the module docstring)."""
    off = frames["ecu_offset"]
    have = np.isfinite(out["speed"]) & np.isfinite(out["t"])
    t_decl = out["t"] - off                                  # declared instant, true clock
    t_frame = frames["t_true"]
    _, w_decl, a_decl = motion.at(np.clip(t_decl, motion.t[0], motion.t[-1]))
    _, w_frame, _ = motion.at(t_frame)
    late = have & (t_frame >= converge_s)
    es = np.where(have, out["speed"] - np.abs(w_decl), np.nan)    # tone wheels measure magnitude
    ea = np.where(have, out["accel"] - np.where(w_decl >= 0, a_decl, -a_decl), np.nan)
    ef = np.where(have, out["speed"] - np.abs(w_frame), np.nan)
    fresh = have & ~out["stale"]
    res = {
        "speed_rmse": _rms(es[late]), "accel_rmse": _rms(ea[late]),
        "speed_rmse_all": _rms(es[have]), "accel_rmse_all": _rms(ea[have]),
        "bias": float(np.nanmean(es[late])) if late.any() else float("nan"),
        "delay_s": float(np.median((frames["frame_time"] - out["t"])[fresh])) if fresh.any() else float("nan"),
        "speed_rmse_at_frame": _rms(ef[late]),
        "converge_s": converge_s,
        "first_output_s": float(t_frame[np.argmax(have)]) if have.any() else float("nan"),
    }
    # Lag fit: only meaningful where the speed changes appreciably over the record.
    w_true = np.abs(motion.at(t_frame[late])[1]) if late.any() else np.zeros(0)
    if late.sum() > 10 and np.ptp(w_true) > 1.0:
        lags = np.arange(0.0, 0.0401, 0.0005)
        rm = [_rms(out["speed"][late] - np.abs(motion.at(np.clip(t_frame[late] - L, motion.t[0], None))[1]))
              for L in lags]
        res["lag_fit_s"] = float(lags[int(np.argmin(rm))])
    else:
        res["lag_fit_s"] = float("nan")
    return res


def run_method(name: str, frames: dict, **params):
    """Streaming run (timed) of one registered method; returns its per-frame output and us/frame."""
    cls = ESTIMATORS[name]
    est = cls(**params)
    cols = (frames["edge_count"], frames["last_edge_time"], frames["frame_time"])
    t0 = time.perf_counter()
    out = run_streaming(est, *cols)
    us = (time.perf_counter() - t0) / len(cols[0]) * 1e6
    return out, us, est


# ----------------------------------------------------------------------------- the benchmark
def encoder_results(quick: bool = False) -> dict:
    """All scenarios x methods; ``quick`` shortens the enc60 records (20 s instead of 60 s)."""
    results: dict = {"scenarios": {}}
    dur = 20.0 if quick else 60.0
    fig6 = None
    for kind in ("constant", "varying"):
        scen = f"enc60-{kind}"
        motion = enc60_motion(kind, dur)
        frames = enc_frames(motion, ToneWheel(**ENC60), dur, seed=11)
        res = {}
        outs = {}
        for name in ENC60_METHODS:
            out, us, _ = run_method(name, frames, ppr=ENC60["ppr"])
            res[name] = evaluate(motion, frames, out, CONVERGE_S) | {"us_per_sample": us}
            outs[name] = out
        results["scenarios"][scen] = res
        if not quick:
            # the literal n-event TSA window for tsa-nrls, to show why the default is angular
            out, us, _ = run_method("tsa-nrls", frames, ppr=ENC60["ppr"], span_edges=None)
            results.setdefault("variants", {})[scen] = {
                "tsa-nrls span_edges=None": evaluate(motion, frames, out, CONVERGE_S) | {"us_per_sample": us}}
        if kind == "varying":
            fig6 = _fig6_data(motion, frames, outs)
    for scen in ("linear", "abs", "crawl"):
        sc = make_scenario(scen)
        motion = sc.wheels["FL"]
        frames = enc_frames(motion, ToneWheel(), sc.duration, seed=3)
        res = {}
        for name in CLASSIC_METHODS:
            out, us, _ = run_method(name, frames, ppr=48)
            res[name] = evaluate(motion, frames, out, 0.0) | {"us_per_sample": us}
        results["scenarios"][scen] = res
    results["fig6"] = fig6
    results["settings"] = {
        "quick": quick, "enc60_duration_s": dur, "converge_s": CONVERGE_S, "enc60_wheel": ENC60,
        "speed_1020rpm": RPM1020, "tsa": {"n": 15, "order": 2},
        "tsa-nrls": {"harmonics": math.ceil(60 / 15) + 1, "hp_cutoff_hz": 1.0, "kappa": 1.0, "beta": 0.1,
                     "gamma_rate": 5.0, "span_edges": round(1.25 * 60), "max_events": 30},
        "notch": {"damping": 0.5}, "classic": {"calc_frames": 2, "ppr": 48},
    }
    return results


def _fig6_data(motion, frames, outs) -> dict:
    """Time-varying case: truth vs measured (TSA), notch, estimated (tsa-nrls); fresh outputs, true clock."""
    off = frames["ecu_offset"]
    data = {"description": "Aguado-Rojas et al. 2020 Fig. 6 redraw: time-varying reference, 60 ppr, n=15, M=5",
            "t_unit": "s, true clock; 't' = the instant each value declares (Estimate.t), "
                      "'t_out' = when it is available (its frame's latch time)"}
    for key, name in (("measured", "tsa"), ("notch", "notch"), ("estimated", "tsa-nrls")):
        o = outs[name]
        ok = np.isfinite(o["speed"]) & ~o["stale"]
        data[key] = {"t": (o["t"][ok] - off).tolist(), "t_out": frames["t_true"][ok].tolist(),
                     "speed": o["speed"][ok].tolist(), "accel": o["accel"][ok].tolist()}
    tt = np.arange(0.0, motion.t[-1], 0.005)
    _, w, a = motion.at(tt)
    data["truth"] = {"t": tt.tolist(), "speed": w.tolist(), "accel": a.tolist()}
    return data


def plot_fig6(fig6: dict, path: str | Path, window=(2.0, 12.0), zoom=(4.0, 4.7)) -> None:
    """Draw the Fig. 6 redraw; values are plotted when they are available (``t_out``), as on a bench."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(3, 1, figsize=(10, 10))
    style = {"measured": ("TSA (measured)", "0.6", 0.8), "notch": ("notch, xi = 0.5", "tab:orange", 1.2),
             "estimated": ("tsa-nrls (estimated)", "tab:blue", 1.2), "truth": ("truth", "k", 1.2)}
    for key, (label, color, lw) in style.items():
        d = fig6[key]
        t = np.asarray(d.get("t_out", d["t"]))
        for a, (lo, hi), sig in ((ax[0], window, "speed"), (ax[1], zoom, "speed"), (ax[2], window, "accel")):
            m = (t >= lo) & (t <= hi)
            a.plot(t[m], np.asarray(d[sig])[m], color=color, lw=lw, label=label)
    ax[0].set_ylabel("speed [rad/s]")
    ax[1].set_ylabel("speed [rad/s]")
    ax[1].set_title(f"zoom {zoom[0]:g}-{zoom[1]:g} s: end of a -30 rad/s$^2$ ramp (notch output lags ~1/omega)",
                    fontsize=9)
    ax[2].set_ylabel("acceleration [rad/s$^2$]")
    ax[2].set_ylim(-70, 70)
    ax[2].set_xlabel("t [s] (value plotted when its ENC frame is latched)")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_title("60-ppr encoder, 0.02-cycle pitch errors + 0.005 rad eccentricity, time-varying speed\n"
                    "(cf. Aguado-Rojas et al. 2020, Fig. 6; n = 15, M = 5)", fontsize=10)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def format_table(results: dict) -> str:
    sections = [("", results["scenarios"]), ("variant: ", results.get("variants", {}))]
    rows = ["| scenario | method | speed RMSE [rad/s] | (whole) | accel RMSE [rad/s^2] | (whole) | bias [rad/s] "
            "| delay [ms] | lag fit [ms] | RMSE at frame [rad/s] | us/frame |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for prefix, table in sections:
        for scen, methods in table.items():
            for name, r in methods.items():
                rows.append(f"| {scen} | {prefix}{name} | {r['speed_rmse']:.4g} | {r['speed_rmse_all']:.4g} | "
                            f"{r['accel_rmse']:.4g} | {r['accel_rmse_all']:.4g} | {r['bias']:+.3g} | "
                            f"{1e3 * r['delay_s']:.2f} | {1e3 * r['lag_fit_s']:.1f} | "
                            f"{r['speed_rmse_at_frame']:.4g} | {r['us_per_sample']:.1f} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter enc60 records (20 s instead of 60 s)")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--plot", metavar="PNG", nargs="?", const=str(ROOT / "docs" / "img" / "encoder_fig6.png"),
                    help="draw the Fig. 6 redraw (default docs/img/encoder_fig6.png)")
    args = ap.parse_args(argv)
    res = encoder_results(quick=args.quick)
    print(format_table(res))
    for scen in ("enc60-constant", "enc60-varying"):
        r = res["scenarios"][scen]
        print(f"{scen}: tsa / tsa-nrls speed {r['tsa']['speed_rmse'] / r['tsa-nrls']['speed_rmse']:.2f}x, "
              f"accel {r['tsa']['accel_rmse'] / r['tsa-nrls']['accel_rmse']:.2f}x (after {CONVERGE_S:g} s)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, allow_nan=True))
    if args.plot:
        plot_fig6(res["fig6"], args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
