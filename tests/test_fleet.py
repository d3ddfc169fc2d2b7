"""``can-gateway fleet``: real Dask processes (``dask scheduler``, ``dask worker``) on localhost, a simulated fleet.

The fleet (gateway.fleet.simfleet): 3 vehicles x 5 days of 1.5 s logs; V01's front-left Sin-Cos offset grows
by 10 mV a day, V02's front-right tone wheel loses a tooth from day 4, V03 has one corrupt file.
"""
from __future__ import annotations

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
CLI = [str(BIN / "can-gateway")]
DASK = str(BIN / "dask")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_worker(address: str, name: str, log: Path) -> subprocess.Popen:
    # no nanny: a SIGKILLed worker stays dead, so the other workers must take over its tasks
    return subprocess.Popen([DASK, "worker", address, "--name", name, "--nthreads", "1", "--no-nanny",
                             "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "4GiB"],
                            stdout=log.open("w"), stderr=subprocess.STDOUT)


def _wait_workers(address: str, n: int) -> None:
    from distributed import Client
    with Client(address, timeout="60s") as c:
        c.wait_for_workers(n, timeout=120)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _warm_numba_cache(tmp: Path) -> None:
    """One replay here compiles the gateway engine into numba's on-disk cache, so that the workers load it
    instead of each compiling it on its first log."""
    from gateway.config import build_config
    from gateway.replay import replay_log
    from gateway.sim import generate_frames, make_scenario, write_log
    from gateway.sim.ecu import sensors_for
    cfg = build_config(None, ())
    write_log(tmp / "warm.log", generate_frames(make_scenario("constant", 0.3), sensors_for(cfg)))
    replay_log(tmp / "warm.log", tmp / "warm_out.log", cfg)


def _warm_workers(address: str, tmp: Path) -> None:
    """Each worker replays the warm-up log once: when numba's cache is stale (the engine's source changed
    since it was written) the compile happens here, not inside a timed run."""
    from distributed import Client

    from gateway.config import build_config
    from gateway.replay import replay_log
    with Client(address, timeout="60s") as c:
        for w in c.scheduler_info()["workers"]:
            c.submit(replay_log, str(tmp / "warm.log"), str(tmp / f"warm_{w[-5:]}.log"), build_config(None, ()),
                     workers=[w], pure=False).result(timeout=900)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    logs = tmp_path_factory.mktemp("dask")
    _warm_numba_cache(logs)
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    sched = subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--dashboard-address", f"127.0.0.1:{_free_port()}"],
                             stdout=(logs / "scheduler.log").open("w"), stderr=subprocess.STDOUT)
    workers = [_start_worker(address, f"w{i}", logs / f"w{i}.log") for i in (1, 2)]
    try:
        _wait_workers(address, 2)
        _warm_workers(address, logs)
        yield address
    finally:
        for p in workers + [sched]:
            _stop(p)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    from gateway.fleet.simfleet import make_fleet
    root = tmp_path_factory.mktemp("fleet")
    return root, make_fleet(root, logs_per_day=1, duration=1.5)


def _run(args, timeout=900, **kw):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout, **kw)


def _results(out: Path) -> dict:
    return {r["path"]: r for r in (json.loads(p.read_text()) for p in sorted(out.glob("results/*/*.json")))}


@pytest.fixture(scope="module")
def analyzed(cluster, fleet, tmp_path_factory):
    root, truth = fleet
    out = tmp_path_factory.mktemp("out1")
    res = _run(["fleet", "analyze", str(root / "*" / "*" / "*.log"), "--out", str(out), "--scheduler", cluster])
    assert res.returncode == 3, res.stderr[-3000:]          # done, one log failed (the corrupt file)
    return out, res


def _flags(out: Path) -> set:
    return {(f["vehicle"], f["wheel"], f["sensor"], f"{f['effect']}.{f['param']}")
            for f in json.loads((out / "flags.json").read_text())}


