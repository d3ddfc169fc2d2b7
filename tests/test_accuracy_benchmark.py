"""The --quick accuracy benchmark, asserting the issue's goals with a margin (benchmarks/accuracy.py)."""
import json
import math
import sys
import types
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import accuracy  # noqa: E402

MARGIN = 0.9      # goals asserted 10 % tighter than stated ...
NOISE_MARGIN = 0.95   # ... except the noise floor, whose measured RMSE has ~4 % sampling error of its own


@pytest.fixture(scope="module")
def results():
    return accuracy.run(quick=True, include_encoder=False)


def test_schema(results):
    d = results["settings"]["default"]
    for key, rows in results["scenarios"].items():
        assert set(rows) >= {"sg", "pll", d, f"{d}@pll", "sg-offline"}, key
        for m, r in rows.items():
            assert {"speed_rmse", "accel_rmse", "delay_s", "bias", "us_per_sample", "delay_measured_s",
                    "delay_flag"} <= set(r), (key, m)
            assert r["stream_batch_maxdiff"] <= 1e-8, (key, m)
        assert {"speed_rmse", "accel_rmse"} <= set(results["bounds"][key])
    for scen in ("linear", "parabolic", "abs", "crawl", "highspeed", "lock"):
        assert scen in results["scenarios"]
    speeds = sorted(float(k[6:]) for k in results["scenarios"] if k.startswith("const-"))
    assert speeds[0] == 0.1 and speeds[-1] == 400.0


def test_goal_noise_floor_every_constant_point(results):
    d = results["settings"]["default"]
    for key, rows in results["scenarios"].items():
        if key.startswith("const-"):
            assert rows[d]["delay_s"] <= 0.005 + 1e-12
            assert rows[d]["speed_rmse"] <= NOISE_MARGIN * accuracy.GOAL_SPEED_RMSE, key


def test_goal_beats_sg_and_pll_at_equal_delay(results):
    d = results["settings"]["default"]
    for key, rows in results["scenarios"].items():
        for partner, mine in (("sg", d), ("pll", f"{d}@pll")):
            assert rows[mine]["delay_s"] == pytest.approx(rows[partner]["delay_s"], abs=1e-12)
            assert rows[mine]["speed_rmse"] < 0.95 * rows[partner]["speed_rmse"], (key, mine, partner)


def test_goal_delay_table_within_bound(results):
    d = results["settings"]["default"]
    delays = [row["delay_s"] for row in results["delay_table"]]
    assert delays == [0.002, 0.005, 0.010, 0.015, 0.020, 0.050]
    for row in results["delay_table"]:
        e = row[d]
        assert e["delay_s"] == e["accel_delay_s"] == row["delay_s"]     # both at the table's delay
        if row["delay_s"] not in accuracy.GOAL_DELAYS:
            continue
        assert e["speed_ratio"] <= MARGIN * accuracy.GOAL_BOUND_RATIO, row["delay_s"]
        assert e["accel_ratio"] <= MARGIN * accuracy.GOAL_BOUND_RATIO, row["delay_s"]
        assert e["speed_ratio"] > 0.9 and e["accel_ratio"] > 0.9     # a bound: not beaten by more than noise


def test_goal_lock(results):
    d = results["settings"]["default"]
    lock = results["lock"]
    assert lock[d]["detected"] and not lock[d]["false_lock"]
    assert lock[d]["latency_s"] <= MARGIN * accuracy.GOAL_LOCK_LATENCY
    assert not lock["mt"]["within_goal"]
    assert all(g["passed"] for g in results["goals"]), [g for g in results["goals"] if not g["passed"]]


def test_delays_declared_match_measured_for_the_default(results):
    d = results["settings"]["default"]
    dm = results["delays"][d]
    assert not dm["flag"]
    assert dm["speed_measured_s"] == pytest.approx(dm["declared_s"], abs=2e-4)
    assert dm["accel_measured_s"] == pytest.approx(dm["accel_declared_s"], abs=5e-4)
    assert results["delays"]["pll"]["speed_measured_s"] == pytest.approx(results["delays"]["pll"]["declared_s"],
                                                                         abs=5e-4)


def test_markdown_round_trip_and_encoder_merge(results, tmp_path, monkeypatch):
    stub = types.SimpleNamespace(encoder_results=lambda quick: {
        "scenarios": {"linear": {"mt": {"speed_rmse": 0.01, "accel_rmse": 14.0, "delay_s": 0.006, "bias": 0.0,
                                        "us_per_sample": 5.0}},
                      "enc60-constant": {"tsa": {"speed_rmse": 0.5, "accel_rmse": 50.0, "delay_s": 0.01,
                                                 "bias": 0.0, "us_per_sample": 9.0}}},
        "fig6": None})
    merged = json.loads(json.dumps(accuracy._clean(results)))
    monkeypatch.setattr(accuracy, "_encoder_module", lambda: stub)
    er = stub.encoder_results(True)
    for scen, rows in er["scenarios"].items():
        merged["scenarios"].setdefault(scen, {}).update(rows)
    p = tmp_path / "r.json"
    p.write_text(json.dumps(merged))
    md = tmp_path / "a.md"
    assert accuracy.main(["--from-json", str(p), "--md", str(md)]) == 0
    text = md.read_text()
    assert "## Delay / accuracy" in text and "enc60-constant" in text and "NOT MET" not in text


def test_goal_default_acceleration_for_braking_control(results):
    """The accel-delay default: at most 10 rad/s^2 RMS at every constant-speed point (6 mV on 4.5 V), where the
    acceleration at the speed's delay is several times that (issue 15)."""
    da = results["default_accel"]
    assert da["accel_delay_s"] > da["delay_s"]
    assert da["accel_rmse_max"] <= MARGIN * accuracy.GOAL_ACCEL_RMSE
    assert da["before"]["accel_rmse_max"] > 3 * accuracy.GOAL_ACCEL_RMSE
    assert da["accel_rmse_max"] > 0.9 * da["accel_bound"]           # noise, at its bound: not an artefact
    for key, rows in results["scenarios"].items():
        if key.startswith("const-"):
            assert rows[results["settings"]["default"]]["accel_rmse"] <= accuracy.GOAL_ACCEL_RMSE, key
    assert math.isfinite(da["abs_accel_bias"]) and math.isfinite(da["abs_accel_rmse"])
