"""Issue 20: the fleet archive as it really is - nothing lost, nothing silently partial, inputs as archives are.

One small simulated archive (``gateway.fleet.simfleet``, 1 s logs): vehicle A on 3 days (its second day's log
gzip-compressed, ``.log.gz``), vehicle B on 2 days, and what real archives also hold: a log outside the layout
(``A/misc/x.log``), an empty file, a corrupt log whose error text carries a raw ``|``. It is analysed once on the
embedded local cluster (2 workers); the other checks rerun into copies of that output (nothing to analyse again:
no cluster starts) or are refused before any work.
"""
from __future__ import annotations

import csv
import datetime as dt
import gzip
import json
import os
import re
import shutil
from pathlib import Path

import pytest

from .test_fleet import _run, _warm_numba_cache

EXIT_FAILED = 3        # gateway/cli/fleet.py: done, some logs failed


def _table(root: Path) -> list[dict]:
    try:
        from gateway.fleet.report import read_table
    except ImportError:            # the tables before they were typed
        import pyarrow.dataset as ds
        return ds.dataset(root, partitioning="hive").to_table().to_pylist()
    return read_table(root).to_pylist()


def _when(v) -> str | None:
    """recorded_at as ISO text to the minute, whether the table holds a string or a timestamp."""
    if v is None:
        return None
    if isinstance(v, dt.datetime):
        return v.replace(tzinfo=None).isoformat(timespec="minutes")
    return str(v)


def _stored(out: Path) -> dict:
    return {r["path"]: (p, r) for p in sorted(out.glob("results/*/*.json")) for r in [json.loads(p.read_text())]}


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    from gateway.fleet.simfleet import make_fleet
    root = tmp_path_factory.mktemp("archive")
    _warm_numba_cache(root)
    fleet = root / "fleet"
    a = make_fleet(fleet, vehicles=("A",), days=3, logs_per_day=1, duration=1.0, drift=None, tooth=None,
                   corrupt=None, seed=5)
    b = make_fleet(fleet, vehicles=("B",), days=2, logs_per_day=1, duration=1.0, drift=None, tooth=None,
                   corrupt=None, seed=6)
    logs = a.logs + b.logs
    plain = Path(a.logs[1])
    gz = plain.with_name(plain.name + ".gz")
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    plain.unlink()
    logs[1] = str(gz)
    misfiled = fleet / "A" / "misc" / "x.log"
    misfiled.parent.mkdir()
    shutil.copy(a.logs[0], misfiled)
    empty = fleet / "B" / b.days[0] / "empty.log"
    empty.write_bytes(b"")
    piped = fleet / "B" / b.days[1] / "bad.log"
    piped.write_text("(1.000000) can0 123#00|bad|line\n")
    out = root / "out"
    res = _run(["fleet", "analyze", str(fleet / "*" / "*" / "*.log*"), "--out", str(out), "--workers", "2",
                "--no-plots"])
    return {"root": root, "fleet": fleet, "out": out, "res": res, "ok": logs, "gz": str(gz),
            "misfiled": str(misfiled), "empty": str(empty), "piped": str(piped), "days_a": a.days, "days_b": b.days}


def _copy(archive, tmp_path) -> Path:
    dst = tmp_path / "out"
    shutil.copytree(archive["out"], dst)
    return dst


def _last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


def _tables_of(md: str) -> list[list[str]]:
    tables, cur = [], []
    for line in md.splitlines() + [""]:
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            tables.append(cur)
            cur = []
    return tables


def _cells(line: str) -> int:
    """The cell separators of a Markdown table row: pipes not escaped by a backslash."""
    return len(re.findall(r"(?<!\\)\|", line))


# ---- the run over the archive -------------------------------------------------------------------------------

def test_failures_give_a_documented_exit_code_with_the_counts_last(archive):
    res = archive["res"]
    assert res.returncode == EXIT_FAILED, res.stderr[-3000:]
    assert "Traceback" not in res.stderr + res.stdout
    assert re.match(r"8 logs, 3 failed, 0 lost, ", _last_line(res.stdout)), res.stdout


