"""The fleet's tables (Parquet, partitioned by vehicle) and ``fleet.md`` with its plots."""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path

from .trends import DELTA_CHI2, detect, series

LOG_COLUMNS = ("vehicle", "recorded_at", "path", "sha256", "key", "gateway_version", "status", "error",
               "frames", "accepted", "rejected_total", "rejected", "lost", "faults_total", "faults", "elapsed_s",
               "worker", "extra")


def log_row(key: str, r: dict) -> dict:
    c = r.get("counters") or {}
    return {"vehicle": r.get("vehicle"), "recorded_at": r.get("recorded_at"), "path": r.get("path"),
            "sha256": r.get("sha256"), "key": key, "gateway_version": r.get("gateway_version"),
            "status": r.get("status"), "error": r.get("error"), "frames": c.get("frames"),
            "accepted": c.get("accepted"), "rejected_total": sum((c.get("rejected") or {}).values()) if c else None,
            "rejected": json.dumps(c.get("rejected") or {}), "lost": c.get("lost"),
            "faults_total": sum((c.get("faults") or {}).values()) if c else None,
            "faults": json.dumps(c.get("faults") or {}), "elapsed_s": r.get("elapsed_s"),
            "worker": r.get("worker"), "extra": json.dumps(r.get("extra") or {})}


