"""Issue 20, tables others can query: the fleet's Parquet tables typed (``recorded_at`` a timestamp with time
zone, counters as structs, the manifest's columns as a map, a ``day`` column), partitioned hive style by vehicle
and day, units in the schema, and every file and directory readable as the umask says; ``fleet replay`` writes
its per-log, per-wheel comparison the same way (``comparison.parquet/``). The schema is docs/fleet.md's.
"""
from __future__ import annotations

import datetime as dt
import json
import os
import stat
from pathlib import Path

import pytest

from .test_fleet import CLI, _warm_numba_cache

UTC = dt.timezone.utc


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _modes(root: Path) -> dict[str, int]:
    """Permission bits of ``root`` and everything under it, by relative path."""
    out = {".": stat.S_IMODE(root.stat().st_mode)}
    for p in root.rglob("*"):
        out[str(p.relative_to(root))] = stat.S_IMODE(p.stat().st_mode)
    return out


def _assert_umask_022(root: Path) -> None:
    modes = _modes(root)
    wrong = {p: oct(m) for p, m in modes.items() if m != (0o755 if (root / p).is_dir() else 0o644)}
    assert not wrong, wrong


def _summary():
    """Three logs as ``fleet analyze`` leaves them: one analysed (counters, effects, a manifest column), one
    failed before the gateway ran (no counters), one lost with its worker."""
    from gateway.fleet.inventory import LogEntry
    from gateway.fleet.runner import RunSummary
    ok = {"kind": "analyze", "path": "/a/V1/2026-11-02/080000.log", "vehicle": "V1", "recorded_at": "2026-11-02",
          "sha256": "ab" * 32, "gateway_version": "9.9", "status": "ok", "elapsed_s": 2.5, "worker": "tcp://w:1",
          "extra": {"driver": "kim", "tyres": "winter"},
          "counters": {"frames": 12000, "accepted": 11990, "rejected": {"duplicate": 7, "odd_counter": 3},
                       "lost": 2, "faults": {"FL.STALE_INPUT": 2, "RR.COUNTER_GAP": 1}, "sent": 900},
          "effects": [{"wheel": "FL", "sensor": "sincos", "effect": "sincos_offset", "param": "offset_sin",
                       "value": 0.02, "sigma": 0.0004, "unit": "V", "heldout_gain": 0.4, "heldout_z": 12.0,
                       "trend": True},
                      {"wheel": "FL", "sensor": "pair", "effect": "speed_ratio", "param": "sincos_over_tonewheel",
                       "value": 1.0, "sigma": float("nan"), "unit": "1", "heldout_gain": float("nan"),
                       "heldout_z": float("nan"), "trend": False}]}
    failed = {"kind": "analyze", "path": "/a/V2/2026-11-03/090000.log", "vehicle": "V2",
              "recorded_at": "2026-11-03T09:00:00+02:00", "sha256": "cd" * 32, "status": "failed",
              "error": "ValueError: not a log", "extra": {}}
    s = RunSummary(total=3, done=2, failed=1)
    s.results = {ok["path"]: ("k-ok", ok), failed["path"]: ("k-failed", failed)}
    s.lost = [(LogEntry("/a/V2/2026-11-04/100000.log", "V2", "2026-11-04T10:00:00"), "KilledWorker: ...")]
    return s


