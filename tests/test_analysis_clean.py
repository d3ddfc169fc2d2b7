"""No findings that the analysis made itself (issue 11, point 8): clean simulated logs of 2-30 s at the
simulator's speed profiles end in "nothing left to explain"; true wheel motion the one-revolution reference
cannot follow is named as motion, not as an unexplained line."""
from __future__ import annotations

import numpy as np
import pytest

from gateway.analysis import analyze
from gateway.codec import WHEELS
from gateway.sim import make_scenario
from gateway.sim.scenarios import Scenario, WheelMotion, _grid

from .conftest import SHARED
from .test_analysis_effects import simulate, sweep

NOTHING = "Nothing left to explain"


def _all_clean(res):
    for w, sensors in res["wheels"].items():
        for kind, e in sensors.items():
            assert e["effects"] == [], (w, kind, [x["name"] for x in e["effects"]])
            assert e["unexplained"].startswith(NOTHING), (w, kind, e["unexplained"])


@pytest.mark.parametrize("scenario", [
    make_scenario("constant", 2.0, speed=60.0),
    make_scenario("highspeed", 6.0, speed=300.0),
    sweep(duration=30.0, w0=30.0, dw=25.0, period=10.0),      # 5-55 rad/s: knots 250 ms apart at low speed
], ids=["constant-2s", "highspeed-6s", "slow-sweep-30s"])
def test_clean_log_ends_in_nothing_left_to_explain(tmp_path, scenario):
    path, _ = simulate(tmp_path, scenario=scenario)
    _all_clean(analyze(path, tmp_path / "report", plots=False))


def test_torsional_wheel_oscillation_is_named_as_motion(tmp_path):
    """A 14 Hz torsional oscillation of the wheel (1 rad/s) that the vehicle does not share: both sensors
    see it (wheel motion, not an unexplained sensor line) and the wheel against the vehicle reference is
    judged on the vehicle's band, where it is not."""
    t = _grid(10.0)
    om0 = 80 + 20 * np.sin(2 * np.pi * t / 8.0)
    om = om0 + 1.0 * np.sin(2 * np.pi * 14.0 * t)
    sc = Scenario("torsion", 10.0, {w: WheelMotion(t, om, np.gradient(om, t)) for w in WHEELS}, om0 * 0.3, t, {})
    path, _ = simulate(tmp_path, scenario=sc)
    res = analyze(path, tmp_path / "report", plots=False)
    for kind in ("sincos", "encoder"):
        e = res["wheels"]["FL"][kind]
        assert e["effects"] == [] and e["unexplained"].startswith("Structure remains, but it is wheel motion"), \
            e["unexplained"]
    vs_ref = res["wheels"]["FL"]["wheel_speed_vs_ref"]
    assert vs_ref["unexplained"].startswith(NOTHING), vs_ref["unexplained"]


CLEAN_SWEEP = SHARED / "data" / "clean-sweep-30s" / "clean-sweep-30s.log"


@pytest.mark.skipif(not CLEAN_SWEEP.exists(), reason="clean-sweep-30s not found (set GATEWAY_SHARED)")
def test_clean_sweep_from_another_simulator_ends_in_nothing_left_to_explain(tmp_path):
    """A clean wheel from a simulator that is not ours (issue 19): a drive-away 5 -> 120 -> 5 rad/s with a
    2 rad/s, 0.7 Hz ripple. With knots one revolution (at most 250 ms) apart the reference could not follow
    the ripple at low speed and its misfit was reported as lines at 3.3-3.7 Hz, 332 "EMI" outliers and a
    speed dependence. Every section must end in "nothing left to explain", and the slow stretches, where
    the reference follows the motion, must be named as what the log cannot separate."""
    res = analyze(CLEAN_SWEEP, tmp_path / "report", plots=False, wheel_specs=["FL:sensors=sincos+encoder"])
    _all_clean(res)
    assert set(res["wheels"]["FL"]) >= {"sincos", "encoder"}
    enc = res["wheels"]["FL"]["encoder"]
    assert enc["ambiguity"] is not None and enc["ambiguity"]["speed_min"] < 10.0, enc["ambiguity"]
    assert "What this log cannot separate" in enc["unexplained"]
