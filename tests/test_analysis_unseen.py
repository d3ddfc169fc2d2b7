"""Sensor effects the catalogue does not have: the analysis must say what it sees, force nothing, and never
"correct" the angle worse. Each sensor here is a model no catalogued effect describes."""
from dataclasses import dataclass

import numpy as np
import pytest

from gateway.analysis import analyze
from gateway.config import build_config
from gateway.sim import SinCosSensor, generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for
from gateway.sim.sensors import ADC_LSB, ADC_MAX, ADC_MIN


def _codes(s, c):
    rs, rc = np.rint(s / ADC_LSB), np.rint(c / ADC_LSB)
    over = (rs < ADC_MIN) | (rs > ADC_MAX) | (rc < ADC_MIN) | (rc > ADC_MAX)
    return np.clip(rs, ADC_MIN, ADC_MAX).astype(np.int64), np.clip(rc, ADC_MIN, ADC_MAX).astype(np.int64), over


@dataclass
class AmplitudeModulated(SinCosSensor):
    """An eccentric magnet: the amplitude varies once per mechanical revolution; the angle is exact."""
    depth: float = 0.03

    def sample(self, motion, t, rng):
        th = motion.at(t)[0]
        a = self.amplitude * (1 + self.depth * np.cos(th))
        e = self.periods * th
        n = rng.normal(0, self.noise, (2, len(t)))
        return _codes(a * np.sin(e) + n[0], a * np.cos(e) + n[1])


@dataclass
class Jittered(SinCosSensor):
    """The ECU samples at instants that jitter by 30 us RMS around the nominal ones."""
    jitter: float = 30e-6

    def sample(self, motion, t, rng):
        e = self.periods * motion.at(t + rng.normal(0, self.jitter, len(t)))[0]
        n = rng.normal(0, self.noise, (2, len(t)))
        return _codes(self.amplitude * np.sin(e) + n[0], self.amplitude * np.cos(e) + n[1])


@dataclass
class Spiky(SinCosSensor):
    """0.2 % of the sine samples hit by a 0.5 V spike (EMI)."""

    def sample(self, motion, t, rng):
        e = self.periods * motion.at(t)[0]
        n = rng.normal(0, self.noise, (2, len(t)))
        s = self.amplitude * np.sin(e) + n[0]
        s[rng.random(len(t)) < 0.002] += 0.5
        return _codes(s, self.amplitude * np.cos(e) + n[1])


def run(tmp_path, sensor_cls, periods=1, analyse_periods=None):
    spec = f"FL:periods={periods}"
    cfg = build_config(None, (spec,))
    sens = sensors_for(cfg)
    sens["FL"].sincos = sensor_cls(periods=periods)
    p = tmp_path / "u.log"
    write_log(p, generate_frames(make_scenario("constant", 6.0, speed=80.0), sens, seed=3))
    return analyze(p, tmp_path / "rep", plots=False,
                   wheel_specs=(f"FL:periods={analyse_periods or periods}",))


@pytest.mark.parametrize("periods", [1, 4])
def test_amplitude_modulation_is_catalogued_not_taken_for_an_offset(tmp_path, periods):
    """Its radius looks like an offset's at P = 1, but correcting it as one would put an error into the angle
    (measured before the guard: speed error 0.14 -> 0.85 rad/s); the angle must not get worse. It is the
    catalogued once-per-revolution amplitude (issue 11 point 10), fitted on the radius: depth 3 %, and the
    expected radius it gives for the health checks is in calibration.toml (radius_revolution, read by the
    gateway: tests/test_calibration_time.py)."""
    e = run(tmp_path, AmplitudeModulated, periods)["wheels"]["FL"]["sincos"]
    assert [x["name"] for x in e["effects"]] == ["sincos_amplitude_revolution"], e["effects"]
    p = e["effects"][0]["params"]
    assert abs(np.hypot(p["amp_cos"], p["amp_sin"]) - 0.03) < 0.001, p
    assert e["error_after"]["speed_rms"] <= e["error_before"]["speed_rms"]
    before, after = e["effects"][0]["radius_rms_vs_expected"]
    assert after * 3 < before, (before, after)
    assert e["unexplained"].startswith("Nothing left to explain"), e["unexplained"]
    cal = (tmp_path / "rep" / "calibration.toml").read_text()
    assert "[wheels.FL.sincos.radius_revolution]" in cal
    from gateway.calibration import load_calibration
    sc = load_calibration(tmp_path / "rep" / "calibration.toml")["FL"].sincos     # read by the gateway
    assert (sc.revolution_cos, sc.revolution_sin, sc.revolution_periods) == (p["amp_cos"], p["amp_sin"], periods)


def test_sample_timing_jitter_is_named_with_its_size(tmp_path):
    e = run(tmp_path, Jittered, 4)["wheels"]["FL"]["sincos"]
    assert e["effects"] == []
    noise = [f for f in e["findings"] if f["kind"] == "timing_noise"]
    assert noise and 24 < noise[0]["jitter_us"] < 36, e["findings"]
    assert "jitter" in e["unexplained"] and "not the wheel's motion" in e["fit_note"]


def test_impulsive_outliers_are_counted(tmp_path):
    e = run(tmp_path, Spiky)["wheels"]["FL"]["sincos"]
    assert e["effects"] == []
    out = [f for f in e["findings"] if f["kind"] == "outliers" and f["channel"] == "radius"]
    assert out and out[0]["max_sigma"] > 20 and "impulsive outliers" in e["unexplained"]


def test_a_wrong_periods_setting_is_called_a_configuration_error(tmp_path):
    res = run(tmp_path, SinCosSensor, periods=4, analyse_periods=1)
    bs = res["between_sensors"]["FL"]
    assert abs(bs["speed_ratio"] - 4.0) < 0.01 and "periods = 4.00" in bs["configuration"]
    assert "Configuration error" in (tmp_path / "rep" / "report.md").read_text()


def test_a_missing_tooth_shows_as_one_edge_fewer_per_revolution(tmp_path):
    from gateway.sim.sensors import ToneWheel

    @dataclass
    class MissingTooth(ToneWheel):
        def edge_angles(self, a, b):
            e = super().edge_angles(a, b)
            k = np.rint(e / (2 * np.pi / self.ppr)).astype(int)
            return e[np.mod(k, self.ppr) != 0]

    cfg = build_config(None, ("FL",))
    sens = sensors_for(cfg)
    sens["FL"].encoder = MissingTooth(ppr=48)
    p = tmp_path / "miss.log"
    write_log(p, generate_frames(make_scenario("constant", 6.0, speed=80.0), sens, seed=3))
    bs = analyze(p, tmp_path / "rep", plots=False)["between_sensors"]["FL"]
    assert abs(bs["speed_ratio"] - 48 / 47) < 0.003 and "ppr = 47.0" in bs["configuration"]