def test_analyze_on_a_running_cluster_finds_the_drift_the_tooth_and_the_corrupt_file(fleet, analyzed):
    import pyarrow.dataset as ds
    root, truth = fleet
    out, res = analyzed
    logs = ds.dataset(out / "logs.parquet", partitioning="hive").to_table().to_pylist()
    paths = [r["path"] for r in logs]
    assert sorted(paths) == sorted(truth.logs + truth.corrupt)       # every log, exactly once
    assert {r["vehicle"] for r in logs} == {"V01", "V02", "V03"}
    assert sorted(p.name for p in (out / "logs.parquet").iterdir() if not p.name.startswith("_")) == \
        ["vehicle=V01", "vehicle=V02", "vehicle=V03"]       # beside _common_metadata (the schema)
    bad = [r for r in logs if r["status"] != "ok"]
    assert [r["path"] for r in bad] == truth.corrupt and bad[0]["error"]
    assert all(r["frames"] > 1000 and r["lost"] == 0 for r in logs if r["status"] == "ok")

    assert _flags(out) == {("V01", "FL", "sincos", "sincos_offset.offset_sin"),
                           ("V02", "FR", "encoder", "edges_per_revolution.teeth_seen")}     # nothing else
    flags = {f["sensor"]: f for f in json.loads((out / "flags.json").read_text())}
    drift = flags["sincos"]
    assert drift["kind"] == "drift" and drift["slope_per_day"] == pytest.approx(0.01, rel=0.1)
    tooth = flags["encoder"]
    assert tooth["kind"] == "step" and tooth["day"] == truth.days[truth.tooth[2]]
    assert tooth["before"] == pytest.approx(48, abs=0.1) and tooth["after"] == pytest.approx(47, abs=0.15)

    md = (out / "fleet.md").read_text()
    assert truth.corrupt[0] in md and "sudden change" in md and "drift" in md
    for img in re.findall(r"\]\((plots/[^)]+)\)", md):
        assert (out / img).stat().st_size > 1000
    effects = ds.dataset(out / "effects.parquet", partitioning="hive").to_table().to_pylist()
    v01 = sorted((r["recorded_at"], r["value"]) for r in effects
                 if r["vehicle"] == "V01" and r["wheel"] == "FL" and r["param"] == "offset_sin")
    assert [round(v, 2) for _, v in v01] == [round(x, 2) for x in truth.drift[2]]
    assert "FLAGGED V01 FL sincos" in res.stdout and "FLAGGED V02 FR encoder" in res.stdout


def _same_results(a: Path, b: Path) -> None:
    rb = _results(b)
    ra = {p: r for p, r in _results(a).items() if p in rb}
    assert sorted(ra) == sorted(rb)
    for p in ra:
        assert (ra[p]["status"], ra[p]["sha256"], ra[p].get("effects")) == \
               (rb[p]["status"], rb[p]["sha256"], rb[p].get("effects")), p


