"""What a short or slow log can still tell, and what it cannot tell apart (benchmarks/false_findings.py cases).

- A 20 us Sin-Cos channel delay at constant speed is a quadrature error of delay x electrical speed: the
  analysis selects one of the two and names the other as what this log cannot tell it from, with its size.
- A 2 mV/s offset drift on a 6 s log (four blocks) is found as a drift, not taken for a constant offset.
- A 1 % rolling-radius error on a wheel at 0.9-2.1 m/s has a reference section (the gateway's own wheel
  speeds count from 0.5 m/s) and is found there.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import false_findings as bench  # noqa: E402
from gateway.analysis import analyze  # noqa: E402


def _analyse(tmp_path, case):
    log = tmp_path / "sim.log"
    bench.simulate_log(case, log)
    return analyze(log, tmp_path / "report", plots=False, wheel_specs=(bench.wheel_spec(case),)), tmp_path / "report"


def test_channel_delay_at_constant_speed_is_named_as_inseparable_from_quadrature(tmp_path):
    res, rep = _analyse(tmp_path, bench.Case("constant-40", "sincos", 1, "sincos_channel_delay"))
    effects = res["wheels"]["FL"]["sincos"]["effects"]
    assert len(effects) == 1, [e["name"] for e in effects]
    e = effects[0]
    pair = {"sincos_quadrature", "sincos_channel_delay"}
    assert e["name"] in pair
    rivals = {r["name"]: r for r in e.get("inseparable_from", [])}
    other = (pair - {e["name"]}).pop()
    assert other in rivals, e
    delay = (e["params"] if e["name"] == "sincos_channel_delay" else rivals[other]["params"])["channel_delay"]
    assert 16e-6 < delay < 24e-6, delay
    assert f"cannot tell it from {other}" in (rep / "report.md").read_text()


def test_distinct_effects_are_not_called_inseparable(tmp_path):
    res, _ = _analyse(tmp_path, bench.Case("random-drive", "sincos", 1, "sincos_gain"))
    effects = res["wheels"]["FL"]["sincos"]["effects"]
    assert [e["name"] for e in effects] == ["sincos_gain"]
    assert not effects[0].get("inseparable_from")


def test_offset_drift_on_a_six_second_log_is_a_drift(tmp_path):
    res, _ = _analyse(tmp_path, bench.Case("constant-40", "sincos", 1, "sincos_offset_drift"))
    names = [e["name"] for e in res["wheels"]["FL"]["sincos"]["effects"]]
    assert "sincos_offset_drift" in names, names
    drift = next(e for e in res["wheels"]["FL"]["sincos"]["effects"] if e["name"] == "sincos_offset_drift")
    assert abs(drift["params"]["rate_sin"] - 0.002) < 0.0008, drift["params"]


def test_radius_of_a_slow_wheel_is_judged(tmp_path):
    res, _ = _analyse(tmp_path, bench.Case("sweep-ripple-at-rotation", "sincos", 1, "rolling_radius"))
    section = res["wheels"]["FL"].get("wheel_speed_vs_ref")
    assert section is not None, "no reference section for a wheel at 0.9-2.1 m/s"
    assert [e["name"] for e in section["effects"]] == ["rolling_radius"], section["effects"]