def test_no_runtime_warning_reaches_stderr(archive):
    assert "RuntimeWarning" not in archive["res"].stderr, archive["res"].stderr[-3000:]


def test_gz_logs_are_analysed_like_any_other(archive):
    rows = {r["path"]: r for r in _table(archive["out"] / "logs.parquet")}
    gz = rows[archive["gz"]]
    assert gz["status"] == "ok" and gz["frames"] > 1000, gz
    assert all(rows[p]["status"] == "ok" for p in archive["ok"])


def test_a_misfiled_log_is_a_failed_row_and_the_run_goes_on(archive):
    rows = {r["path"]: r for r in _table(archive["out"] / "logs.parquet")}
    bad = rows[archive["misfiled"]]
    assert bad["status"] == "failed" and "not in the layout" in bad["error"] and "'misc'" in bad["error"]
    assert sum(r["status"] == "ok" for r in rows.values()) == 5           # the others ran
    assert archive["misfiled"] in (archive["out"] / "fleet.md").read_text()


def test_an_empty_file_is_told_it_is_empty(archive):
    rows = {r["path"]: r for r in _table(archive["out"] / "logs.parquet")}
    err = rows[archive["empty"]]["error"]
    assert err.startswith("empty file (0 bytes)") and "SINCOS" not in err and "--map" not in err


def test_error_texts_do_not_break_fleet_md_tables(archive):
    md = (archive["out"] / "fleet.md").read_text()
    row = next(line for line in md.splitlines() if archive["piped"] in line)
    assert "\\|bad\\|line" in row                                      # the error's own pipes, escaped
    for table in _tables_of(md):
        assert len({_cells(line) for line in table}) == 1, table       # every row as many cells as the header
    assert "<W>" not in md                                             # no raw HTML-looking text either


def test_too_few_days_are_said_per_vehicle_and_sensor(archive):
    md = (archive["out"] / "fleet.md").read_text()
    section = md.split("## Too few days to judge a trend")[1].split("\n## ")[0].split("\nMethod:")[0]
    rows = [line for line in section.splitlines() if line.startswith("| B ")]
    assert rows and "all 8 (FL, FR, RL, RR: sincos and encoder) | 2 | 2 | 2 |" in rows[0], section
    assert not [line for line in section.splitlines() if line.startswith("| A ")]     # A has 3 days: judged
    assert "None among the 8 sensors with analysed logs on at least 3 days; 8 have fewer" in md or \
        "| A |" in md.split("## Sensors whose")[1].split("##")[0]
    assert "too few days to judge 8 sensors of 1 vehicles" in archive["res"].stdout


# ---- reruns into the same output ----------------------------------------------------------------------------

def test_a_subset_into_the_same_out_keeps_every_result_in_the_tables(archive, tmp_path):
    out = _copy(archive, tmp_path)
    # a result of another gateway version in OUT: not in the tables, but said so
    p, r = next(iter(_stored(out).values()))
    (p.parent / "0000000000000000-0.0.9.json").write_text(json.dumps({**r, "gateway_version": "0.0.9",
                                                                      "key": "0000000000000000-0.0.9"}))
    stored = {path for path, (_, r) in _stored(out).items() if r["gateway_version"] != "0.0.9"}
    n = len(stored)                          # every log but the misfiled one (never analysed: no result)
    assert {archive["empty"], archive["piped"], *archive["ok"][:1]} <= stored and n >= 6
    day = archive["days_a"][0]
    res = _run(["fleet", "analyze", str(archive["fleet"] / "A" / day / "*.log"), "--out", str(out), "--workers", "1",
                "--no-plots"])
    assert "already done" in res.stderr                             # nothing analysed again
    logs = _table(out / "logs.parquet")
    assert sorted(r["path"] for r in logs) == sorted(stored)
    effects = _table(out / "effects.parquet")
    assert {r["vehicle"] for r in effects} == {"A", "B"}
    md = (out / "fleet.md").read_text()
    assert md.startswith(f"# Fleet analysis\n\n{n} logs of 2 vehicles: {n - 2} analysed, 2 failed, 0 lost")
    assert f"{n - 1} of these logs were not given to this run" in md
    assert "1 results of gateway 0.0.9 or other analysis settings" in md
    assert "## Too few days to judge a trend" in md and "| B |" in md
    assert re.match(fr"{n} logs, 2 failed, 0 lost, ", _last_line(res.stdout))
    assert res.returncode == EXIT_FAILED, res.stderr[-3000:]        # OUT still holds the failed logs