def test_a_worker_killed_mid_run_loses_nothing(cluster, fleet, analyzed, tmp_path):
    from distributed import Client
    root, truth = fleet
    victim = _start_worker(cluster, "victim", tmp_path / "victim.log")
    try:
        _wait_workers(cluster, 3)
        with Client(cluster, timeout="30s") as c:
            addr = next(a for a, w in c.scheduler_info()["workers"].items() if w["name"] == "victim")
            run = subprocess.Popen(CLI + ["fleet", "analyze", str(root / "V0[23]" / "*" / "*.log"), "--out",
                                          str(tmp_path / "out"), "--scheduler", cluster],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            busy, deadline = [], time.monotonic() + 600
            while time.monotonic() < deadline and run.poll() is None:
                busy = c.processing(workers=[addr]).get(addr, [])
                if busy and len(list((tmp_path / "out").glob("results/*/*.json"))) >= 1:
                    break
                time.sleep(0.05)
            assert busy, "the victim never had a task"
            os.kill(victim.pid, signal.SIGKILL)
            out, err = run.communicate(timeout=900)
    finally:
        _stop(victim)
    assert run.returncode == 3, err[-3000:]                 # done, V03's corrupt file failed
    assert re.search(r", 0 lost, 0 remaining", err), err[-2000:]       # the scheduler reran the victim's tasks
    assert len(_results(tmp_path / "out")) == len([p for p in truth.logs + truth.corrupt if "/V01/" not in p])
    _same_results(analyzed[0], tmp_path / "out")
    assert _flags(tmp_path / "out") == {f for f in _flags(analyzed[0]) if f[0] != "V01"}


def test_interrupt_then_rerun_redoes_only_what_was_not_finished(cluster, fleet, analyzed, tmp_path):
    root, truth = fleet
    pattern, out = str(root / "V03" / "*" / "*.log"), tmp_path / "out"
    n = len([p for p in truth.logs + truth.corrupt if "/V03/" in p])
    run = subprocess.Popen(CLI + ["fleet", "analyze", pattern, "--out", str(out), "--scheduler", cluster],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    # interrupt on the first result: the workers finish logs in bursts, so waiting for more races the end
    while time.monotonic() < deadline and not list(out.glob("results/*/*.json")) and run.poll() is None:
        time.sleep(0.01)
    run.send_signal(signal.SIGINT)
    _, err = run.communicate(timeout=900)
    first = {p: p.stat().st_mtime_ns for p in out.glob("results/*/*.json")}
    assert run.returncode == 130, err[-2000:]
    assert 1 <= len(first) < n, "the run was not interrupted mid-way"
    assert "interrupted" in err and "run interrupted" in (out / "fleet.md").read_text()
    assert not list(out.glob("results/*/.tmp-*"))           # nothing half-written

    again = _run(["fleet", "analyze", pattern, "--out", str(out), "--scheduler", cluster])
    assert again.returncode == 3, again.stderr[-2000:]      # done, V03's corrupt file failed
    assert f"{n - len(first)} done now, {len(first)} earlier" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in first} == first          # the finished ones were not redone
    ref = {p: r for p, r in _results(analyzed[0]).items() if "/V03/" in p}
    got = _results(out)
    assert sorted(got) == sorted(ref)
    assert all(got[p]["effects"] == ref[p]["effects"] for p in ref if ref[p]["status"] == "ok")

    third = _run(["fleet", "analyze", pattern, "--out", str(out), "--scheduler", cluster])
    assert third.returncode == 3 and f"0 done now, {n} earlier" in third.stdout


FORMATS = [".log", ".blf", ".asc", ".mf4"]   # .mf4 through python-can's mf4 extra, a dependency


def test_every_log_format_end_to_end_on_the_embedded_local_cluster(tmp_path):
    from gateway.fleet.simfleet import make_fleet
    rows = []
    for suffix in FORMATS:
        t = make_fleet(tmp_path / suffix[1:], vehicles=("F1",), days=1, drift=("F1", "FL", 0.03, 0.0), tooth=None,
                       corrupt=None, suffix=suffix, seed=7)
        rows += [{"path": p, "vehicle": f"car{suffix}", "recorded_at": t.days[0] + "T08:00:00", "driver": "x"}
                 for p in t.logs]
    manifest = tmp_path / "manifest.csv"
    with manifest.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    res = _run(["fleet", "analyze", "--manifest", str(manifest), "--out", str(tmp_path / "out"), "--workers", "1",
                "--no-plots"])
    assert res.returncode == 0, res.stderr[-3000:]
    assert re.search(r"dashboard: http://", res.stderr)                    # the embedded cluster's dashboard
    got = _results(tmp_path / "out")
    assert sorted(got) == sorted(r["path"] for r in rows)
    for p, r in got.items():
        assert r["status"] == "ok", (p, r.get("error"))
        off = [e["value"] for e in r["effects"] if e["wheel"] == "FL" and e["param"] == "offset_sin"]
        assert off == [pytest.approx(0.03, abs=0.002)], p
        assert r["extra"] == {"driver": "x"}


# ---- replay ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def lock_fleet(tmp_path_factory):
    from gateway.fleet.simfleet import make_fleet
    root = tmp_path_factory.mktemp("lockfleet")
    return root, make_fleet(root, vehicles=("R1", "R2"), days=2, logs_per_day=1, drift=None, tooth=None,
                            corrupt=None, scenario="lock", duration=1.5, seed=3)


def _comparison(out: Path) -> list[dict]:
    return json.loads((out / "comparison.json").read_text())


def test_replay_against_itself_then_with_a_changed_lock_threshold(cluster, lock_fleet, tmp_path):
    root, truth = lock_fleet
    pattern = str(root / "*" / "*" / "*.log")
    a = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "a"), "--scheduler", cluster])
    assert a.returncode == 0, a.stderr[-3000:]
    assert all(r["wheels"] is None and "no gateway outputs" in r["note"] for r in _comparison(tmp_path / "a"))

    b = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "b"), "--against", str(tmp_path / "a"),
              "--scheduler", cluster])
    assert b.returncode == 0, b.stderr[-3000:]
    assert "4 logs, 4 compared, 0 differ, 0 lock decisions changed" in b.stdout
    from gateway.fleet.store import ResultStore
    store = ResultStore(tmp_path / "a")
    for row in _comparison(tmp_path / "b"):
        arr = store.arrays(row["vehicle"], next(r["key"] for _, r in store.all() if r["path"] == row["path"]))
        assert arr["outputs/FL/locked"].max() == 1        # the baseline has a lock to compare: not vacuous

    wheels = ["--wheel", "FL:lock-speed=3.0,release-speed=4.0", "--wheel", "FR", "--wheel", "RL", "--wheel", "RR"]
    c = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "c"), "--against", str(tmp_path / "a"),
              "--scheduler", cluster] + wheels)
    assert c.returncode == 0, c.stderr[-3000:]
    rows = _comparison(tmp_path / "c")
    assert len(rows) == 4
    for row in rows:
        w = row["wheels"]
        assert [k for k, v in w.items() if v["lock_changes"]] == ["FL"]
        ch = w["FL"]["lock_changes"]
        base = [x for x in ch if x["baseline"] is not None]
        new = [x for x in ch if x["new"] is not None]
        assert len(base) == len(new) == 1 and base[0]["baseline"] == new[0]["new"] == 1.0
        # 3 m/s instead of 0.3 m/s on a wheel decelerating at 400 rad/s^2 (R 0.30 m): 22.5 ms earlier
        assert base[0]["t"] - new[0]["t"] == pytest.approx(0.0225, abs=0.01)
        assert all(v["speed_max_abs_diff"] == 0 and not v["fault_changes"] for v in w.values())
    md = (tmp_path / "c" / "summary.md").read_text()
    assert md.count("| FL |") == 8 and "| FR |" not in md.split("## Fault")[0]

    again = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "c"), "--against", str(tmp_path / "a"),
                  "--scheduler", cluster] + wheels)
    assert again.returncode == 0 and "0 replayed now, 4 earlier" in again.stdout


