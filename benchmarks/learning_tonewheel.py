"""The online tone-wheel calibration (gateway/engine/learn_pitch.py) against the goals of issue 13, on the simulator.

    .venv/bin/python benchmarks/learning_tonewheel.py [--quick] [--json PATH]

Every case runs the simulated front-left wheel through the whole engine (``GatewayCore.on_frames``) from a cold
start, no calibration file, and compares the WHEEL_SPEED_FL frames with the truth at the instant they describe
(the delay fitted once on the clean run of each scenario, used for every run of it). RMSE in rad/s.

- ``cold``: an encoder-only wheel (estimator ``mt``, the default) with tooth pitch errors 2 % (RMS, of a pitch)
  and eccentricity 0.003 rad, at 10, 30 and 100 rad/s: RMSE over revolutions 20 .. 30 with learning, without,
  and of the clean tone wheel (goal: with learning <= 1.10 x clean; a clean tone wheel at constant speed is
  exact to the output's 0.01 rad/s, so the goal is taken as max(1.10 x clean, clean + 0.02)); the revolution
  from which every later window (2 revolutions, or 0.3 s where that is more) is within that of the clean
  wheel's same window (the window's start; benchmarks/learning.py gives the first good window's end).
- ``tsa`` / ``dlmt``: the same at 30 rad/s with those estimators.
- ``torsional``: a clean wheel with both sensors, estimator ``mt``, 60 rad/s with a true 14 Hz oscillation of
  3 rad/s, and ``abs`` (ABS stops): RMSE with learning over without (goal: changes by less than 2 %), and
  whether a table was applied.
- ``cpu``: engine CPU per input frame, four encoder-only wheels with the tooth errors (the Sin-Cos learning
  does not run there: the difference is this module's), learning on and off alternately on the same frames;
  and four wheels with both sensors, for scale. Goal: on - off <= 0.2 us per frame.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import engine_cpu_on_off  # noqa: E402  (the same measurement as the Sin-Cos benchmark's)

from gateway.config import GatewayConfig, WheelSpec  # noqa: E402
from gateway.core import GatewayCore  # noqa: E402
from gateway.engine.learn_pitch import pitch_report  # noqa: E402
from gateway.learning_state import LearningStore  # noqa: E402
from gateway.outputs import decode_outputs  # noqa: E402
from gateway.sim import generate_frames, make_scenario  # noqa: E402
from gateway.sim.ecu import sensors_for  # noqa: E402

WHEEL = "FL"
TEETH = {"encoder.pitch_error": 0.02, "encoder.eccentricity": 0.003}
GOAL_REVS, GOAL_WITHIN, GOAL_FLOOR, GOAL_MOTION, GOAL_CPU_US = 20, 1.10, 0.02, 0.02, 0.2


def config(sensors="encoder", estimator="", wheels=(WHEEL,)) -> GatewayConfig:
    return GatewayConfig(wheels={w: WheelSpec(w, sensors=sensors, estimator=estimator) for w in wheels})


def run_case(scenario, cfg, effects, learning: bool, seed: int = 3):
    frames = generate_frames(scenario, sensors_for(cfg, effects or {}), seed=seed)
    core = GatewayCore(cfg)
    with tempfile.TemporaryDirectory() as d:
        LearningStore(core, d, enabled=learning)
    outs = core.on_frames(frames)
    c = decode_outputs(outs)[WHEEL]
    ok = np.isfinite(c["speed"]) & (c["quality"] <= 1) & (c["t"] > frames[0].timestamp + 0.15)
    return c["t"][ok] - frames[0].timestamp, c["speed"][ok], pitch_report(core, WHEEL)


def fit_delay(scenario, t, v) -> float:
    truth = scenario.wheels[WHEEL]
    return float(min(np.arange(0.0, 0.02, 0.0002), key=lambda d: float(np.mean((v - truth.at(t - d)[1]) ** 2))))


def err(scenario, run, delay):
    t, v, _ = run
    return t, v - scenario.wheels[WHEEL].at(t - delay)[1]


def rmse_in(tt, e, a, b) -> float:
    m = (tt >= a) & (tt < b)
    return math.sqrt(float(np.mean(e[m] ** 2))) if m.any() else math.nan


def within(on, clean) -> bool:
    return on <= max(GOAL_WITHIN * clean, clean + GOAL_FLOOR)


def cold(speed: float, estimator: str = "", revs_total: int = 30) -> dict:
    rev = 2 * math.pi / speed
    sc = make_scenario("constant", (revs_total + 0.5) * rev + 0.2, speed=speed)
    cfg = config(estimator=estimator)
    runs = {"clean": run_case(sc, cfg, None, True), "learning": run_case(sc, cfg, TEETH, True),
            "no_learning": run_case(sc, cfg, TEETH, False)}
    delay = fit_delay(sc, *runs["clean"][:2])
    errs = {k: err(sc, r, delay) for k, r in runs.items()}
    res = {"speed": speed, "estimator": estimator or "mt", "delay_s": delay}
    for k, (tt, e) in errs.items():
        res[f"rmse_{k}"] = rmse_in(tt, e, GOAL_REVS * rev, revs_total * rev)
    width = max(2, math.ceil(0.3 / rev))
    first = None
    for r in range(0, revs_total, width):
        ok = all(within(rmse_in(*errs["learning"], a * rev, (a + width) * rev),
                        rmse_in(*errs["clean"], a * rev, (a + width) * rev))
                 for a in range(r, revs_total - width + 1, width))
        if ok:
            first = r          # the window's start: every window from it on is within
            break
    res["revolutions_to_10pct"] = first
    res["learned"] = runs["learning"][2]
    res["goal_met"] = within(res["rmse_learning"], res["rmse_clean"]) and first is not None and first <= GOAL_REVS
    return res


def motion(name: str, speed: float | None) -> dict:
    sc = make_scenario(name, 4.0, speed=speed)
    cfg = config("sincos+encoder", "mt")
    off, on = run_case(sc, cfg, None, False), run_case(sc, cfg, None, True)
    delay = fit_delay(sc, *off[:2])
    r_off = math.sqrt(float(np.mean(err(sc, off, delay)[1] ** 2)))
    r_on = math.sqrt(float(np.mean(err(sc, on, delay)[1] ** 2)))
    change = r_on / r_off - 1.0
    return {"scenario": name, "rmse_no_learning": r_off, "rmse_learning": r_on, "change": change,
            "learned": on[2], "goal_met": abs(change) < GOAL_MOTION and not on[2]["applied"]}


def cpu(duration: float = 6.0, repeat: int = 3) -> dict:
    """Engine CPU per input frame, learning on and off alternately on the same frames (best of ``repeat``)."""
    out = {}
    for label, cfg in (("encoder_only", config(wheels=("FL", "FR", "RL", "RR"))), ("both_sensors", GatewayConfig())):
        frames = generate_frames(make_scenario("constant", duration, speed=60.0), sensors_for(cfg, TEETH), seed=3)
        off, on = engine_cpu_on_off(cfg, frames, repeat)
        out[label] = {"us_per_frame_off": off, "us_per_frame_on": on, "frames": len(frames),
                      "frames_per_s_of_bus": len(frames) / duration}
    d = out["encoder_only"]
    out["goal_met"] = d["us_per_frame_on"] - d["us_per_frame_off"] <= GOAL_CPU_US
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 and 100 rad/s only, no other estimators")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    speeds = (10.0, 100.0) if args.quick else (10.0, 30.0, 100.0)
    res = {"cold": [cold(s) for s in speeds] + ([] if args.quick else [cold(30.0, "tsa"), cold(30.0, "dlmt")]),
           "motion": [motion("torsional", 60.0), motion("abs", None)], "cpu": cpu()}
    for c in res["cold"]:
        lr = c["learned"]
        print(f"cold start {c['speed']:5.0f} rad/s, {c['estimator']}: RMSE rev 20-30 clean {c['rmse_clean']:.4f}, "
              f"learning {c['rmse_learning']:.4f}, no learning {c['rmse_no_learning']:.4f}; within 10 % from "
              f"revolution {c['revolutions_to_10pct']}; table RMS {lr['table_rms_rad']:.5f} rad, eccentricity "
              f"{lr['eccentricity_rad']:.5f} rad, {lr['state']}, applied {lr['applied']}; "
              f"goal {'met' if c['goal_met'] else 'NOT met'}")
    for m in res["motion"]:
        print(f"{m['scenario']}, clean tone wheel: RMSE no learning {m['rmse_no_learning']:.4f}, learning "
              f"{m['rmse_learning']:.4f} ({100 * m['change']:+.2f} %), applied {m['learned']['applied']}, "
              f"windows rejected {m['learned']['counters']['revolutions_rejected']}; "
              f"goal {'met' if m['goal_met'] else 'NOT met'}")
    for label in ("encoder_only", "both_sensors"):
        c = res["cpu"][label]
        print(f"engine CPU per input frame, 4 wheels {label.replace('_', ' ')} ({c['frames_per_s_of_bus']:.0f} "
              f"frames/s): learning off {c['us_per_frame_off']:.3f} us, on {c['us_per_frame_on']:.3f} us "
              f"({c['us_per_frame_on'] - c['us_per_frame_off']:+.3f} us)")
    print(f"CPU goal (+{GOAL_CPU_US} us at most, encoder-only): {'met' if res['cpu']['goal_met'] else 'NOT met'}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
