"""What `can-gateway analyze` finds in braking logs: the simulated ABS stop with sensor effects injected.

    .venv/bin/python benchmarks/analysis_braking.py [--json PATH] [--seed N] [--case NAME ...]

For each case: the effects named, their parameters against the truth, the error metrics before/after on
held-out time, the two sensors' shared residual, the relative delay, and (for the Sin-Cos cases) the speed
RMSE against the simulator's truth of `replay` with and without the calibration the analysis wrote, over
the same outputs (those where both sent a usable speed, Quality 0 or 1), and the number of valid outputs.
Both replays run without the online calibration (`replay --no-learning`), so that the figure is what the
offline calibration alone does (the online one learns the Sin-Cos ellipse effects by itself: benchmarks/learning.py).
Exit code 1 when a calibration makes that error worse in any case.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gateway.analysis import analyze  # noqa: E402
from gateway.calibration import load_calibration  # noqa: E402
from gateway.codec import load_dbc  # noqa: E402
from gateway.config import build_config  # noqa: E402
from gateway.outputs import decode_outputs  # noqa: E402
from gateway.replay import replay_log  # noqa: E402
from gateway.sim import generate_frames, make_scenario, write_log  # noqa: E402
from gateway.sim.ecu import sensors_for  # noqa: E402

CASES = {
    "clean": {},
    "offset+gain": {"FL.sincos.offset_sin": 0.08, "FL.sincos.gain_sin": 1.03},
    "harmonic3": {"FL.sincos.harmonic3": 0.01},
    "teeth": {"FL.encoder.pitch_error": 0.02, "FL.encoder.eccentricity": 0.003},
    "latency4ms": {"FL.sincos_latency_s": 0.004},
    "latency-2ms": {"FL.sincos_latency_s": -0.002},
    "latency8ms": {"FL.sincos_latency_s": 0.008},
    "teeth+latency4ms": {"FL.encoder.pitch_error": 0.02, "FL.encoder.eccentricity": 0.003, "FL.sincos_latency_s": 0.004},
    "all": {"FL.sincos.offset_sin": 0.08, "FL.sincos.gain_sin": 1.03, "FL.encoder.pitch_error": 0.02,
            "FL.encoder.eccentricity": 0.003, "FL.sincos_latency_s": 0.004},
}


def truth_error(out_log, scenario, db):
    """(output times, FL speed error against the simulator's truth per output - NaN where the gateway sent no
    usable speed, Quality 2 or 3 -, Quality per output) of a replay's output log."""
    c = decode_outputs(can.LogReader(str(out_log)), db)["FL"]
    err = np.full(len(c["t"]), np.nan)
    v = (c["quality"] <= 1) & np.isfinite(c["speed"])
    err[v] = c["speed"][v] - scenario.wheels["FL"].at(c["t"][v] - 0.005)[1]
    return c["t"], err, c["quality"]


def truth_rmse_common(runs):
    """Speed RMSE against the truth of each run over the same instants: those where every run sent a usable
    speed (Quality 0 or 1). Counting only Quality-0 outputs made a calibration that clears a false
    SENSOR_DISAGREEMENT look worse: the outputs it turns valid are those of the hardest ABS phases (issue 14,
    latency8ms: identical speeds, 350 -> 448 Quality-0 outputs, 4.023 -> 4.771 rad/s). Returns (rmses, n)."""
    common = None
    for t, err, _ in runs:
        ok = t[np.isfinite(err)]
        common = ok if common is None else np.intersect1d(common, ok)
    out = []
    for t, err, _ in runs:
        e = err[np.isin(t, common)]
        out.append(float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan"))
    return out, int(len(common))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--no-replay", action="store_true", help="Only the analysis (skip replay --calibration).")
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="Run only this case (repeatable).")
    args = ap.parse_args(argv)
    db = load_dbc()
    cfg = build_config(None, ("FL",))
    sc = make_scenario("abs")
    diag = db.get_message_by_name("WHEEL_DIAG_FL")
    out, worse = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for name, fx in CASES.items():
            if args.case and name not in args.case:
                continue
            log = tmp / f"{name}.log"
            write_log(log, generate_frames(sc, sensors_for(cfg, fx), seed=args.seed))
            t0 = time.perf_counter()
            res = analyze(log, tmp / name, plots=False)
            row = {"analyze_s": time.perf_counter() - t0, "effects": fx}
            for sensor in ("sincos", "encoder"):
                e = res["wheels"]["FL"][sensor]
                row[sensor] = {"found": {x["name"]: x["summary"] for x in e["effects"]},
                               "before": e["error_before"], "after": e["error_after"],
                               "fit_mode": e.get("fit_mode"), "motion_ratio": e.get("motion_ratio"),
                               "shared": e.get("common_with_other_sensor")}
            bs = res["between_sensors"].get("FL", {})
            d = bs.get("relative_delay")
            if d:
                row["relative_delay"] = {"lag_ms": 1e3 * d["params"]["sincos_lag_s"],
                                         "sigma_ms": 1e3 * d["uncertainty"]["sincos_lag_s"],
                                         "added": d["eligible"], "rms_before": d["heldout_rms_before"],
                                         "rms_after": d["heldout_rms_after"]}
            cal_path = tmp / name / "calibration.toml"
            cal = load_calibration(cal_path)
            if cal and not args.no_replay:
                r, runs = {}, []
                for label, c in (("without", None), ("with", cal)):
                    o = tmp / f"{name}_{label}.log"
                    replay_log(log, o, cfg, calibration=c, learning=False)
                    runs.append(truth_error(o, sc, db))
                    codes = [diag.decode(m.data, decode_choices=False)["FaultCode"] for m in can.LogReader(str(o))
                             if m.arbitration_id == diag.frame_id]
                    r[label] = {"valid_outputs": int(np.sum(runs[-1][2] == 0)),
                                "disagreement_diag_frames": sum(x == 9 for x in codes), "diag_frames": len(codes)}
                rmses, n = truth_rmse_common(runs)
                for label, v in zip(("without", "with"), rmses):
                    r[label]["speed_rmse_vs_truth"] = v
                r["common_outputs"] = n
                row["replay"] = r
                if rmses[1] > rmses[0] * 1.001:
                    worse.append(name)
            out[name] = row
            print(f"{name:12s} Sin-Cos {list(row['sincos']['found']) or '-'} "
                  f"radius {row['sincos']['before']['radius_rms']:.4f} -> {row['sincos']['after']['radius_rms']:.4f} V"
                  f"; tone wheel {list(row['encoder']['found']) or '-'} angle "
                  f"{1e3 * row['encoder']['before']['angle_rms']:.2f} -> {1e3 * row['encoder']['after']['angle_rms']:.2f}"
                  f" mrad; lag {row.get('relative_delay', {}).get('lag_ms', float('nan')):+.2f} ms"
                  f"{' added' if row.get('relative_delay', {}).get('added') else ''}"
                  + (f"; replay truth RMSE {row['replay']['without']['speed_rmse_vs_truth']:.3f} -> "
                     f"{row['replay']['with']['speed_rmse_vs_truth']:.3f} rad/s (same "
                     f"{row['replay']['common_outputs']} outputs), Quality-0 outputs "
                     f"{row['replay']['without']['valid_outputs']} -> {row['replay']['with']['valid_outputs']}, "
                     f"fault-9 DIAG frames "
                     f"{row['replay']['without']['disagreement_diag_frames']} -> "
                     f"{row['replay']['with']['disagreement_diag_frames']}" if "replay" in row else ""))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    if worse:
        print(f"the calibration worsened the speed RMSE against the truth in: {', '.join(worse)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
