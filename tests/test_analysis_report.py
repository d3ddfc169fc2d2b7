"""``can-gateway analyze`` end to end: clean data adds nothing, odd structure is reported as unexplained,
the report's files and JSON layout, the CLI, and the real BRZ log."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gateway.analysis import analyze
from gateway.cli import main
from gateway.config import build_config
from gateway.sim import SinCosSensor, generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

from .conftest import SHARED

ROOT = Path(__file__).resolve().parent.parent
BRZ = SHARED / "data" / "vehicle-brz"


def sim_log(tmp_path, sensors=None, effects=None, wheels=("FL",), duration=4.0, name="sim", seed=2):
    cfg = build_config(None, wheels)
    sens = sensors or sensors_for(cfg, effects or {})
    p = tmp_path / f"{name}.log"
    write_log(p, generate_frames(make_scenario("constant", duration, speed=100.0), sens, seed=seed))
    return p


def test_clean_data_adds_nothing_and_says_so(tmp_path):
    log = sim_log(tmp_path)
    res = analyze(log, tmp_path / "rep", plots=True)
    out = tmp_path / "rep"
    for sensor in ("sincos", "encoder"):
        e = res["wheels"]["FL"][sensor]
        assert e["effects"] == [], e["trials"]
        assert e["unexplained"].startswith("Nothing left to explain")
        assert set(e["error_before"]) == set(e["error_after"])
        assert e["error_before"] == e["error_after"]
    md = (out / "report.md").read_text()
    assert "No effect earned its place" in md
    # every plot the report links exists, as a relative link
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links and all((out / p).is_file() and not Path(p).is_absolute() for p in links)
    data = json.loads((out / "report.json").read_text())
    fl = data["wheels"]["FL"]["sincos"]
    assert {"effects", "error_before", "error_after", "unexplained"} <= set(fl)
    assert {"speed_rms", "radius_rms"} <= set(fl["error_before"])
    assert "speed_rms" in data["wheels"]["FL"]["encoder"]["error_before"]
    cal = (out / "calibration.toml").read_text()
    assert "[wheels." not in cal          # nothing to correct
    common = fl["common_with_other_sensor"]          # the two sensors' residuals: independent noise
    assert not common["common"] and abs(common["correlation"]) < 0.3


def test_abs_cycling_is_reported_as_wheel_motion_not_as_sensor_structure(tmp_path):
    """A clean ABS stop: the wheel's motion changes faster than the one-revolution reference follows, so
    both sensors keep a large residual. It is the same signal in both (the wheel), so the report must say
    so instead of claiming structure a sensor effect should explain, and add no effect."""
    cfg = build_config(None, ("FL",))
    p = tmp_path / "abs.log"
    write_log(p, generate_frames(make_scenario("abs"), sensors_for(cfg), seed=5))
    res = analyze(p, tmp_path / "rep", plots=False)
    for sensor in ("sincos", "encoder"):
        e = res["wheels"]["FL"][sensor]
        assert e["effects"] == [], e["trials"]
        c = e["common_with_other_sensor"]
        assert c["common"] and c["correlation"] > 0.9 and 0.8 < c["slope"] < 1.25, c
        assert e["unexplained"].startswith("Structure remains, but it is wheel motion")
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "wheel motion (seen by both sensors)" in md


@dataclass
class HalfOrderSensor(SinCosSensor):
    """Something no catalogued effect is: a disturbance at 1.5 x the electrical angle on the sine channel."""

    odd: float = 0.04

    def sample(self, motion, t, rng):
        rs, rc, over = super().sample(motion, t, rng)
        th = self.periods * motion.at(t)[0]
        return rs + np.rint(self.odd * np.sin(1.5 * th) / 0.0025).astype(np.int64), rc, over


def test_unmatched_structure_is_reported_not_forced(tmp_path):
    cfg = build_config(None, ("FL",))
    sens = sensors_for(cfg)
    sens["FL"].sincos = HalfOrderSensor()
    res = analyze(sim_log(tmp_path, sensors=sens), tmp_path / "rep", plots=False)
    e = res["wheels"]["FL"]["sincos"]
    assert e["effects"] == [], [x["name"] for x in e["effects"]]
    assert e["unexplained"].startswith("Structure remains that no catalogued effect explains")
    orders = {f["order"] for f in e["findings"] if f["kind"] == "order_line"}
    assert orders & {0.5, 2.5}
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Structure remains" in md


def test_cli_analyze_writes_the_report(tmp_path):
    log = sim_log(tmp_path, effects={"sincos.offset_sin": 0.1}, duration=3.0)
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "out"), "--no-plots", "-q"])
    assert r.exit_code == 0, r.output
    assert "sincos_offset" in r.output
    for f in ("report.md", "report.json", "calibration.toml"):
        assert (tmp_path / "out" / f).is_file()
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "o2"), "--map",
                                  str(tmp_path / "missing.toml")])
    assert r.exit_code != 0


def test_foreign_log_without_map_is_a_clear_error(tmp_path):
    if not (BRZ / "can_sample.log").exists():
        pytest.skip("BRZ data not found")
    r = CliRunner().invoke(main, ["analyze", str(BRZ / "can_sample.log"), "--report", str(tmp_path / "o")])
    assert r.exit_code != 0 and "--map" in r.output


@pytest.mark.skipif(not (BRZ / "can_sample.log").exists(), reason="BRZ data not found (set GATEWAY_SHARED)")
def test_brz_between_wheel_residual_explained_on_heldout_time(tmp_path):
    res = analyze(BRZ / "can_sample.log", tmp_path / "brz", dbc=BRZ / "sample_can_spec.dbc",
                  map_file=ROOT / "examples" / "brz-map.toml", plots=True)
    between = res["vehicle"]["wheel_speed"]
    names = [e["name"] for e in between["effects"]]
    assert "cornering" in names
    corner = next(e for e in between["effects"] if e["name"] == "cornering")
    assert 1.0 < corner["params"]["track_rear"] < 1.8           # a car's track, from yaw rate alone
    assert not corner["corrects"]
    for w in ("FL", "FR", "RL", "RR"):
        for kind in ("wheel_speed", "wheel_speed_vs_ref"):
            e = res["wheels"][w][kind]
            assert e["error_after"]["speed_rms"] < e["error_before"]["speed_rms"], (w, kind)
    assert res["method"]["heldout"] == "odd blocks"
    md = (tmp_path / "brz" / "report.md").read_text()
    assert "between the wheels" in md and "cornering" in md


@pytest.mark.parametrize("lag", [0.0, 0.004, -0.002])
def test_a_latency_one_ecu_has_shows_as_a_relative_delay_between_the_sensors(tmp_path, lag):
    """The Sin-Cos ECU's frames arrive ``lag`` later (its clock is mapped to their arrival, so its samples
    look late): invisible to either sensor alone, the pair shows it while the wheel accelerates (ABS)."""
    cfg = build_config(None, ("FL",))
    p = tmp_path / "lag.log"
    write_log(p, generate_frames(make_scenario("abs"), sensors_for(cfg, {"sincos_latency_s": lag}), seed=5))
    res = analyze(p, tmp_path / "rep", plots=False)
    bs = res["between_sensors"]["FL"]
    d = bs["relative_delay"]
    got, sigma = d["params"]["sincos_lag_s"], d["uncertainty"]["sincos_lag_s"]
    assert abs(got - lag) < 3 * sigma and sigma < 5e-4, d
    cal = (tmp_path / "rep" / "calibration.toml").read_text()
    if lag == 0.0:
        assert not d["eligible"] and bs["effects"] == [] and "sensor_lag_s" not in cal, d
    else:
        assert d["eligible"] and [e["name"] for e in bs["effects"]] == ["sensor_relative_delay"]
        assert d["heldout_rms_after"] < d["heldout_rms_before"] / 3
        assert "Relative delay found" in (tmp_path / "rep" / "report.md").read_text()
        assert "sensor_lag_s" in cal


def test_the_identified_lag_stops_false_disagreement_faults_in_replay(tmp_path):
    """Closing the loop: an 8 ms latency of the Sin-Cos ECU makes the cross-check raise SENSOR_DISAGREEMENT
    during ABS cycling; analyze finds the lag, and replay with its calibration compares matching instants."""
    from gateway.codec import load_dbc
    from gateway.config import WheelSpec, GatewayConfig
    from gateway.calibration import load_calibration
    from gateway.replay import replay_log
    import can
    cfg = build_config(None, ("FL",))
    p = tmp_path / "lag8.log"
    write_log(p, generate_frames(make_scenario("abs"), sensors_for(cfg, {"sincos_latency_s": 0.008}), seed=5))
    analyze(p, tmp_path / "rep", plots=False)
    cal = load_calibration(tmp_path / "rep" / "calibration.toml")
    assert abs(cal["FL"].sensor_lag_s - 0.008) < 5e-4
    db = load_dbc()
    diag = db.get_message_by_name("WHEEL_DIAG_FL")

    def disagreement(calibration):
        """(times SENSOR_DISAGREEMENT was raised, WHEEL_DIAG frames that carry it: sampled at 10 Hz)"""
        out = tmp_path / f"out_{calibration is not None}.log"
        counters = replay_log(p, out, GatewayConfig(wheels={"FL": WheelSpec("FL")}), calibration=calibration)
        codes = [diag.decode(m.data, decode_choices=False)["FaultCode"] for m in can.LogReader(str(out))
                 if m.arbitration_id == diag.frame_id]
        assert len(codes) > 30
        return counters["wheels"]["FL"]["faults_raised"].get("SENSOR_DISAGREEMENT", 0), sum(c == 9 for c in codes)
    raised, frames = disagreement(None)
    assert raised >= 1 and frames >= 2, (raised, frames)       # the false alarm the lag causes
    assert disagreement(cal) == (0, 0)


@pytest.mark.parametrize("effects,expected", [
    ({"FL.sincos.offset_sin": 0.08, "FL.sincos.gain_sin": 1.03},
     {"sincos_offset": {"offset_sin": 0.08, "offset_cos": 0.0}, "sincos_gain": {"gain_ratio": 1.03}}),
    ({"FL.sincos.harmonic3": 0.01}, {"sincos_harmonic_3": {"h3_re": 0.01, "h3_im": 0.0}}),
])
def test_sincos_effects_are_found_in_an_abs_stop(tmp_path, effects, expected):
    """A braking log: the one-period reference cannot follow ABS cycling, so the Sin-Cos effects are fitted
    on the radius, and the tone wheel of the same wheel tells look-alikes apart (a 3rd harmonic distorts the
    radius exactly like unequal gains, with the opposite angle error)."""
    cfg = build_config(None, ("FL",))
    p = tmp_path / "abs_fx.log"
    write_log(p, generate_frames(make_scenario("abs"), sensors_for(cfg, effects), seed=5))
    res = analyze(p, tmp_path / "rep", plots=False)
    sc = res["wheels"]["FL"]["sincos"]
    assert sc["fit_mode"] == "radius" and sc["motion_ratio"] > 1.5
    assert {e["name"] for e in sc["effects"]} == set(expected), [t for t in sc["trials"] if t["eligible"]]
    for e in sc["effects"]:
        for k, truth in expected[e["name"]].items():
            assert abs(e["params"][k] - truth) < max(4 * e["uncertainty"][k], 1e-3 * abs(truth) + 2e-4), (k, e)
    before, after = sc["error_before"], sc["error_after"]
    assert after["radius_rms"] < before["radius_rms"] / 3
    assert after["speed_rms_vs_tonewheel"] < before["speed_rms_vs_tonewheel"] / 2
    assert "Motion-limited log" in (tmp_path / "rep" / "report.md").read_text()


def test_tone_wheel_teeth_are_measured_against_the_sincos_motion_in_an_abs_stop(tmp_path):
    """ABS cycling swamps the one-revolution reference of the tone wheel too; the calibrated Sin-Cos sensor
    of the same wheel follows the motion and shares none of the teeth's errors, so the per-tooth table is
    identified against it."""
    import tomllib
    cfg = build_config(None, ("FL",))
    fx = {"FL.encoder.pitch_error": 0.02, "FL.encoder.eccentricity": 0.003}
    p = tmp_path / "abs_tw.log"
    sens = sensors_for(cfg, fx)
    write_log(p, generate_frames(make_scenario("abs"), sens, seed=5))
    res = analyze(p, tmp_path / "rep", plots=False)
    enc = res["wheels"]["FL"]["encoder"]
    assert {e["name"] for e in enc["effects"]} == {"tonewheel_tooth_pitch", "tonewheel_eccentricity"}
    assert enc["error_after"]["angle_rms"] < enc["error_before"]["angle_rms"] / 3
    tw = sens["FL"].encoder
    pitch = 2 * np.pi / tw.ppr
    err = np.random.default_rng(tw.seed).normal(0.0, tw.pitch_error, tw.ppr) * pitch
    truth = err + tw.eccentricity * np.sin(np.arange(tw.ppr) * pitch + tw.eccentricity_phase)
    table = np.array(tomllib.loads((tmp_path / "rep" / "calibration.toml").read_text())
                     ["wheels"]["FL"]["encoder"]["tooth_error"])
    # the gateway counts edges from an arbitrary first tooth: compare at the best alignment
    miss = min(np.std((np.roll(truth, -k) - table)) for k in range(tw.ppr))
    assert miss < 0.1 * np.std(truth), (miss, np.std(truth))


def test_everything_at_once_in_an_abs_stop(tmp_path):
    """Sin-Cos offset and gains, tone-wheel pitch errors and eccentricity and a 4 ms latency of the Sin-Cos
    ECU, in one braking log: each named on its sensor, the latency between them."""
    cfg = build_config(None, ("FL",))
    fx = {"FL.sincos.offset_sin": 0.08, "FL.sincos.gain_sin": 1.03, "FL.encoder.pitch_error": 0.02,
          "FL.encoder.eccentricity": 0.003, "FL.sincos_latency_s": 0.004}
    p = tmp_path / "abs_all.log"
    write_log(p, generate_frames(make_scenario("abs"), sensors_for(cfg, fx), seed=5))
    res = analyze(p, tmp_path / "rep", plots=False)
    sc, enc = res["wheels"]["FL"]["sincos"], res["wheels"]["FL"]["encoder"]
    assert {e["name"] for e in sc["effects"]} == {"sincos_offset", "sincos_gain"}
    assert {e["name"] for e in enc["effects"]} == {"tonewheel_tooth_pitch", "tonewheel_eccentricity"}
    assert sc["error_after"]["radius_rms"] < sc["error_before"]["radius_rms"] / 3
    assert enc["error_after"]["angle_rms"] < enc["error_before"]["angle_rms"] / 3
    d = res["between_sensors"]["FL"]["relative_delay"]
    assert d["eligible"] and abs(d["params"]["sincos_lag_s"] - 0.004) < 3e-4
