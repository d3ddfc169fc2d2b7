"""The online Sin-Cos calibration (gateway/engine/learn.py) against the goals of issue 13, on the simulator.

    .venv/bin/python benchmarks/learning.py [--quick] [--json PATH]   (--quick: 30 and 100 rad/s only)

Every case runs the simulated front-left wheel (Sin-Cos + 48-tooth tone wheel, default phase-fit estimator)
through the whole engine (``GatewayCore.on_frames``) from a cold start, no calibration file, and compares the
WHEEL_SPEED_FL frames with the truth at the instant they describe (the delay fitted once on the clean run of
each scenario, used for every run of it). RMSE in rad/s.

- ``cold``: offset 0.08 V + gain 3 % + quadrature 2 deg, at 10, 30 and 100 rad/s: RMSE over revolutions
  20 .. 30 with learning, without, and of the clean sensor (goal: with learning <= 1.10 x clean); and the
  convergence curve: the first revolution from which every later window is within 10 % of the clean
  sensor's same window; and the worst window of (with learning) / (without).
- ``effects``: one effect at a time and the issue's whole list, the same metrics: ``harmonic`` (3rd harmonic
  1 % alone, 30 rad/s), ``delay_ramp`` (a 50 us channel delay while the wheel accelerates 10 -> 100 rad/s over
  the 30 revolutions; with the delay learned, the quadrature follows the speed), ``teeth`` (tooth pitch errors
  2 % + eccentricity 0.003 rad alone, 30 rad/s), and ``full`` (offset 0.08 V + gain 3 % + quadrature 2 deg +
  3rd harmonic 1 % + the teeth) at 10, 30 and 100 rad/s.
- ``torsional``: clean sensor, 60 rad/s with a true 14 Hz oscillation of 3 rad/s: RMSE with learning over
  without (goal: changes by less than 2 %), and what was applied.
- ``step``: the cold-start effects, then offset +0.05 V at t = 5 s, at 30 rad/s: revolutions after the step
  until within 10 % of clean (goal <= 20), and the worst window of (with learning) / (without)
  after the step (goal: <= 1.05).
- ``cpu``: engine CPU per input frame, four wheels, learning on and off alternately on the same frames (a
  shared machine: compare the two; ``on_frames`` includes converting python-can messages to columns).
  Windows: 2 revolutions, or 0.3 s where that is more (``window_revs``).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from gateway.config import GatewayConfig, WheelSpec  # noqa: E402
from gateway.core import GatewayCore  # noqa: E402
from gateway.learning_state import LearningStore, wheel_report  # noqa: E402
from gateway.outputs import decode_outputs  # noqa: E402
from gateway.sim import generate_frames, make_scenario  # noqa: E402
from gateway.sim.ecu import sensors_for  # noqa: E402
from gateway.sim.scenarios import WheelMotion  # noqa: E402

WHEEL = "FL"
EFFECTS = {"sincos.offset_sin": 0.08, "sincos.gain_sin": 1.03, "sincos.quadrature": math.radians(2.0)}
STEP = {"sincos.step_at": 5.0, "sincos.step_offset_sin": 0.05}
#: the issue's whole list: what the ellipse cannot describe (3rd harmonic) and the tone wheel's teeth too
FULL = {**EFFECTS, "sincos.harmonic3": 0.01, "encoder.pitch_error": 0.02, "encoder.eccentricity": 0.003}
HARMONIC = {"sincos.harmonic3": 0.01}
DELAY = {"sincos.channel_delay": 50e-6}
TEETH = {"encoder.pitch_error": 0.02, "encoder.eccentricity": 0.003}
GOAL_REVS, GOAL_WITHIN, GOAL_TORSIONAL, GOAL_NEVER_WORSE = 20, 1.10, 0.02, 1.05


def config() -> GatewayConfig:
    return GatewayConfig(wheels={WHEEL: WheelSpec(WHEEL)})


def run_case(scenario, effects: dict | None, learning: bool, seed: int = 3):
    """(t describing, speed) of the valid WHEEL_SPEED_FL frames, the engine's report, CPU s, frames."""
    cfg = config()
    frames = generate_frames(scenario, sensors_for(cfg, effects or {}), seed=seed)
    core = GatewayCore(cfg)
    with tempfile.TemporaryDirectory() as d:
        LearningStore(core, d, enabled=learning)
    t0 = time.process_time()
    outs = core.on_frames(frames)
    cpu = time.process_time() - t0
    c = decode_outputs(outs)[WHEEL]
    ok = np.isfinite(c["speed"]) & (c["quality"] <= 1) & (c["t"] > frames[0].timestamp + 0.15)
    return c["t"][ok], c["speed"][ok], wheel_report(core, WHEEL), cpu, len(frames), frames[0].timestamp