def test_analyze_tables_are_typed_partitioned_by_vehicle_and_day_and_readable_by_colleagues(tmp_path, umask_022):
    import pyarrow as pa
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    from gateway.fleet.report import write_analysis
    out = tmp_path / "out"
    out.mkdir()
    write_analysis(out, _summary(), plots=False)
    logs_dir = out / "logs.parquet"
    # plain pyarrow, hive partitioning as any reader infers it
    plain = ds.dataset(logs_dir, partitioning="hive").to_table()
    assert plain.schema.field("recorded_at").type == pa.timestamp("us", tz="UTC")
    assert sorted(zip(plain["vehicle"].to_pylist(), plain["day"].to_pylist())) == [
        ("V1", "2026-11-02"), ("V2", "2026-11-03"), ("V2", "2026-11-04")]
    assert sorted(str(p.relative_to(logs_dir)) for p in logs_dir.rglob("*.parquet")) == [
        "vehicle=V1/day=2026-11-02/part-0.parquet", "vehicle=V2/day=2026-11-03/part-0.parquet",
        "vehicle=V2/day=2026-11-04/part-0.parquet"]
    for name in ("logs.parquet", "effects.parquet"):
        _assert_umask_022(out / name)

    from gateway.fleet.report import read_table       # every column typed, day a date
    logs = {r["path"]: r for r in read_table(logs_dir).to_pylist()}
    ok = logs["/a/V1/2026-11-02/080000.log"]
    assert ok["day"] == dt.date(2026, 11, 2) and ok["recorded_at"] == dt.datetime(2026, 11, 2, tzinfo=UTC)
    assert ok["rejected"]["duplicate"] == 7 and ok["rejected"]["odd_counter"] == 3
    assert ok["rejected"]["wrong_dlc"] == 0 and ok["rejected_total"] == 10
    assert ok["faults"]["FL"]["STALE_INPUT"] == 2 and ok["faults"]["RR"]["COUNTER_GAP"] == 1
    assert ok["faults"]["FR"]["STALE_INPUT"] == 0 and ok["faults_total"] == 3
    assert dict(ok["extra"]) == {"driver": "kim", "tyres": "winter"}
    failed = logs["/a/V2/2026-11-03/090000.log"]
    assert failed["recorded_at"] == dt.datetime(2026, 11, 3, 7, 0, tzinfo=UTC)     # its own zone, in UTC
    assert failed["day"] == dt.date(2026, 11, 3) and failed["rejected"] is None and failed["faults"] is None
    lost = logs["/a/V2/2026-11-04/100000.log"]
    assert lost["status"] == "lost" and lost["recorded_at"] == dt.datetime(2026, 11, 4, 10, tzinfo=UTC)

    schema = pq.read_schema(logs_dir / "_common_metadata")
    assert schema.field("elapsed_s").metadata[b"unit"] == b"s"
    assert json.loads(schema.metadata[b"gateway.units"])["frames"] == "frames"
    assert pa.types.is_struct(schema.field("rejected").type) and pa.types.is_map(schema.field("extra").type)

    effects = read_table(out / "effects.parquet")
    rows = {r["param"]: r for r in effects.to_pylist()}
    assert rows["offset_sin"]["unit"] == "V" and rows["offset_sin"]["value"] == pytest.approx(0.02)
    assert rows["offset_sin"]["day"] == dt.date(2026, 11, 2)
    assert rows["sincos_over_tonewheel"]["sigma"] is None          # no fitted sigma: null, not NaN text
    assert effects.schema.field("heldout_gain").metadata[b"unit"] == b"1"


def test_a_counter_the_schema_does_not_know_is_kept(tmp_path):
    import pyarrow.dataset as ds

    from gateway.fleet.report import _schemas, log_row, write_parquet
    r = {"vehicle": "V", "recorded_at": "2026-11-02", "path": "/x.log", "status": "ok",
         "counters": {"frames": 1, "accepted": 1, "lost": 0, "rejected": {"from_the_future": 4}, "faults": {}}}
    write_parquet(tmp_path / "logs.parquet", [log_row("k", r)], _schemas()[0])
    row = ds.dataset(tmp_path / "logs.parquet", partitioning="hive").to_table().to_pylist()[0]
    assert row["rejected"]["from_the_future"] == 4 and row["rejected"]["duplicate"] == 0


def test_the_tables_can_be_queried_with_pandas(tmp_path):
    pd = pytest.importorskip("pandas")
    from gateway.fleet.report import write_analysis
    out = tmp_path / "out"
    out.mkdir()
    write_analysis(out, _summary(), plots=False)
    df = pd.read_parquet(out / "logs.parquet", filters=[("vehicle", "==", "V1")])
    assert list(df["path"]) == ["/a/V1/2026-11-02/080000.log"]
    assert str(df["recorded_at"].dt.tz) == "UTC" and df["rejected"].iloc[0]["duplicate"] == 7


def test_the_queries_of_docs_fleet_md_run(tmp_path):
    """docs/fleet.md's pyarrow and pandas examples, on tables of this test (``fleet/`` an analysis, ``rel-0.2/``
    a replay)."""
    import re

    import numpy as np

    from gateway.fleet.compare import compare, write_summary
    from gateway.fleet.report import write_analysis
    (tmp_path / "fleet").mkdir()
    write_analysis(tmp_path / "fleet", _summary(), plots=False)
    t = np.arange(0.0, 1.0, 0.01)
    base = {"FL/t": t, "FL/speed": np.ones_like(t), "FL/quality": np.zeros_like(t)}
    (tmp_path / "rel-0.2").mkdir()
    write_summary(tmp_path / "rel-0.2", [{"vehicle": "V1", "path": "/a.log", "recorded_at": "2026-11-02",
                                          "status": "ok", "key": "k", "calibrated": False,
                                          "wheels": compare(base, {**base, "FL/speed": base["FL/speed"] + 0.1})}],
                  "test", "test")
    doc = (Path(__file__).resolve().parents[1] / "docs" / "fleet.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", doc, re.S)
    assert len(blocks) == 2
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for code in blocks:
            exec(compile(code, "docs/fleet.md", "exec"), {})
    finally:
        os.chdir(cwd)