def test_replay_against_the_outputs_recorded_in_the_log(cluster, lock_fleet, tmp_path):
    import can

    from gateway.config import build_config
    from gateway.replay import replay_log
    from gateway.sim import write_log
    root, truth = lock_fleet
    src = truth.logs[0]
    replay_log(src, tmp_path / "outputs.log", build_config(None, ()))
    inputs = list(can.LogReader(src))
    outputs = list(can.LogReader(str(tmp_path / "outputs.log")))
    day = tmp_path / "fleet" / "R9" / "2026-11-10"
    day.mkdir(parents=True)
    write_log(day / "recorded.log", sorted(inputs + outputs, key=lambda m: m.timestamp))   # as --record writes
    # the same log, its recorded FL lock frames from 1.0 s on lost: the comparison must see that
    from gateway.codec import load_dbc
    lock_fl = load_dbc().get_message_by_name("WHEEL_LOCK_FL").frame_id
    t_lock = min(m.timestamp for m in outputs if m.arbitration_id == lock_fl and m.data[0] & 1)
    write_log(day / "tampered.log", sorted(inputs + [m for m in outputs if not (
        m.arbitration_id == lock_fl and m.timestamp >= t_lock)], key=lambda m: m.timestamp))
    res = _run(["fleet", "replay", str(day / "*.log"), "--out", str(tmp_path / "out"), "--scheduler", cluster])
    assert res.returncode == 0, res.stderr[-3000:]
    rows = {Path(r["path"]).name: r for r in _comparison(tmp_path / "out")}
    from gateway.fleet.compare import differs
    assert not differs(rows["recorded.log"]["wheels"])
    changed = rows["tampered.log"]["wheels"]
    assert [k for k, v in changed.items() if v["lock_changes"]] == ["FL"]
    assert changed["FL"]["lock_changes"][0] == {"t": pytest.approx(t_lock, abs=1e-6), "baseline": None, "new": 1.0}