def test_a_manifest_given_to_an_existing_output_updates_the_metadata_without_reanalysing(archive, tmp_path):
    out = _copy(archive, tmp_path)
    before = _stored(out)
    a_logs = [p for p in archive["ok"] if "/A/" in p and not p.endswith(".gz")]
    days = [Path(p).parent.name for p in a_logs]
    rows = [{"path": p, "vehicle": "car-7", "recorded_at": f"{days[i]}T09:30:00", "driver": "kim"}
            for i, p in enumerate(a_logs)]
    rows += [{"path": p, "vehicle": "B", "recorded_at": before[p][1]["recorded_at"], "driver": ""}
             for p in archive["ok"] if "/B/" in p]
    # a log the manifest lists that no worker can open (gone from the object store): a failed row, timed
    rows.append({"path": "memory://gone/B/2026-11-09/lost.log", "vehicle": "B", "recorded_at": "2026-11-09T07:15:00",
                 "driver": "kim"})
    manifest = tmp_path / "manifest.csv"
    with manifest.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    res = _run(["fleet", "analyze", "--manifest", str(manifest), "--out", str(out), "--workers", "1", "--no-plots"])
    assert "[fleet] 1 logs to do" in res.stderr, res.stderr[-3000:]   # the unreadable one only: nothing re-analysed
    after = _stored(out)
    for p in a_logs:
        path, r = after[p]
        assert path.parent.name == "car-7" and not (out / "results" / "A" / path.name).exists()
        assert r["report"] == before[p][1]["report"] and r["elapsed_s"] == before[p][1]["elapsed_s"]
        assert (r["vehicle"], r["recorded_at"], r["extra"]) == ("car-7", rows[a_logs.index(p)]["recorded_at"],
                                                                  {"driver": "kim"})
    logs = {r["path"]: r for r in _table(out / "logs.parquet")}
    for i, p in enumerate(a_logs):
        assert logs[p]["vehicle"] == "car-7" and _when(logs[p]["recorded_at"]) == f"{days[i]}T09:30"
    gone = logs["memory://gone/B/2026-11-09/lost.log"]
    assert gone["status"] == "failed" and gone["vehicle"] == "B"
    assert _when(gone["recorded_at"]) == "2026-11-09T07:15"              # from the manifest, never null/NaN
    effects = _table(out / "effects.parquet")
    assert {r["vehicle"] for r in effects if r["path"] in a_logs} == {"car-7"}
    assert res.returncode == EXIT_FAILED, res.stderr[-3000:]

    # and it stays: a later run over B alone, without the manifest, shows A's logs as the manifest said
    again = _run(["fleet", "analyze", str(archive["fleet"] / "B" / "*" / "*.log"), "--out", str(out), "--no-plots"])
    logs = {r["path"]: r for r in _table(out / "logs.parquet")}
    assert {logs[p]["vehicle"] for p in a_logs} == {"car-7"}
    assert again.returncode == EXIT_FAILED, again.stderr[-3000:]


# ---- refused before any work --------------------------------------------------------------------------------

def _one_error_line(res) -> str:
    text = (res.stdout + res.stderr).strip()
    assert res.returncode == 2 and "Traceback" not in text, text
    assert len(text.splitlines()) == 1 and text.startswith("Error: "), text
    return text


