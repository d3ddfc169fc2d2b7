"""``fleet analyze`` and ``fleet replay`` as functions (the CLI and the benchmark call these)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import uuid
from pathlib import Path

from .inventory import FleetError, LogEntry
from .runner import run
from .store import ResultStore, result_key, safe
from .tasks import analyze_task, gateway_version, replay_task


def _task_key(kind: str, e: LogEntry, run_token: str) -> str:
    """Readable on the dashboard, unique per run: two runs on one scheduler (other settings, other users)
    never share a task."""
    return f"{kind}-{safe(e.vehicle)}-{Path(e.path).name}-{hashlib.sha1(e.path.encode()).hexdigest()[:8]}-{run_token}"


def fleet_analyze(entries, out_dir, scheduler=None, workers=None, wheel_specs=(), dbc=None, map_file=None,
                  plots=True, echo=None):
    from .report import write_analysis
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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

    summary = run(entries, store, submit, key_of, scheduler, workers, echo)
    report = write_analysis(out, summary, plots=plots)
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


def _baseline_finder(against, out: Path, version: str):
    """sha256 -> (store, vehicle, key) of the baseline run's result, newest first when there are several."""
    if against is None:
        return None
    cand = Path(against)
    if (cand / "results").is_dir():
        store, want_version = ResultStore(cand), None
    elif cand.exists():
        raise FleetError(f"--against {against}: not a fleet replay output (no results/ in it)")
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
            found[r["sha256"]] = (t, store, r["vehicle"], r["key"])
    if not found and want_version is not None:
        raise FleetError(f"--against {against}: neither a directory nor a gateway version replayed in {out}")
    return {sha: v[1:] for sha, v in found.items()}


def fleet_replay(entries, out_dir, config, calibration_dir=None, against=None, scheduler=None, workers=None,
                 echo=None):
    from .compare import compare, write_summary
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    version = gateway_version()
    store = ResultStore(out)
    cals = calibrations(entries, calibration_dir)
    baseline = _baseline_finder(against, out, version)
    # the settings (config and the vehicle's calibration) are part of the key: a changed threshold reruns
    def key_of(sha, vehicle):
        return result_key(sha, version, _config_hash(config, cals.get(vehicle)))

    token = uuid.uuid4().hex[:8]

    def submit(client, e, skip):
        return client.submit(replay_task, e.path, skip, version, config, cals.get(e.vehicle), True,
                             key=_task_key("replay", e, token), pure=False)

    summary = run(entries, store, submit, key_of, scheduler, workers, echo)
    rows = []
    for e in entries:
        key, r = summary.results.get(e.path, (None, None))
        if r is None:
            rows.append({"vehicle": e.vehicle, "path": e.path, "status": "not finished", "wheels": None,
                         "error": next((why for le, why in summary.lost if le.path == e.path), "interrupted")})
            continue
        row = {"vehicle": e.vehicle, "path": e.path, "recorded_at": e.recorded_at, "status": r["status"],
               "error": r.get("error"), "key": key, "calibrated": e.vehicle in cals, "wheels": None}
        if r["status"] == "ok":
            arrays = store.arrays(e.vehicle, key)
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
    write_summary(out, rows, title, "the outputs recorded in each log" if against is None else
                  f"the fleet replay {against}")
    return summary, rows