# ---- user errors and the trend rule, without a cluster ---------------------------------------------------

def test_user_errors_are_one_line_and_exit_2(tmp_path):
    from click.testing import CliRunner

    from gateway.cli import main
    (tmp_path / "flat.log").write_text("")
    cases = [(["fleet", "analyze", str(tmp_path / "missing.log"), "--out", str(tmp_path / "o")], "no such file"),
             (["fleet", "analyze", str(tmp_path / "flat.log"), "--out", str(tmp_path / "o")], "YYYY-MM-DD"),
             (["fleet", "analyze", str(tmp_path / "*.blf"), "--out", str(tmp_path / "o")], "matches no log"),
             (["fleet", "replay", str(tmp_path / "flat.log"), "--out", str(tmp_path / "o"), "--scheduler",
               "tcp://127.0.0.1:1", "--workers", "2"], "not both")]
    for args, text in cases:
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 2 and text in r.output and "Traceback" not in r.output, (args, r.output)


def _series(values, sigma=0.001):
    days = [f"2026-11-{d:02d}" for d in range(2, 2 + len(values))]
    return {("V", "FL", "sincos", "e", "p"): {"points": [(d, v, sigma) for d, v in zip(days, values)]}}


def test_trend_rule_drift_step_and_noise():
    import numpy as np

    from gateway.fleet.trends import detect
    rng = np.random.default_rng(1)
    assert detect(_series(list(0.02 + 0.001 * rng.standard_normal(6)))) == []
    step = detect(_series([0.02, 0.02, 0.02, 0.05, 0.05, 0.05]))
    assert [(f["kind"], f["day"]) for f in step] == [("step", "2026-11-05")]
    drift = detect(_series([0.02, 0.03, 0.04, 0.05, 0.06]))
    assert [f["kind"] for f in drift] == ["drift"] and drift[0]["slope_per_day"] == pytest.approx(0.01)
    # an effect selected in one log only (the others found nothing larger) is no change
    assert detect(_series([None, None, 0.003, None, None])) == []


def test_a_log_behind_an_fsspec_url_is_read_by_the_task(fleet):
    """Logs on an object store: the task hashes and copies them through fsspec (here its in-memory
    filesystem, in this process) and analyses the copy; the glob is expanded by fsspec too."""
    import fsspec

    from gateway.fleet.inventory import expand, from_layout
    from gateway.fleet.tasks import analyze_task, content_hash
    root, truth = fleet
    src = next(p for p in truth.logs if "/V01/" in p)
    url = "memory://fleet-test/V01/2026-11-02/080000.log"
    with fsspec.open(url, "wb") as fh:
        fh.write(Path(src).read_bytes())
    found = expand(["memory://fleet-test/*/*/*.log"])          # fsspec's own spelling of the URL
    assert len(found) == 1 and found[0].endswith("fleet-test/V01/2026-11-02/080000.log")
    assert [(e.vehicle, e.day) for e in from_layout(found)] == [("V01", "2026-11-02")]
    url = found[0]
    r = analyze_task(url, set(), "test")
    assert r["status"] == "ok", r.get("error")
    assert r["sha256"] == content_hash(src) and r["size"] == Path(src).stat().st_size
    assert [round(e["value"], 2) for e in r["effects"] if e["param"] == "offset_sin"] == [0.02]
    assert analyze_task(url, {r["sha256"]}, "test")["status"] == "already_done"