def test_an_unwritable_out_is_one_error_line_before_any_work(archive, tmp_path):
    pattern = str(archive["fleet"] / "*" / "*" / "*.log*")
    (tmp_path / "a-file").write_text("")
    res = _run(["fleet", "analyze", pattern, "--out", str(tmp_path / "a-file" / "out"), "--workers", "1"])
    assert "cannot create it" in _one_error_line(res)

    out = _copy(archive, tmp_path)
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    (out / "fleet.md").unlink()
    (out / "fleet.md").mkdir()                           # what the run would write cannot be written
    res = _run(["fleet", "analyze", pattern, "--out", str(out), "--workers", "1"])
    assert "fleet.md is a directory" in _one_error_line(res)
    kept = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert kept == {p: t for p, t in before.items() if p.name != "fleet.md"}     # results kept, nothing rewritten

    if os.geteuid() != 0:                                # root writes anywhere: the mode alone cannot stop it
        (out / "fleet.md").rmdir()
        os.chmod(out / "results", 0o555)
        try:
            res = _run(["fleet", "analyze", pattern, "--out", str(out), "--workers", "1"])
            assert "cannot write in" in _one_error_line(res)
        finally:
            os.chmod(out / "results", 0o755)


def test_replay_against_something_that_is_not_a_replay_baseline_is_refused(archive, tmp_path):
    day = archive["days_a"][0]
    pattern = str(archive["fleet"] / "A" / day / "*.log")
    res = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "r"), "--against", str(archive["out"])])
    assert "a 'fleet analyze' output (7 analyze results, no replay result)" in _one_error_line(res)
    assert not (tmp_path / "r").exists()
    res = _run(["fleet", "replay", pattern, "--out", str(tmp_path / "r"), "--against", archive["ok"][0]])
    assert "a file, not a 'fleet replay' output" in _one_error_line(res)


def test_replay_reads_gz_and_counts_its_failures(archive, tmp_path):
    b_day = archive["days_b"][0]
    out = tmp_path / "rp"
    res = _run(["fleet", "replay", archive["gz"], str(archive["fleet"] / "B" / b_day / "*.log"), "--out", str(out),
                "--workers", "1"])
    assert res.returncode == EXIT_FAILED, res.stderr[-3000:]
    assert _last_line(res.stdout).startswith("3 logs, 0 compared, 0 differ, 0 lock decisions changed, 1 failed, 0 lost")
    rows = {r["path"]: r for r in json.loads((out / "comparison.json").read_text())}
    assert rows[archive["gz"]]["status"] == "ok" and "no gateway outputs" in rows[archive["gz"]]["note"]
    assert rows[archive["empty"]]["status"] == "failed" and rows[archive["empty"]]["error"].startswith("empty file")


# ---- without a cluster --------------------------------------------------------------------------------------

def test_the_inventory_takes_every_format_also_gzipped(tmp_path):
    from gateway.fleet.inventory import expand, from_layout
    day = tmp_path / "V1" / "2026-11-02"
    day.mkdir(parents=True)
    names = ["a.log.gz", "b.blf.gz", "c.asc.gz", "d.mf4.gz", "e.csv.gz", "f.trc.gz", "g.log", "notes.txt.gz"]
    for n in names:
        (day / n).write_bytes(b"x")
    found = [Path(p).name for p in expand([str(tmp_path / "*" / "*" / "*")])]
    assert sorted(found) == sorted(n for n in names if n != "notes.txt.gz")
    entries = from_layout(expand([str(tmp_path)]))
    assert {(e.vehicle, e.day) for e in entries} == {("V1", "2026-11-02")} and not any(e.problem for e in entries)


def test_a_url_log_gz_is_copied_with_both_suffixes(tmp_path):
    """python-can chooses the reader by suffix: a worker's local copy of ``s3://.../x.log.gz`` must end in
    ``.log.gz``, not ``.gz`` alone."""
    import fsspec

    from gateway.fleet.tasks import local_copy
    url = "memory://fleet-archive-test/V1/2026-11-02/x.log.gz"
    with fsspec.open(url, "wb") as fh:
        fh.write(gzip.compress(b"(1.000000) can0 080#0000000000000000\n"))
    with local_copy(url, str(tmp_path)) as local:
        assert local.endswith(".log.gz") and gzip.decompress(Path(local).read_bytes()).startswith(b"(1.0")
