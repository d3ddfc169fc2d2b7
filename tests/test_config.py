"""Configuration: wheel specs and TOML, validated up front with errors naming key, value and expectation."""
import subprocess
import sys
from pathlib import Path

import pytest

from gateway.config import ConfigError, WheelSpec, build_config, config_from_dict, load_config_file, parse_wheel_spec

CLI = str(Path(sys.executable).parent / "can-gateway")


def test_defaults_are_four_wheels_both_sensors():
    cfg = build_config(None)
    assert list(cfg.wheels) == ["FL", "FR", "RL", "RR"]
    s = cfg.wheels["FL"]
    assert (s.sensors, s.periods, s.ppr, s.radius, s.output_rate) == ("sincos+encoder", 1, 48, 0.30, 100.0)


def test_spec_parsing():
    s = parse_wheel_spec("rl:sensors=encoder,ppr=60,radius=0.31,output-rate=200,estimator=mt")
    assert s == WheelSpec("RL", sensors="encoder", ppr=60, radius=0.31, output_rate=200.0, estimator="mt")
    assert s.primary == "mt"


@pytest.mark.parametrize("text,fragment", [
    ("XX", "position 'XX'"),
    ("FL:ppr=0", "ppr = '0'"),
    ("FL:ppr=4.5", "ppr = '4.5'"),
    ("FL:radius=-1", "radius = '-1'"),
    ("FL:output-rate=1000", "output-rate = '1000'"),
    ("FL:sensors=laser", "sensors = 'laser'"),
    ("FL:estimator=magic", "estimator = 'magic'"),
    ("FL:colour=red", "unknown key 'colour'"),
    ("FL:ppr", "'ppr' is not key=value"),
    ("FL:sensors=encoder,estimator=sg", "needs a sincos sensor"),
    ("FL:lock-speed=1.0,release-speed=0.5", "release-speed"),
])
def test_spec_errors_name_the_key_and_value(text, fragment):
    with pytest.raises(ConfigError) as e:
        parse_wheel_spec(text)
    assert fragment in str(e.value)


def test_toml_file_and_command_line_override(tmp_path):
    p = tmp_path / "gw.toml"
    p.write_text('[bus]\ninterface = "socketcan"\nchannel = "can1"\n\n'
                 '[wheels.FL]\nsensors = "sincos"\nradius = 0.32\n\n[wheels.RR]\nppr = 60\n')
    cfg = build_config(str(p), ("FL:radius=0.29", "FR"), channel="vcan3")
    assert list(cfg.wheels) == ["FL", "FR", "RR"]
    assert cfg.wheels["FL"].sensors == "sincos" and cfg.wheels["FL"].radius == 0.29
    assert cfg.wheels["RR"].ppr == 60
    assert cfg.bus.interface == "socketcan" and cfg.bus.channel == "vcan3"


@pytest.mark.parametrize("data,fragment", [
    ({"buss": {}}, "unknown table or key 'buss'"),
    ({"bus": {"speed": 5}}, "[bus] unknown key 'speed'"),
    ({"bus": {"bitrate": "fast"}}, "bitrate = 'fast'"),
    ({"wheels": {"FX": {}}}, "[wheels.FX]"),
    ({"wheels": {"FL": {"ppr": True}}}, "ppr = True"),
    ({"wheels": {"FL": {"radius": "0.3"}}}, None),   # numbers as strings are accepted from TOML too
    ({"wheels": {"FL": 3}}, "[wheels.FL] must be a table"),
])
def test_toml_errors(data, fragment):
    if fragment is None:
        assert config_from_dict(data).wheels["FL"].radius == 0.3
        return
    with pytest.raises(ConfigError) as e:
        config_from_dict(data, "gw.toml")
    assert fragment in str(e.value) and "gw.toml" in str(e.value)


def test_broken_toml_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[wheels.FL\nppr = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config_file(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config_file(tmp_path / "missing.toml")


def test_check_config_command(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('[wheels.FL]\nsensors = "sincos+encoder"\nradius = 0.30\n')
    p = subprocess.run([CLI, "check-config", str(good)], capture_output=True, text=True)
    assert p.returncode == 0 and "FL: sensors=sincos+encoder" in p.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text('[wheels.FL]\nperiods = 0\n')
    p = subprocess.run([CLI, "check-config", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2 and "periods = 0" in p.stderr and "integer >= 1" in p.stderr


def test_example_config_shipped_with_the_unit_is_valid():
    cfg = load_config_file(Path(__file__).parent.parent / "systemd" / "can-gateway.example.toml")
    assert cfg.wheels
