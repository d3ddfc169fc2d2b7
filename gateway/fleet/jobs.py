"""``fleet analyze`` and ``fleet replay`` as functions (the CLI and the benchmark call these)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import uuid
from collections import Counter
from pathlib import Path

from .inventory import FleetError, LogEntry
from .runner import run
from .store import ResultStore, result_key, safe
from .tasks import analyze_task, gateway_version, replay_task


def _task_key(kind: str, e: LogEntry, run_token: str) -> str:
    """Readable on the dashboard, unique per run: two runs on one scheduler (other settings, other users)
    never share a task."""
    return f"{kind}-{safe(e.vehicle)}-{Path(e.path).name}-{hashlib.sha1(e.path.encode()).hexdigest()[:8]}-{run_token}"


def check_output(out: Path, kind: str) -> None:
    """Before any work: ``--out`` can be created and written where this run writes (itself, ``results/`` and
    each vehicle's directory in it, the report files it replaces). A ``FleetError`` names the place; nothing
    in ``--out`` is changed (it is created when missing, as the run would)."""
    kept = "nothing was run and nothing in it changed (results of earlier runs are kept)"

    def fail(where, exc):
        return FleetError(f"--out {out}: cannot write {where} ({exc.strerror or type(exc).__name__}); {kept}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FleetError(f"--out {out}: cannot create it ({exc.strerror or type(exc).__name__}: "
                         f"{exc.filename or out}); nothing was run") from None
    results = out / "results"
    dirs = [out] + ([results] + sorted(p for p in results.iterdir() if p.is_dir()) if results.is_dir() else [])
    if (out / "plots").is_dir():
        dirs.append(out / "plots")
    for d in dirs:
        try:
            fd, probe = tempfile.mkstemp(dir=d, prefix=".probe-", suffix=".part")
            os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            raise fail(f"in {d}", exc) from None
    files = ("fleet.md", "flags.json") if kind == "analyze" else ("summary.md", "comparison.json")
    for f in [out / n for n in files] + (sorted((out / "plots").glob("*.png")) if kind == "analyze" else []):
        if f.is_dir():
            raise FleetError(f"--out {out}: {f} is a directory where the run writes a file; {kept}")
        if f.exists():
            try:
                open(f, "ab").close()          # opened for appending, nothing written: its content stays
            except OSError as exc:
                raise fail(str(f), exc) from None


def _write_failed(out: Path, store: ResultStore, what: str, exc: OSError) -> FleetError:
    """A write that failed after the work (the disk filled, a permission changed during the run)."""
    n = sum(1 for _ in store.all())
    return FleetError(f"--out {out}: cannot write {what} ({exc.strerror or exc}: {exc.filename or ''}); the {n} "
                      f"results in {store.dir} are kept: rerun the same command once it is writable (it redoes "
                      f"nothing finished)")


def split_entries(entries, echo=None):
    """(entries to run, entries that cannot be: a log outside the layout, with its ``problem``)."""
    good = [e for e in entries if not e.problem]
    bad = [e for e in entries if e.problem]
    for e in bad:
        if echo:
            echo(f"[fleet] {e.path}: {e.problem} (a failed row; the other logs run)")
    return good, bad


def _problem_result(kind: str, e: LogEntry, version: str) -> tuple[str, dict]:
    return (f"unfiled-{safe(e.path)[-40:]}",
            {"kind": kind, "path": e.path, "vehicle": e.vehicle, "recorded_at": e.recorded_at,
             "extra": dict(e.extra), "status": "failed", "error": e.problem, "sha256": None,
             "gateway_version": version, "elapsed_s": 0.0})


def _metadata(e: LogEntry, r: dict) -> dict:
    """The vehicle, time and free columns a log's row shows: what this run's inventory says. A manifest says
    all three; the layout only vehicle and day, so a time (and free columns) an earlier manifest gave for the
    same vehicle and day stay."""
    if e.source == "manifest":
        return {"vehicle": e.vehicle, "recorded_at": e.recorded_at, "extra": dict(e.extra)}
    rec = r.get("recorded_at")
    same = r.get("vehicle") == e.vehicle and isinstance(rec, str) and rec[:10] == e.day
    return {"vehicle": e.vehicle, "recorded_at": rec if same else e.recorded_at,
            "extra": dict(r.get("extra") or {}) if same else {}}


def stored_file(store: ResultStore, key: str, vehicle: str | None = None) -> Path | None:
    """Where a result is stored: under its vehicle's directory, else under any (a copy of the log stored
    first for another vehicle)."""
    if vehicle is not None and store.path(vehicle, key).is_file():
        return store.path(vehicle, key)
    return next(iter(sorted(store.dir.glob(f"*/{key}.json"))), None)


def stored_index(store: ResultStore) -> dict:
    """key -> (file, result) of every result in OUT."""
    index = {}
    for p, r in store.all():
        if r.get("key"):
            index.setdefault(r["key"], (p, r))
    return index


def _same_meta(r: dict, meta: dict) -> bool:
    return (r.get("vehicle") == meta["vehicle"] and r.get("recorded_at") == meta["recorded_at"]
            and (r.get("extra") or {}) == meta["extra"])


def update_metadata(entries, summary, store: ResultStore, index: dict) -> int:
    """Every row of this run gets its log's vehicle, time and free columns from this run's inventory
    (``_metadata``), and the stored results of logs done before are rewritten with them (moved to the new
    vehicle's directory if it changed), without re-analysing: a manifest given to an existing output reaches
    the tables, now and in later runs. A log whose content is stored for another path (a copy) is recorded in
    that result's ``copies`` with its own metadata, so that later runs keep its row too. Returns how many stored
    results were rewritten."""
    updated = 0
    for e in entries:
        key, r = summary.results.get(e.path, (None, None))
        if r is None:
            continue
        meta = _metadata(e, r)
        r.update(meta)
        if not r.get("sha256") or key not in index:
            continue                   # unreadable (not stored): the row alone
        src, stored = index[key]
        if stored.get("path") == e.path:
            if _same_meta(stored, meta):
                continue
            stored = {**stored, **meta}
            dst = store.write(meta["vehicle"], key, stored, store.arrays(src.parent.name, key) or None)
            if dst != src:             # another vehicle: the old files go once the new ones are complete
                for old in (src, src.with_suffix(".npz")):
                    try:
                        old.unlink()
                    except FileNotFoundError:
                        pass
        else:
            copies = dict(stored.get("copies") or {})
            if copies.get(e.path) == meta:
                continue
            copies[e.path] = meta
            stored = {**stored, "copies": copies}
            dst = store.write(src.parent.name, key, stored)
        index[key] = (dst, stored)
        updated += 1
    return updated


def carry_over(store: ResultStore, summary, key_of, index: dict, exclude=()) -> dict:
    """Add to ``summary.results`` every result stored in OUT (same gateway version and settings) of a log this
    run did not cover (a subset given into an existing output), copies included: the tables and fleet.md cover
    every result in OUT, never only the subset. Returns the counts for fleet.md: ``carried`` (added),
    ``superseded`` (older results of a log whose content changed since), ``other`` (results of other gateway
    versions, settings or kinds, not in the tables)."""
    exclude = set(exclude)
    by_path: dict[str, list] = {}
    counts = {"carried": 0, "superseded": 0, "other": Counter()}
    for key, (p, r) in index.items():
        sha = r.get("sha256")
        if r.get("kind") != "analyze":
            counts["other"][f"'fleet {r.get('kind')}' results"] += 1
            continue
        if not sha or key != key_of(sha, r.get("vehicle")):
            counts["other"][f"results of gateway {r.get('gateway_version')} or other analysis settings"] += 1
            continue
        rows = [r] + [{**r, "path": cp, **meta} for cp, meta in (r.get("copies") or {}).items()]
        for row in rows:
            path = row.get("path")
            if path in summary.results:
                counts["superseded"] += summary.results[path][0] != key
            elif path not in exclude:
                by_path.setdefault(path, []).append((p, row))
    from .tasks import identity
    for path, found in by_path.items():
        if len(found) > 1:             # the log changed: the result of its present content, else the newest
            try:
                now = identity(path)
            except Exception:
                now = None
            found.sort(key=lambda pr: ((pr[1].get("size"), pr[1].get("mtime_ns")) == now, pr[0].stat().st_mtime))
            counts["superseded"] += len(found) - 1
        _, r = found[-1]
        summary.results[path] = (r["key"], r)
        counts["carried"] += 1
    return counts


def fleet_analyze(entries, out_dir, scheduler=None, workers=None, wheel_specs=(), dbc=None, map_file=None,
                  plots=True, echo=None, cluster=None):
    from .report import write_analysis
    out = Path(out_dir)
    check_output(out, "analyze")
    entries, misfiled = split_entries(entries, echo)
    version = gateway_version()
    store = ResultStore(out)
    settings = json.dumps({"wheels": list(wheel_specs), "dbc": dbc, "map": map_file})
    # the analysis settings are part of the key only when they differ from the defaults
    cfg = None if settings == json.dumps({"wheels": [], "dbc": None, "map": None}) else \
        hashlib.sha256(settings.encode()).hexdigest()

    def key_of(sha, vehicle):
        return result_key(sha, version, cfg)

    token = uuid.uuid4().hex[:8]

    def submit(client, e, skip):
        return client.submit(analyze_task, e.path, skip, version, tuple(wheel_specs), dbc, map_file,
                             key=_task_key("analyze", e, token), pure=False)

    summary = run(entries, store, submit, key_of, scheduler, workers, echo, cluster=cluster)
    index = stored_index(store)
    update_metadata(entries, summary, store, index)
    for e in misfiled:
        summary.results[e.path] = _problem_result("analyze", e, version)
    archive = carry_over(store, summary, key_of, index,
                         exclude={e.path for e, _ in summary.lost} | {e.path for e in misfiled})
    try:
        report = write_analysis(out, summary, plots=plots, archive=archive)
    except OSError as exc:
        raise _write_failed(out, store, "the tables and fleet.md", exc) from None
    return summary, report


def _config_hash(config, calibration_text) -> str:
    blob = json.dumps(dataclasses.asdict(config), sort_keys=True, default=str) + (calibration_text or "")
    return hashlib.sha256(blob.encode()).hexdigest()


def calibrations(entries, calibration_dir):
    """Per vehicle the text of ``DIR/<VEHICLE>.toml`` or ``DIR/<VEHICLE>/calibration.toml`` (validated here,
    so a bad file is a user error before any task runs); vehicles without one replay uncalibrated."""
    out = {}
    if not calibration_dir:
        return out
    from ..calibration import load_calibration
    base = Path(calibration_dir)
    if not base.is_dir():
        raise FleetError(f"--calibration-dir {calibration_dir}: not a directory")
    for v in sorted({e.vehicle for e in entries}):
        for p in (base / f"{v}.toml", base / v / "calibration.toml"):
            if p.is_file():
                try:
                    load_calibration(p)
                except ValueError as exc:
                    raise FleetError(str(exc)) from None
                out[v] = p.read_text()
                break
    return out


def _not_a_baseline(against, cand: Path) -> str | None:
    """What ``cand`` is when it is not a ``fleet replay`` output with results to compare against (None: it is)."""
    if cand.is_file():
        return "a file, not a 'fleet replay' output directory or a gateway version"
    if not (cand / "results").is_dir():
        what = ("an 'analyze' report directory" if (cand / "report.json").exists() else
                "a 'fleet analyze' output without results" if (cand / "fleet.md").exists() else
                "a directory without results/")
        return f"{what}, not a 'fleet replay' output"
    kinds, ok = Counter(), 0
    for _, r in ResultStore(cand).all():
        kinds[r.get("kind")] += 1
        ok += r.get("kind") == "replay" and r.get("status") == "ok"
    if ok:
        return None
    if kinds.get("replay"):
        return f"a 'fleet replay' output whose {kinds['replay']} logs all failed: no outputs to compare against"
    if kinds.get("analyze"):
        return (f"a 'fleet analyze' output ({kinds['analyze']} analyze results, no replay result), not a "
                f"'fleet replay' output")
    return "a fleet output with no results in results/, not a 'fleet replay' output"


def _baseline_finder(against, out: Path, version: str):
    """sha256 -> (store, vehicle, key) of the baseline run's result, newest first when there are several.
    Anything else than a ``fleet replay`` output or a gateway version replayed into ``out`` is refused, naming
    what it is (an ``analyze`` output would leave every log "not in the baseline")."""
    if against is None:
        return None
    cand = Path(against)
    if cand.exists():
        what = _not_a_baseline(against, cand)
        if what is not None:
            raise FleetError(f"--against {against}: {what}; give a directory 'fleet replay --out' wrote, or a "
                             f"gateway version replayed into --out before")
        store, want_version = ResultStore(cand), None
    else:
        store, want_version = ResultStore(out), str(against)
    found = {}
    for p, r in store.all():
        if r.get("kind") != "replay" or r.get("status") != "ok" or not r.get("sha256"):
            continue
        if want_version is not None and r.get("gateway_version") != want_version:
            continue
        t = p.stat().st_mtime
        if r["sha256"] not in found or t > found[r["sha256"]][0]:
            found[r["sha256"]] = (t, store, p.parent.name, r["key"])
    if not found and want_version is not None:
        raise FleetError(f"--against {against}: neither a directory nor a gateway version replayed in {out}")
    return {sha: v[1:] for sha, v in found.items()}


def fleet_replay(entries, out_dir, config, calibration_dir=None, against=None, scheduler=None, workers=None,
                 echo=None, cluster=None):
    from .compare import compare, write_summary
    out = Path(out_dir)
    all_entries = list(entries)
    entries, misfiled = split_entries(entries, echo)
    version = gateway_version()
    store = ResultStore(out)
    cals = calibrations(entries, calibration_dir)
    baseline = _baseline_finder(against, out, version)     # refused before --out is touched
    check_output(out, "replay")
    # the settings (config and the vehicle's calibration) are part of the key: a changed threshold reruns
    def key_of(sha, vehicle):
        return result_key(sha, version, _config_hash(config, cals.get(vehicle)))

    token = uuid.uuid4().hex[:8]

    def submit(client, e, skip):
        return client.submit(replay_task, e.path, skip, version, config, cals.get(e.vehicle), True,
                             key=_task_key("replay", e, token), pure=False)

    summary = run(entries, store, submit, key_of, scheduler, workers, echo, cluster=cluster)
    update_metadata(entries, summary, store, stored_index(store))
    for e in misfiled:
        summary.results[e.path] = _problem_result("replay", e, version)
    rows = []
    for e in all_entries:
        key, r = summary.results.get(e.path, (None, None))
        if r is None:
            rows.append({"vehicle": e.vehicle, "path": e.path, "recorded_at": e.recorded_at,
                         "status": "not finished", "wheels": None,
                         "error": next((why for le, why in summary.lost if le.path == e.path), "interrupted")})
            continue
        row = {"vehicle": e.vehicle, "path": e.path, "recorded_at": e.recorded_at, "status": r["status"],
               "error": r.get("error"), "key": key, "calibrated": e.vehicle in cals, "wheels": None}
        if r["status"] == "ok":
            where = stored_file(store, key, e.vehicle)       # a copy's result may be under another vehicle
            arrays = store.arrays(where.parent.name if where else e.vehicle, key)
            new = {k[len("outputs/"):]: v for k, v in arrays.items() if k.startswith("outputs/")}
            if baseline is None:
                base = {k[len("recorded/"):]: v for k, v in arrays.items() if k.startswith("recorded/")}
                if not any(k.endswith("/t") for k in base):
                    row["note"] = "the log has no gateway outputs recorded in it (give --against)"
                    base = None
            else:
                hit = baseline.get(r["sha256"])
                base = None
                if hit is None:
                    row["note"] = f"not in the baseline {against}"
                else:
                    bstore, bveh, bkey = hit
                    b = bstore.arrays(bveh, bkey)
                    base = {k[len("outputs/"):]: v for k, v in b.items() if k.startswith("outputs/")}
            if base is not None:
                row["wheels"] = compare(base, new)
        rows.append(row)
    title = f"Fleet replay, gateway {version}"
    try:
        write_summary(out, rows, title, "the outputs recorded in each log" if against is None else
                      f"the fleet replay {against}")
    except OSError as exc:
        raise _write_failed(out, store, "summary.md", exc) from None
    return summary, rows
