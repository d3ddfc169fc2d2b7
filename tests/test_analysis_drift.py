"""Effects that change with time (issue 11, point 9): a Sin-Cos offset drifting linearly (a thermal drift)
is not one constant offset (the mean) but the catalogued ``sincos_offset_drift``, validated on held-out
time, with the gateway's estimator much closer to the truth when it is undone."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.analysis import analyze
from gateway.calibration import load_calibration
from gateway.config import build_config
from gateway.sim import SinCosSensor, generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

from .test_analysis_unseen import _codes


@dataclass
class DriftingOffset(SinCosSensor):
    """The sine channel's offset grows by ``rate`` V per second of the run (t from the scenario's start)."""
    rate: float = 0.02

    def sample(self, motion, t, rng):
        e = self.periods * motion.at(t)[0]
        n = rng.normal(0, self.noise, (2, len(t)))
        return _codes(self.amplitude * np.sin(e) + self.rate * t + n[0], self.amplitude * np.cos(e) + n[1])


def test_linear_offset_drift_is_a_time_dependent_effect(tmp_path):
    cfg = build_config(None, ("FL",))
    sens = sensors_for(cfg)
    sens["FL"].sincos = DriftingOffset(rate=0.02)
    log = tmp_path / "drift.log"
    write_log(log, generate_frames(make_scenario("constant", 12.0, speed=80.0), sens, seed=3))
    res = analyze(log, tmp_path / "rep", plots=False)
    e = res["wheels"]["FL"]["sincos"]
    drift = [x for x in e["effects"] if x["name"] == "sincos_offset_drift"]
    assert drift, [x["name"] for x in e["effects"]]
    d = drift[0]
    assert abs(d["raw"]["rate_sin"] - 0.02) < 3 * d["uncertainty"]["rate_sin"] + 4e-4, d
    assert abs(d["raw"]["rate_cos"]) < 3 * d["uncertainty"]["rate_cos"] + 4e-4, d
    # offset at t_ref (the log's middle, in ECU time since the first sample): 0.02 V/s x t
    assert abs(d["raw"]["offset_sin"] - 0.02 * d["t_ref_s"]) < 0.01, d
    before, after = d["speed_rms_heldout"]          # constant offset only -> with the drift undone
    assert after * 3 < before, (before, after)
    assert e["unexplained"].startswith("Nothing left to explain"), e["unexplained"]
    cal = (tmp_path / "rep" / "calibration.toml").read_text()
    assert "[wheels.FL.sincos.offset_drift]" in cal and "rate_sin_v_per_s" in cal
    sc = load_calibration(tmp_path / "rep" / "calibration.toml")["FL"].sincos    # read, not commented out
    assert sc.rate_sin == d["raw"]["rate_sin"] and sc.t_ref == d["t_ref_s"], sc
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "this run only" in report