def write_parquet(root: Path, rows: list[dict], schema) -> None:
    """Replace the dataset at ``root`` (one directory per vehicle) by ``rows``, never leaving half of one."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root.parent, prefix=f".{root.name}-"))
    table = pa.Table.from_pylist(rows, schema=schema)
    if len(table):
        pq.write_to_dataset(table, str(tmp), partition_cols=["vehicle"])
    old = root.with_name(f".{root.name}-old")
    if root.exists():
        os.replace(root, old)
    os.replace(tmp, root)
    shutil.rmtree(old, ignore_errors=True)


def _schemas():
    import pyarrow as pa
    logs = pa.schema([("vehicle", pa.string()), ("recorded_at", pa.string()), ("path", pa.string()),
                      ("sha256", pa.string()), ("key", pa.string()), ("gateway_version", pa.string()),
                      ("status", pa.string()), ("error", pa.string()), ("frames", pa.int64()),
                      ("accepted", pa.int64()), ("rejected_total", pa.int64()), ("rejected", pa.string()),
                      ("lost", pa.int64()), ("faults_total", pa.int64()), ("faults", pa.string()),
                      ("elapsed_s", pa.float64()), ("worker", pa.string()), ("extra", pa.string())])
    effects = pa.schema([("vehicle", pa.string()), ("recorded_at", pa.string()), ("key", pa.string()),
                         ("path", pa.string()), ("wheel", pa.string()), ("sensor", pa.string()),
                         ("effect", pa.string()), ("param", pa.string()), ("value", pa.float64()),
                         ("sigma", pa.float64()), ("unit", pa.string()), ("heldout_gain", pa.float64()),
                         ("heldout_z", pa.float64()), ("trend", pa.bool_())])
    return logs, effects


def _f(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def analysis_tables(results: dict) -> tuple[list[dict], list[dict]]:
    logs, effects = [], []
    for key, r in results.values():
        logs.append(log_row(key, r))
        for row in r.get("effects") or []:
            effects.append({"vehicle": r["vehicle"], "recorded_at": r.get("recorded_at"), "key": key,
                            "path": r.get("path"), **{k: _f(v) for k, v in row.items()}})
    return logs, effects


def _plot_sensor(path: Path, title: str, sers: dict, flagged: set) -> None:
    import datetime as dt

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    n = len(sers)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for ax, (name, ser) in zip(axes[:, 0], sorted(sers.items())):
        pts = ser["points"]
        t = [dt.datetime.fromisoformat(d) for d, v, _ in pts if v is not None]
        y = [v for _, v, _ in pts if v is not None]
        e = [s if s is not None and math.isfinite(s) else 0.0 for _, v, s in pts if v is not None]
        ax.errorbar(t, y, yerr=e, fmt="o", ms=3, capsize=2, label="log (1 sigma)")
        if "days" in ser:
            dd = [dt.datetime.fromisoformat(d) for d in ser["days"]]
            ax.errorbar(dd, ser["day_mean"], yerr=ser["day_sigma"], fmt="s-", ms=4, alpha=0.6,
                        label="day mean (absent = 0)")
        ax.set_ylabel(name, fontsize=7)
        ax.grid(alpha=0.3)
        if name in flagged:
            f = ser["flag"]
            ax.set_title(f"{name}: {f['kind']} {f['day']} ({f['change']:+.3g} {f['unit']}, {f['z']:.0f} sigma)",
                         fontsize=8, color="tab:red")
    axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=9)
    fig.autofmt_xdate()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _note(flag: dict) -> str:
    """What a flag explains too (an eccentricity step the new tooth table's order 1 accounts for), or for an
    eccentricity flag on the day of a new table, how far it exceeds that table's order 1."""
    notes = [f"also {a['effect']}.{a['param']} {a['before']:.4g} -> {a['after']:.4g} {a['unit']}: the tables' "
             f"order 1 (sigma {a['table_order1_sigma']:.2g} {a['unit']}, delta chi-square beyond it "
             f"{a['delta_chi2_beyond_table']:.1f})" for a in flag.get("absorbed", [])]
    if "delta_chi2_beyond_table" in flag:       # an eccentricity flag kept on the day of a new table
        notes.append(f"beyond the new tooth table's order 1 (sigma {flag['table_order1_sigma']:.2g} {flag['unit']}) "
                     f"by delta chi-square {flag['delta_chi2_beyond_table']:.1f}: re-mounted too")
    return "; ".join(notes) or "-"


def write_analysis(out: Path, summary, plots: bool = True) -> dict:
    """Parquet tables, trend flags (``flags.json``) and ``fleet.md``; returns the flags and counts."""
    logs, effects = analysis_tables(summary.results)
    logs_schema, effects_schema = _schemas()
    for e, reason in summary.lost:
        logs.append({"vehicle": e.vehicle, "recorded_at": e.recorded_at, "path": e.path, "status": "lost",
                     "error": reason, **{k: None for k in LOG_COLUMNS if k not in
                                         ("vehicle", "recorded_at", "path", "status", "error")}})
    write_parquet(out / "logs.parquet", logs, logs_schema)
    write_parquet(out / "effects.parquet", effects, effects_schema)
    sers = series(logs, effects)
    flags = detect(sers)
    (out / "flags.json").write_text(json.dumps(flags, indent=1))
    by_sensor = defaultdict(dict)
    for k, ser in sers.items():
        by_sensor[k[:3]][f"{k[3]}.{k[4]}"] = ser
    flagged_sensors = defaultdict(set)
    for f in flags:
        flagged_sensors[(f["vehicle"], f["wheel"], f["sensor"])].add(f"{f['effect']}.{f['param']}")
    img = {}
    if plots:
        for k, sset in sorted(by_sensor.items()):
            name = f"{k[0]}_{k[1]}_{k[2]}.png".replace("/", "_")
            _plot_sensor(out / "plots" / name, f"{k[0]} {k[1]} {k[2]}", sset, flagged_sensors.get(k, set()))
            img[k] = f"plots/{name}"
    failed = [r for r in logs if r["status"] != "ok"]
    md = ["# Fleet analysis", "",
          f"{len(logs)} logs of {len({r['vehicle'] for r in logs})} vehicles: {len(logs) - len(failed)} analysed, "
          f"{len(failed)} failed; {summary.done} done in this run, {summary.skipped} by earlier runs"
          + (", **run interrupted: rerun to finish**" if summary.interrupted else "") + ".", "",
          "Tables: `logs.parquet/` (one row per log: counters, status, error) and `effects.parquet/` (one row "
          "per fitted parameter, sigma and held-out gain per log, wheel and sensor), partitioned by vehicle.", "",
          "## Sensors whose parameters moved beyond their uncertainty", ""]
    if flags:
        md += ["| vehicle | wheel | sensor | parameter | unit | kind | day | before | after | change / sigma | "
               "delta chi-square vs constant | note |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for f in flags:
            md.append(f"| {f['vehicle']} | {f['wheel']} | {f['sensor']} | {f['effect']}.{f['param']} | "
                      f"{f['unit'] or '-'} | {'sudden change' if f['kind'] == 'step' else 'drift'} | {f['day']} | "
                      f"{f['before']:.4g} | {f['after']:.4g} | {f['z']:.1f} | {f['delta_chi2']:.1f} | "
                      f"{_note(f)} |")
    else:
        md.append("None: every sensor's parameters stayed within their uncertainty over the logs' days.")
    md += ["", f"Method: day means weighted by each log's fitted sigma (a log that did not select an effect counts "
           f"as 0 at the others' resolution; a parameter without a fitted sigma uses the log-to-log scatter); "
           f"flagged when a drift (line) or a single step explains more than chi-square {DELTA_CHI2:.0f} over a constant; "
           "tone-wheel effects are followed by their magnitude (their phase refers to an arbitrary first tooth), the "
           "two sensors' speed ratio as the tone wheel's teeth seen per revolution; the vehicle's kinematics "
           "(rolling radius, tyre growth, slip: `wheel_speed*` rows) are in the table but not followed. "
           "Delta chi-square: how much the flag's step or line lowers chi-square against a constant (one parameter "
           "more). One change, one finding: a new tooth table (a step of `tonewheel_tooth_pitch.amplitude`) also "
           "brings its own once-per-revolution part, which the analysis fits as eccentricity; an eccentricity change "
           "on that sensor and day is listed with the table (note) unless it exceeds, by more than "
           f"chi-square {DELTA_CHI2:.0f}, what the old and new tables' order-1 parts can move it (their sigma from "
           "the tables' other orders: independent tooth errors have a flat spectrum).",
           "", "## Logs that failed", ""]
    if failed:
        md += ["| vehicle | recorded | log | error |", "|---|---|---|---|"]
        for r in sorted(failed, key=lambda r: (r["vehicle"] or "", r["path"] or "")):
            md.append(f"| {r['vehicle']} | {r['recorded_at']} | `{r['path']}` | {r['error']} |")
    else:
        md.append("None.")
    if img:
        md += ["", "## Parameters over time", ""]
        for k in sorted(img, key=lambda k: (k not in flagged_sensors, k)):
            md += [f"### {k[0]} {k[1]} {k[2]}" + (" (flagged)" if k in flagged_sensors else ""), "",
                   f"![{k[0]} {k[1]} {k[2]}]({img[k]})", ""]
    (out / "fleet.md").write_text("\n".join(md) + "\n")
    return {"flags": flags, "logs": len(logs), "failed": len(failed)}
