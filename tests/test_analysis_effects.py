"""``gateway.analysis``: each catalogued sensor effect, injected alone (and two at once) into simulated data
the analyser is told nothing about, is named, its parameters are recovered within their reported
uncertainty, and the held-out error after is at least 3x smaller than before.

Logs are short (3-4 s, one wheel) so the whole file runs in well under a minute.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from gateway.analysis import REGISTRY, analyze
from gateway.config import build_config
from gateway.sim import SinCosSensor, generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for
from gateway.sim.scenarios import WHEELS, Scenario, WheelMotion, _grid

TOL = 3.0          # sigmas
REL_TOL = 0.01     # plus 1 % of the true value: model tolerance (linearised corrections, spline reference)


def sweep(duration=4.0, w0=100.0, dw=60.0, period=4.0, radius=0.30) -> Scenario:
    """Speed swept smoothly 40 .. 160 rad/s: speed-dependent effects become distinguishable."""
    t = _grid(duration)
    om = w0 + dw * np.sin(2 * np.pi * t / period)
    wheels = {w: WheelMotion(t, om, np.gradient(om, t)) for w in WHEELS}
    return Scenario("sweep", duration, wheels, om * radius, t, {})


def simulate(tmp_path, effects=None, scenario=None, wheel="FL", seed=3, sensors=None, name="sim"):
    cfg = build_config(None, (wheel,))
    sc = scenario or make_scenario("constant", 4.0, speed=100.0)
    sens = sensors or sensors_for(cfg, effects or {})
    path = tmp_path / f"{name}.log"
    write_log(path, generate_frames(sc, sens, seed=seed))
    return path, sc


def run(tmp_path, path, **kw):
    return analyze(path, tmp_path / "report", plots=False, **kw)


def check(entry, name, truth: dict, ratio=3.0):
    names = [e["name"] for e in entry["effects"]]
    assert name in names, f"{name} not found; found {names}; trials {entry['trials']}"
    eff = next(e for e in entry["effects"] if e["name"] == name)
    for k, v in truth.items():
        fit, sig = eff["params"][k], eff["uncertainty"][k]
        assert abs(fit - v) < TOL * sig + REL_TOL * abs(v) + 1e-9, f"{k}: fit {fit} +- {sig}, truth {v}"
    b, a = entry["error_before"]["speed_rms"], entry["error_after"]["speed_rms"]
    assert a * ratio <= b, f"speed_rms {b} -> {a} not {ratio}x smaller"
    return eff


CASES = [
    ("sincos_offset", {"sincos.offset_sin": 0.1, "sincos.offset_cos": -0.05}, None,
     {"offset_sin": 0.1, "offset_cos": -0.05}),
    ("sincos_gain", {"sincos.gain_sin": 1.03}, None, {"gain_ratio": 1.03}),
    ("sincos_quadrature", {"sincos.quadrature": 0.03}, None, {"quadrature": 0.03}),
    ("sincos_channel_delay", {"sincos.channel_delay": 2e-4}, "sweep", {"channel_delay": 2e-4}),
    ("sincos_harmonic_3", {"sincos.harmonic3": 0.01}, None, {"h3_re": 0.01, "h3_im": 0.0}),
    ("sincos_clock_rate", {"sincos_drift_ppm": 6000}, None, {"clock_ppm": 6000.0}),
]


@pytest.mark.parametrize("name,effects,scenario,truth", CASES, ids=[c[0] for c in CASES])
def test_sincos_effect_found_and_recovered(tmp_path, name, effects, scenario, truth):
    path, _ = simulate(tmp_path, effects, sweep() if scenario == "sweep" else None)
    res = run(tmp_path, path)
    entry = res["wheels"]["FL"]["sincos"]
    check(entry, name, truth)
    # the other sensor of the wheel is clean: nothing may be attributed to it
    assert res["wheels"]["FL"]["encoder"]["effects"] == []
    if name != "sincos_clock_rate":
        assert entry["error_after"]["radius_rms"] * 3 <= entry["error_before"]["radius_rms"]


@dataclass
class ConjugateHarmonicSensor(SinCosSensor):
    """A 3rd-harmonic distortion turning the other way (exp(-3j th)): the sine flattened, the cosine peaked."""

    h: float = 0.01

    def sample(self, motion, t, rng):
        rs, rc, over = super().sample(motion, t, rng)
        th = self.periods * motion.at(t)[0]
        rs = rs - np.rint(self.amplitude * self.h * np.sin(3 * th) / 0.0025).astype(np.int64)
        rc = rc + np.rint(self.amplitude * self.h * np.cos(3 * th) / 0.0025).astype(np.int64)
        return rs, rc, over


def test_sincos_conjugate_harmonic(tmp_path):
    cfg = build_config(None, ("FL",))
    sens = sensors_for(cfg)
    sens["FL"].sincos = ConjugateHarmonicSensor(h=0.01, noise=0.0)
    path, _ = simulate(tmp_path, sensors=sens)
    entry = run(tmp_path, path)["wheels"]["FL"]["sincos"]
    # rounding the added harmonic to ADC codes is the only noise here: the tolerance is that of the model
    eff = next(e for e in entry["effects"] if e["name"] == "sincos_harmonic_m3")
    assert abs(eff["params"]["hm3_re"] - 0.01) < 3 * eff["uncertainty"]["hm3_re"] + 3e-4
    assert entry["error_after"]["speed_rms"] * 3 <= entry["error_before"]["speed_rms"]


def test_encoder_clock_rate(tmp_path):
    path, _ = simulate(tmp_path, {"encoder_drift_ppm": 3000})
    res = run(tmp_path, path)
    check(res["wheels"]["FL"]["encoder"], "encoder_clock_rate", {"clock_ppm": 3000.0})
    assert res["wheels"]["FL"]["sincos"]["effects"] == []


def test_tonewheel_eccentricity(tmp_path):
    path, _ = simulate(tmp_path, {"encoder.eccentricity": 0.003, "encoder.eccentricity_phase": 0.7})
    res = run(tmp_path, path)
    eff = check(res["wheels"]["FL"]["encoder"], "tonewheel_eccentricity", {})
    a, b = eff["params"]["ecc_cos"], eff["params"]["ecc_sin"]
    amp = math.hypot(a, b)
    s_amp = math.hypot(a * eff["uncertainty"]["ecc_cos"], b * eff["uncertainty"]["ecc_sin"]) / amp
    assert abs(amp - 0.003) < TOL * s_amp + REL_TOL * 0.003
    assert res["wheels"]["FL"]["sincos"]["effects"] == []


def _aligned(pattern, truth):
    """Best cyclic alignment of a per-tooth table with the truth (the edge count's origin is arbitrary)."""
    best = None
    for k in range(len(truth)):
        d = np.roll(pattern, k) - truth
        d -= d.mean()
        if best is None or np.sum(d * d) < np.sum(best[1] ** 2):
            best = (k, d)
    return best


def test_tonewheel_tooth_pitch(tmp_path):
    ppr, pe, seed = 48, 0.02, 11
    path, _ = simulate(tmp_path, {"encoder.pitch_error": pe, "encoder.seed": seed})
    res = run(tmp_path, path)
    entry = res["wheels"]["FL"]["encoder"]
    check(entry, "tonewheel_tooth_pitch", {})
    # the whole per-tooth table (pitch pattern + once-per-revolution part if selected too) against the truth
    table = np.zeros(ppr)
    var = np.zeros(ppr)
    for e in entry["effects"]:
        if "pattern" in e:
            table += e["pattern"]
            var += np.square(e["pattern_sigma"])
    truth = np.random.default_rng(seed).normal(0.0, pe, ppr) * 2 * np.pi / ppr
    truth -= truth.mean()
    k, d = _aligned(table, truth)
    assert np.all(np.abs(d) < TOL * np.sqrt(np.roll(var, k)) + 2e-5), np.abs(d).max()


def test_two_effects_at_once(tmp_path):
    path, _ = simulate(tmp_path, {"sincos.offset_cos": 0.08, "sincos.quadrature": 0.03,
                                  "encoder.eccentricity": 0.002})
    res = run(tmp_path, path)
    sc = res["wheels"]["FL"]["sincos"]
    check(sc, "sincos_offset", {"offset_sin": 0.0, "offset_cos": 0.08})
    check(sc, "sincos_quadrature", {"quadrature": 0.03})
    check(res["wheels"]["FL"]["encoder"], "tonewheel_eccentricity", {})
    # both sensors calibrated: they agree better than before
    bs = res["between_sensors"]["FL"]
    assert bs["error_after"]["speed_rms"] * 3 <= bs["error_before"]["speed_rms"]


def test_rolling_radius_against_vehicle_ref(tmp_path):
    """The gateway is configured with a 2 % too large radius: the wheel's linear speed disagrees with
    VEHICLE_REF by a fixed ratio - a rolling-radius effect, not a sensor error."""
    path, _ = simulate(tmp_path, scenario=sweep())
    res = run(tmp_path, path, wheel_specs=("FL:radius=0.306",))
    entry = res["wheels"]["FL"]["wheel_speed_vs_ref"]
    eff = check(entry, "rolling_radius", {"scale_FL": 0.02}, ratio=3.0)
    assert eff["corrects"]


def test_catalogue_is_documented():
    for e in REGISTRY.values():
        assert e.name and e.sensor and e.tied_to and e.signature, e


def once_per_rev_motion(duration=4.0, w0=100.0, a=2.0) -> Scenario:
    """The WHEEL's speed truly varies once per revolution (an out-of-round tyre): omega = w0 + a sin(theta)."""
    t = _grid(duration)
    dt = t[1] - t[0]
    th = np.empty_like(t)
    th[0] = 0.0
    for i in range(len(t) - 1):          # 40k steps: fine for a test
        th[i + 1] = th[i] + dt * (w0 + a * math.sin(th[i] + 0.5 * dt * (w0 + a * math.sin(th[i]))))
    om = w0 + a * np.sin(th)
    wheels = {w: WheelMotion(t, om, np.gradient(om, t)) for w in WHEELS}
    return Scenario("once-per-rev", duration, wheels, om * 0.3, t, {})


def test_true_once_per_revolution_motion_is_not_corrected(tmp_path):
    """Both sensors see the wheel's real once-per-revolution speed variation: the tone-wheel analysis alone
    would call it eccentricity, but correcting it would make the wheel's two sensors disagree - it is kept
    as motion and reported, and nothing is written to the calibration for it."""
    path, _ = simulate(tmp_path, scenario=once_per_rev_motion())
    res = run(tmp_path, path)
    enc = res["wheels"]["FL"]["encoder"]
    assert not [e for e in enc["effects"] if e["name"].startswith("tonewheel")], enc["effects"]
    sc = res["wheels"]["FL"]["sincos"]
    if enc.get("fit_mode") == "against_sincos":
        # the ripple swamps the one-revolution reference: the teeth are measured against the Sin-Cos motion,
        # where the wheel's own ripple cancels, and the Sin-Cos residual is called wheel motion
        assert "once-per-revolution" in enc["fit_note"]
        assert sc["unexplained"].startswith("Structure remains, but it is wheel motion")
    else:
        assert enc.get("vetoed") and "true wheel motion" in enc["unexplained"]
    assert sc["effects"] == [] and sc["unexplained"].startswith("Structure remains")
    assert "tooth_error" not in (tmp_path / "report" / "calibration.toml").read_text()