def fit_delay(scenario, t, v, t_start) -> float:
    """The delay that best explains the clean run (output instant - the instant its value describes)."""
    truth = scenario.wheels[WHEEL]
    best = min(np.arange(0.0, 0.02, 0.0002),
               key=lambda d: float(np.mean((v - truth.at(t - t_start - d)[1]) ** 2)))
    return float(best)


def errors(scenario, run, delay):
    t, v, _, _, _, t_start = run
    return t - t_start, v - scenario.wheels[WHEEL].at(t - t_start - delay)[1]


def window_rmse(tt, err, edges) -> np.ndarray:
    out = np.full(len(edges) - 1, np.nan)
    for k in range(len(edges) - 1):
        m = (tt >= edges[k]) & (tt < edges[k + 1])
        if m.any():
            out[k] = math.sqrt(float(np.mean(err[m] ** 2)))
    return out


def window_revs(speed: float) -> int:
    """Revolutions per comparison window: 2, or as many as make 0.3 s (30 outputs: a 2-revolution window at
    100 rad/s holds 12, too few to tell 10 % from noise)."""
    return max(2, math.ceil(0.3 * speed / (2 * math.pi)))


def rev_times(scenario, revs) -> np.ndarray:
    """True times at which the wheel completes each number of revolutions in ``revs``."""
    m = scenario.wheels[WHEEL]
    return np.interp(np.asarray(revs, float) * 2 * math.pi, m.theta, m.t)


def converged_at(on, clean, start=0) -> int | None:
    """First window index >= start from which every later window is within GOAL_WITHIN of clean."""
    ok = on <= GOAL_WITHIN * clean
    for k in range(start, len(ok)):
        if ok[k:].all():
            return k
    return None


def ramp(v0: float, v1: float, revs_total: int):
    """The wheel accelerating uniformly from v0 to v1 rad/s over revs_total revolutions (and 0.5 more at v1)."""
    angle = revs_total * 2 * math.pi
    accel = (v1 ** 2 - v0 ** 2) / (2 * angle)
    t_ramp = (v1 - v0) / accel
    duration = t_ramp + 0.5 * 2 * math.pi / v1
    sc = make_scenario("constant", duration, speed=v0)
    t = np.arange(0.0, duration + 5e-4, 5e-4)
    omega = np.minimum(v0 + accel * t, v1)
    for pos in sc.wheels:
        sc.wheels[pos] = WheelMotion(t, omega, np.where(t < t_ramp, accel, 0.0))
    return sc


