"""Per-wheel speed and acceleration delays (issue 15): the keys, each estimator's mapping, the measured delay,
and what the commands say."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.config import ConfigError, GatewayConfig, WheelSpec, config_from_dict, parse_wheel_spec
from gateway.estimators import ESTIMATORS, declared_delays, make_estimator

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
CLI = [str(Path(sys.executable).parent / "can-gateway")]
FS = 1000.0


@pytest.mark.parametrize("text,seconds", [("5ms", 0.005), ("0.005", 0.005), ("5000us", 0.005), ("0.005 s", 0.005),
                                          ("2.5ms", 0.0025), ("0", 0.0), ("500ms", 0.5)])
def test_delay_with_or_without_a_unit(text, seconds):
    spec = parse_wheel_spec(f"FL:delay={text},accel-delay={text}")
    assert spec.delay == pytest.approx(seconds, abs=1e-15) and spec.accel_delay == pytest.approx(seconds, abs=1e-15)


@pytest.mark.parametrize("value", ["5min", "-1ms", "nan", "0.6", "", "ms", True])
def test_bad_delay_names_key_and_value(value):
    with pytest.raises(ConfigError, match=r"\[wheels.FL\]: accel-delay = .* is not valid; expected the acceleration's "
                                          r"delay in s or with a unit"):
        config_from_dict({"wheels": {"FL": {"accel-delay": value}}})


def test_command_line_and_toml_give_the_same_wheel():
    a = parse_wheel_spec("FL:delay=10ms,accel-delay=20ms")
    b = config_from_dict({"wheels": {"FL": {"delay": "10ms", "accel-delay": 0.02}}}).wheels["FL"]
    assert a == b and a.delays_for("phase-fit") == {"delay": 0.01, "accel_delay": 0.02}
    assert a.delays_for("mt") == {}                  # the cross-check sensor keeps its own
    fused = parse_wheel_spec("FL:estimator=fused,accel-delay=30ms")
    assert fused.delay_estimator == "phase-fit" and fused.delays_for("phase-fit") == {"accel_delay": 0.03}


# what each estimator gives, or the error it gives instead: (name, delay, accel_delay) -> declared delays
HONOURED = [("phase-fit", 0.010, 0.020), ("phase-fit", 0.0025, 0.0), ("phase-fit", 0.05, 0.05),
            ("sg", 0.007, 0.007), ("sg-offline", 0.010, None), ("phase-kf", 0.008, 0.008),
            ("pll", 0.002, 0.006), ("pll", 0.010, None), ("mt", 0.010, 0.020), ("m", 0.0025, None),
            ("dlmt", None, 0.015), ("fused", 0.004, 0.025)]
REFUSED = [("sg", 0.005, 0.010, "cannot differ"), ("sg", 0.0075, None, "whole number of samples"),
           ("sg", 0.001, None, "from 2 ms"), ("phase-kf", 0.005, 0.02, "cannot differ"),
           ("phase-kf", 0.0025, 0.0025, "at whole samples"),
           ("pll", 0.1, None, "gives 0.056 ms to"), ("pll", 0.003, 0.001, "it gives"),
           ("mt", 0.004, None, "steps of 2.5 ms"), ("mt", 0.005, 0.005, "twice the speed's"),
           ("t", 0.005, None, "half a frame"), ("tsa", 0.005, None, "no filter delay"),
           ("tsa-nrls", None, 0.01, "no filter delay"), ("notch", 0.01, None, "set by the wheel's speed")]


def _sensors(name):
    return {"sincos": "sincos", "encoder": "encoder", "both": "sincos+encoder"}[ESTIMATORS[name].sensor]


@pytest.mark.parametrize("name,delay,accel_delay", HONOURED)
def test_estimator_gives_the_delay_asked(name, delay, accel_delay):
    keys = ",".join(f"{k}={1e3 * v:g}ms" for k, v in (("delay", delay), ("accel-delay", accel_delay)) if v is not None)
    spec = parse_wheel_spec(f"FL:sensors={_sensors(name)},estimator={name},{keys}")
    est = make_estimator(spec.delay_estimator, sample_rate=FS, periods=1, ppr=48,
                         **spec.delays_for(spec.delay_estimator))
    d, da = declared_delays(est)
    if delay is not None:
        assert d == pytest.approx(delay, abs=1e-9)
    if accel_delay is not None:
        assert da == pytest.approx(accel_delay, abs=1e-9)


@pytest.mark.parametrize("name,delay,accel_delay,says", REFUSED)
def test_estimator_that_cannot_says_why(name, delay, accel_delay, says):
    table = {"sensors": _sensors(name), "estimator": name}
    table.update({k: v for k, v in (("delay", delay), ("accel-delay", accel_delay)) if v is not None})
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"wheels": {"FR": table}}, "config x.toml")
    msg = str(exc.value)
    assert msg.startswith(f"config x.toml: [wheels.FR]: estimator {name}: ")
    assert says in msg and "\n" not in msg
    asked = delay if delay is not None else accel_delay
    assert f"{asked * 1e3:.6g} ms" in msg                  # the value as the user gave it


def _ideal(name):
    from accuracy import ideal_data
    return ideal_data(name)


@pytest.fixture(scope="module")
def ideal():
    return {n: _ideal(n) for n in ("linear", "parabolic")}


@pytest.mark.parametrize("text", ["FL:delay=10ms,accel-delay=20ms", "FL:delay=2ms,accel-delay=50ms",
                                  "FL:delay=3.5ms,accel-delay=7.25ms", "FL:estimator=sg,delay=8ms",
                                  "FL:estimator=pll,delay=2ms,accel-delay=6ms", "FL:estimator=phase-kf,delay=12ms"])
def test_configured_delay_is_the_measured_one(ideal, text):
    """Speed delay measured on the noise-free linear ramp, acceleration delay on the parabolic braking (the
    benchmark's instrument): within one sample period of what the wheel was configured with. Not ``sg``'s
    acceleration: eq. 8 on cubic fits of the sinusoids has a speed-dependent bias that no time shift explains
    (docs/accuracy.md, declared and measured delays)."""
    from accuracy import measure_delays
    spec = parse_wheel_spec(text)
    cls = ESTIMATORS[spec.delay_estimator]
    params = dict(sample_rate=FS, **cls.delay_parameters(spec.delay, spec.accel_delay, FS))
    m = measure_delays(cls, params, ideal)
    want_v = spec.delay
    want_a = spec.accel_delay if spec.accel_delay is not None else declared_delays(cls(**params))[1]
    assert m["speed_measured_s"] == pytest.approx(want_v, abs=1.0 / FS)
    if spec.delay_estimator != "sg":
        assert m["accel_measured_s"] == pytest.approx(want_a, abs=1.0 / FS)


@settings(max_examples=25, deadline=None)
@given(accel_delay=st.floats(0.0, 0.1), delay=st.floats(0.0, 0.05), jerk=st.floats(-500.0, 500.0))
def test_phase_fit_acceleration_describes_its_own_instant(accel_delay, delay, jerk):
    """Noise-free cubic phase (constant jerk): the cubic acceleration fit is exact at any lag, so the value is
    alpha(t_sample - accel_delay), whatever the speed's delay."""
    t = np.arange(400) / FS
    w0, a0 = 80.0, -150.0
    th = w0 * t + a0 * t ** 2 / 2 + jerk * t ** 3 / 6
    est = make_estimator("phase-fit", delay=delay, accel_delay=accel_delay, sample_rate=FS)
    out = type(est).batch(t, 4.5 * np.sin(th), 4.5 * np.cos(th), sample_rate=FS, delay=delay,
                          accel_delay=accel_delay)
    ok = np.isfinite(out["accel"])
    assert ok.sum() > 100
    np.testing.assert_allclose(out["accel"][ok], a0 + jerk * (t[ok] - accel_delay), atol=2e-3 * (1 + abs(jerk)))
    # the speed is there from its own (shorter) window on
    assert np.isfinite(out["speed"]).sum() >= ok.sum()


def test_engine_runs_the_configured_estimator():
    """The engine builds the wheel's estimator with its delays: its kernel state is the configured one's."""
    from gateway.core import GatewayCore
    from gateway.estimators.dispatch_sincos import sincos_kernel_state
    spec = parse_wheel_spec("FL:delay=10ms,accel-delay=20ms")
    core = GatewayCore(GatewayConfig(wheels={"FL": spec}))
    f0, f1 = core.est_off[0, 0:2]
    _, f, _ = sincos_kernel_state(make_estimator("phase-fit", sample_rate=FS, periods=1, delay=0.01,
                                                 accel_delay=0.02))
    np.testing.assert_array_equal(core.est_f[f0:f1], f)
    default = GatewayCore(GatewayConfig(wheels={"FL": WheelSpec("FL")}))
    g0, g1 = default.est_off[0, 0:2]
    assert g1 - g0 != f1 - f0          # another window: the delays are not ignored


def test_commands_say_estimator_and_delays(tmp_path):
    from gateway.cli.common import wheels_summary
    from gateway.cli.demo import delay_note
    cfg = GatewayConfig(wheels={"FL": parse_wheel_spec("FL:delay=10ms,accel-delay=20ms"),
                                "RR": parse_wheel_spec("RR:sensors=encoder")})
    assert wheels_summary(cfg) == ("FL (sincos+encoder, phase-fit: speed 10 ms, accel 20 ms); RR (encoder, mt: speed "
                                   "5 ms, accel 10 ms); not run: FR, RL (each needs its own --wheel)")
    note = delay_note(GatewayConfig(wheels={"FL": WheelSpec("FL")}))
    assert "\n" not in note and "accel 15 ms behind (speed 5 ms)" in note and "accel-delay=" in note
    noise = float(note.split("noise ~")[1].split()[0])
    assert 3.0 < noise <= 10.0                      # the default's expected acceleration noise, the goal


def test_check_config_accepts_and_rejects_the_keys(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[wheels.FL]\ndelay = "10ms"\naccel-delay = 0.02\n[wheels.FR]\nestimator = "sg"\ndelay = "7ms"\n')
    p = subprocess.run(CLI + ["check-config", str(good)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "FL: sensors=sincos+encoder estimator=phase-fit" in p.stdout and "delay=10 ms accel-delay=20 ms" in p.stdout
    assert "delay=7 ms accel-delay=7 ms" in p.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[wheels.FL]\nestimator = "sg"\ndelay = "5ms"\naccel-delay = "15ms"\n'
                   '[wheels.FR]\ndelay = "fast"\n')
    p = subprocess.run(CLI + ["check-config", str(bad)], capture_output=True, text=True, timeout=300)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 2, p.stderr
    assert "[wheels.FL]: estimator sg: accel-delay = 15 ms cannot differ from delay = 5 ms" in lines[0]
    assert "[wheels.FR]: delay = 'fast' is not valid" in lines[1]
    assert "Traceback" not in p.stderr


def test_readme_example_config_lists_the_delays_and_loads():
    """The README's example config (its TOML block with [wheels.FL]) names both keys and passes the loader."""
    import re
    import tomllib
    text = (ROOT / "README.md").read_text()
    blocks = [b for b in re.findall(r"```toml\n(.*?)```", text, re.S) if "[wheels.FL]" in b]
    assert len(blocks) == 1
    data = tomllib.loads(blocks[0])
    assert {"delay", "accel-delay"} <= set(data["wheels"]["FL"])
    spec = config_from_dict(data, "README").wheels["FL"]
    assert (spec.delay, spec.accel_delay) == (0.005, 0.015)