@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_results_honour_the_umask(tmp_path, mask):
    import numpy as np

    from gateway.fleet.store import ResultStore
    old = os.umask(mask)
    try:
        p = ResultStore(tmp_path).write("V1", "k", {"status": "ok"}, {"outputs/FL/t": np.arange(3.0)})
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~mask
    assert stat.S_IMODE(p.with_suffix(".npz").stat().st_mode) == 0o666 & ~mask
    assert stat.S_IMODE(p.parent.stat().st_mode) == 0o777 & ~mask


# ---- fleet replay: its comparison as a table ---------------------------------------------------------------

def test_replay_writes_its_per_log_per_wheel_comparison_as_a_table(tmp_path):
    """Two logs with the gateway's outputs recorded in them (as a daemon's --record writes), one of them with
    its front-left lock frames from the lock on removed: the table has a row per log and wheel, the changed
    lock decision in FL's row of that log."""
    import subprocess

    import can
    import pyarrow as pa

    from gateway.codec import load_dbc
    from gateway.config import build_config
    from gateway.replay import replay_log
    from gateway.sim import generate_frames, make_scenario, write_log
    from gateway.sim.ecu import sensors_for
    _warm_numba_cache(tmp_path)
    cfg = build_config(None, ())
    src = tmp_path / "src.log"
    write_log(src, generate_frames(make_scenario("lock", 1.5), sensors_for(cfg), seed=4,
                                   t0=dt.datetime(2026, 11, 5, 8, tzinfo=UTC).timestamp()))
    replay_log(src, tmp_path / "outputs.log", cfg)
    inputs, outputs = list(can.LogReader(str(src))), list(can.LogReader(str(tmp_path / "outputs.log")))
    day = tmp_path / "fleet" / "R1" / "2026-11-05"
    day.mkdir(parents=True)
    write_log(day / "recorded.log", sorted(inputs + outputs, key=lambda m: m.timestamp))
    lock_fl = load_dbc().get_message_by_name("WHEEL_LOCK_FL").frame_id
    t_lock = min(m.timestamp for m in outputs if m.arbitration_id == lock_fl and m.data[0] & 1)
    write_log(day / "tampered.log", sorted(inputs + [m for m in outputs if not (
        m.arbitration_id == lock_fl and m.timestamp >= t_lock)], key=lambda m: m.timestamp))
    out = tmp_path / "out"
    res = subprocess.run(CLI + ["fleet", "replay", str(day / "*.log"), "--out", str(out), "--workers", "1"],
                         capture_output=True, text=True, timeout=900, umask=0o022,
                         env={k: v for k, v in os.environ.items() if not k.startswith("DASK_")})
    assert res.returncode == 0, res.stderr[-3000:]
    table = out / "comparison.parquet"
    assert sorted(str(p.relative_to(table)) for p in table.rglob("*.parquet")) == [
        "vehicle=R1/day=2026-11-05/part-0.parquet"]
    _assert_umask_022(table)
    _assert_umask_022(out / "results")
    from gateway.fleet.report import read_table
    t = read_table(table)
    assert t.schema.field("speed_max_abs_diff").metadata[b"unit"] == b"rad/s"
    assert t.schema.field("recorded_at").type == pa.timestamp("us", tz="UTC")
    rows = t.to_pylist()
    assert sorted((Path(r["path"]).name, r["wheel"]) for r in rows) == sorted(
        (n, w) for n in ("recorded.log", "tampered.log") for w in ("FL", "FR", "RL", "RR"))
    changed = [(Path(r["path"]).name, r["wheel"]) for r in rows if r["differs"]]
    assert changed == [("tampered.log", "FL")]
    fl = next(r for r in rows if r["differs"])
    assert fl["n_lock_changes"] == 1 and fl["lock_changes"][0]["baseline"] is None
    assert fl["lock_changes"][0]["new"] == 1 and fl["lock_changes"][0]["t"] == pytest.approx(t_lock, abs=1e-6)
    assert all(r["status"] == "ok" and r["ticks_matched"] > 100 and r["speed_max_abs_diff"] == 0 for r in rows)
    # the same numbers as comparison.json
    js = {(Path(r["path"]).name, w): c for r in json.loads((out / "comparison.json").read_text())
          for w, c in r["wheels"].items()}
    assert all(js[(Path(r["path"]).name, r["wheel"])]["ticks_new"] == r["ticks_new"] for r in rows)