def cold(speed: float, revs_total: int = 30, effects=None, scenario=None) -> dict:
    duration = max(2.0, (revs_total + 0.5) * 2 * math.pi / speed)
    sc = scenario if scenario is not None else make_scenario("constant", duration, speed=speed)
    clean = run_case(sc, None, True)
    delay = fit_delay(sc, clean[0], clean[1], clean[5])
    effects = effects or EFFECTS
    runs = {"clean": clean, "learning": run_case(sc, effects, True), "no_learning": run_case(sc, effects, False)}
    width = window_revs(speed)
    edges = rev_times(sc, np.arange(0, revs_total + 1, width))
    win = {k: window_rmse(*errors(sc, r, delay), edges) for k, r in runs.items()}
    a, b = rev_times(sc, [GOAL_REVS, revs_total])
    res = {"speed": speed, "delay_s": delay}
    for k, r in runs.items():
        tt, err = errors(sc, r, delay)
        m = (tt >= a) & (tt < b)
        res[f"rmse_{k}"] = math.sqrt(float(np.mean(err[m] ** 2)))
    res["ratio_to_clean"] = res["rmse_learning"] / res["rmse_clean"]
    res["worst_ratio_to_uncorrected"] = float(np.nanmax(win["learning"] / win["no_learning"]))
    k = converged_at(win["learning"], win["clean"])
    res["window_revolutions"] = width
    res["revolutions_to_10pct"] = None if k is None else width * (k + 1)   # end of the first good window
    res["curve"] = {kk: [None if not np.isfinite(x) else round(float(x), 4) for x in v] for kk, v in win.items()}
    res["learned"] = runs["learning"][2]
    res["goal_met"] = res["ratio_to_clean"] <= GOAL_WITHIN and k is not None and width * (k + 1) <= GOAL_REVS
    return res


def torsional(duration: float = 4.0) -> dict:
    sc = make_scenario("torsional", duration)
    off = run_case(sc, None, False)
    on = run_case(sc, None, True)
    delay = fit_delay(sc, off[0], off[1], off[5])
    r_off = math.sqrt(float(np.mean(errors(sc, off, delay)[1] ** 2)))
    r_on = math.sqrt(float(np.mean(errors(sc, on, delay)[1] ** 2)))
    change = r_on / r_off - 1.0
    return {"rmse_no_learning": r_off, "rmse_learning": r_on, "change": change, "learned": on[2],
            "goal_met": abs(change) < GOAL_TORSIONAL}


def step(speed: float = 30.0, duration: float = 12.0) -> dict:
    sc = make_scenario("constant", duration, speed=speed)
    eff = {**EFFECTS, **STEP}
    clean = run_case(sc, None, True)
    delay = fit_delay(sc, clean[0], clean[1], clean[5])
    on, off = run_case(sc, eff, True), run_case(sc, eff, False)
    rev_step = 5.0 * speed / (2 * math.pi)
    n_after = int((duration - 5.0) * speed / (2 * math.pi)) - 1
    width = window_revs(speed)
    edges = rev_times(sc, rev_step + np.arange(0, n_after + 1, width))
    w_clean, w_on, w_off = (window_rmse(*errors(sc, r, delay), edges) for r in (clean, on, off))
    k = converged_at(w_on, w_clean)
    worst = float(np.nanmax(w_on / w_off))
    revs = None if k is None else width * (k + 1)
    return {"speed": speed, "revolutions_after_step_to_10pct": revs, "worst_ratio_to_uncorrected": worst,
            "curve": {"clean": w_clean.round(4).tolist(), "learning": w_on.round(4).tolist(),
                      "no_learning": w_off.round(4).tolist()},
            "learned": on[2], "goal_met": revs is not None and revs <= GOAL_REVS and worst <= GOAL_NEVER_WORSE}


def engine_cpu_on_off(cfg, frames, repeat: int) -> tuple[float, float]:
    """Engine CPU per input frame (us) with learning off and on, alternately on the same frames: the best of
    ``repeat`` each (the least disturbed by other load)."""
    res = {"off": [], "on": []}
    for _ in range(repeat):
        for learning in (False, True):
            core = GatewayCore(cfg)
            with tempfile.TemporaryDirectory() as d:
                LearningStore(core, d, enabled=learning)
            t0 = time.process_time()
            core.on_frames(frames)
            res["on" if learning else "off"].append((time.process_time() - t0) / len(frames) * 1e6)
    return min(res["off"]), min(res["on"])


def cpu(duration: float = 10.0, repeat: int = 5) -> dict:
    """Engine CPU per input frame, four wheels with both sensors and the effects, learning on and off."""
    cfg = GatewayConfig()
    frames = generate_frames(make_scenario("constant", duration, speed=60.0), sensors_for(cfg, EFFECTS), seed=3)
    off, on = engine_cpu_on_off(cfg, frames, repeat)
    return {"us_per_frame_off": off, "us_per_frame_on": on, "frames": len(frames),
            "frames_per_s_of_bus": len(frames) / duration}


def fmt(v) -> str:
    """A learned value for the printout ('-': not learned, e.g. a delay at a constant speed)."""
    return "-" if v is None else f"{v:.4g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="30 and 100 rad/s only for the cold start")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    speeds = (30.0, 100.0) if args.quick else (10.0, 30.0, 100.0)
    res = {"cold": [cold(s) for s in speeds],
           "effects": {"harmonic": cold(30.0, effects=HARMONIC),
                       "delay_ramp": cold(10.0, effects=DELAY, scenario=ramp(10.0, 100.0, 30)),
                       "teeth": cold(30.0, effects=TEETH),
                       **{f"full_{s:.0f}": cold(s, effects=FULL) for s in speeds}},
           "torsional": torsional(), "step": step(), "cpu": cpu()}
    for c in res["cold"]:
        print(f"cold start {c['speed']:5.0f} rad/s: RMSE rev 20-30 clean {c['rmse_clean']:.4f}, learning "
              f"{c['rmse_learning']:.4f} ({c['ratio_to_clean']:.3f} x clean), no learning {c['rmse_no_learning']:.4f};"
              f" within 10 % from revolution {c['revolutions_to_10pct']}, worst window "
              f"{c['worst_ratio_to_uncorrected']:.3f} x uncorrected; goal {'met' if c['goal_met'] else 'NOT met'}")
        print(f"    learned {', '.join(f'{k} {fmt(v)}' for k, v in c['learned']['learned'].items())}; "
              f"state {c['learned']['state']}, counters {c['learned']['counters']}")
    for name, c in res["effects"].items():
        print(f"{name:>10} {c['speed']:5.0f} rad/s: RMSE rev 20-30 clean {c['rmse_clean']:.4f}, learning "
              f"{c['rmse_learning']:.4f} ({c['ratio_to_clean']:.3f} x clean), no learning {c['rmse_no_learning']:.4f};"
              f" within 10 % from revolution {c['revolutions_to_10pct']}; applied "
              f"{', '.join(c['learned']['applied']) or 'nothing'}, withdrawn {c['learned']['counters']['withdrawn']};"
              f" goal {'met' if c['goal_met'] else 'NOT met'}")
        lr = c["learned"]["learned"]
        print(f"    learned harmonic {fmt(lr['harmonic3_re'])} + j {fmt(lr['harmonic3_im'])} %, channel delay "
              f"{fmt(lr['channel_delay'])} us; windows of {c['window_revolutions']} rev., learning / clean: "
              + " ".join("-" if a is None or b is None else f"{a / b:.2f}"
                         for a, b in zip(c["curve"]["learning"], c["curve"]["clean"])))
    t = res["torsional"]
    print(f"torsional 14 Hz, clean sensor: RMSE no learning {t['rmse_no_learning']:.4f}, learning "
          f"{t['rmse_learning']:.4f} ({100 * t['change']:+.2f} %), applied {t['learned']['applied'] or 'nothing'};"
          f" goal {'met' if t['goal_met'] else 'NOT met'}")
    s = res["step"]
    print(f"offset step +0.05 V at 5 s, {s['speed']:.0f} rad/s: within 10 % of clean "
          f"{s['revolutions_after_step_to_10pct']}"
          f" revolutions after the step; worst window {s['worst_ratio_to_uncorrected']:.3f} x uncorrected; "
          f"counters {s['learned']['counters']}; goal {'met' if s['goal_met'] else 'NOT met'}")
    c = res["cpu"]
    print(f"engine CPU per input frame (4 wheels, {c['frames_per_s_of_bus']:.0f} frames/s): learning off "
          f"{c['us_per_frame_off']:.2f} us, on {c['us_per_frame_on']:.2f} us "
          f"({100 * (c['us_per_frame_on'] / c['us_per_frame_off'] - 1):+.0f} %)")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
