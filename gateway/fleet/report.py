"""The fleet's tables (Parquet, typed, partitioned by vehicle and day; schema in docs/fleet.md) and ``fleet.md``
with its plots."""
from __future__ import annotations

import datetime as dt
import json
import math
import os
import shutil
from collections import defaultdict
from pathlib import Path

from .trends import DELTA_CHI2, MIN_DAYS, detect, series

# ---- the tables: typed columns, units in the schema, partitioned by vehicle and day (hive style) -----------
# The schema is documented in docs/fleet.md; tests/test_fleet_tables.py pins it.

PARTITIONS = ("vehicle", "day")
LOG_COLUMNS = ("vehicle", "day", "recorded_at", "path", "sha256", "key", "gateway_version", "status", "error",
               "frames", "accepted", "rejected_total", "rejected", "lost", "faults_total", "faults", "elapsed_s",
               "worker", "extra")


def log_row(key: str, r: dict) -> dict:
    """One log's row (plain values; ``write_parquet`` types them): the counters as dicts, None when the log
    has none (it failed before the gateway ran)."""
    c = r.get("counters") or {}
    return {"vehicle": r.get("vehicle"), "recorded_at": r.get("recorded_at"), "path": r.get("path"),
            "sha256": r.get("sha256"), "key": key, "gateway_version": r.get("gateway_version"),
            "status": r.get("status"), "error": r.get("error"), "frames": c.get("frames"),
            "accepted": c.get("accepted"), "rejected_total": sum((c.get("rejected") or {}).values()) if c else None,
            "rejected": dict(c.get("rejected") or {}) if c else None, "lost": c.get("lost"),
            "faults_total": sum((c.get("faults") or {}).values()) if c else None,
            "faults": dict(c.get("faults") or {}) if c else None, "elapsed_s": r.get("elapsed_s"),
            "worker": r.get("worker"), "extra": dict(r.get("extra") or {})}


def recorded_time(value) -> dt.datetime | None:
    """``recorded_at`` as the manifest or the layout gave it (ISO date or date-time) as an aware date-time: a
    time without a zone is UTC, a date alone its midnight UTC."""
    if isinstance(value, dt.datetime):
        t = value
    elif isinstance(value, str) and value.strip():
        try:
            t = dt.datetime.fromisoformat(value.strip())
        except ValueError:
            return None
    else:
        return None
    return t if t.tzinfo is not None else t.replace(tzinfo=dt.timezone.utc)


def recorded_day(value) -> dt.date | None:
    """The calendar day of ``recorded_at`` as written, in its own time zone: the day the trends count."""
    if isinstance(value, dt.datetime):
        return value.date()
    if isinstance(value, dt.date):
        return value
    try:
        return dt.date.fromisoformat(value.strip()[:10]) if isinstance(value, str) else None
    except ValueError:
        return None


def _field(name, type_, unit=None, doc=None):
    import pyarrow as pa
    md = {k: v for k, v in (("unit", unit), ("description", doc)) if v}
    return pa.field(name, type_, metadata=md or None)


def _schema(table: str, fields: list):
    """The schema with its units twice: per field (``unit`` in the field's metadata, what pyarrow shows) and
    as JSON in the file's key-value metadata (``gateway.units``, what every Parquet reader can get at)."""
    import pyarrow as pa
    units = {f.name: f.metadata[b"unit"].decode() for f in fields if f.metadata and b"unit" in f.metadata}
    return pa.schema(fields, metadata={"gateway.table": table, "gateway.schema": "docs/fleet.md",
                                       "gateway.units": json.dumps(units)})


def _key_fields():
    """The columns every table starts with: the partitions, the log's time and identity."""
    import pyarrow as pa
    return [_field("vehicle", pa.string(), doc="vehicle (hive partition)"),
            _field("day", pa.date32(), doc="calendar day of recorded_at in its own time zone (hive partition)"),
            _field("recorded_at", pa.timestamp("us", tz="UTC"),
                   doc="when the log was recorded (manifest or layout; without a zone: UTC)"),
            _field("path", pa.string(), doc="the log as the workers open it"),
            _field("key", pa.string(), doc="result key: content hash, gateway version [, settings]")]


def _schemas():
    """The ``logs`` and ``effects`` tables' schemas. ``rejected`` counts the frames per reason of the engine
    (``gateway.engine.decode.REJECT_REASONS``), ``faults`` the faults raised per wheel and fault
    (``gateway.faults.Fault``); ``write_parquet`` adds any other key a result brings (another gateway version)."""
    import pyarrow as pa

    from ..codec import WHEELS
    from ..engine.decode import REJECT_REASONS
    from ..faults import Fault
    counters = pa.struct([(r, pa.int64()) for r in REJECT_REASONS])
    per_wheel = pa.struct([(f.name, pa.int64()) for f in Fault if f is not Fault.NONE])
    vehicle, day, recorded_at, path, key = _key_fields()
    logs = _schema("logs", [
        vehicle, day, recorded_at, path,
        _field("sha256", pa.string(), doc="SHA-256 of the log file's content"), key,
        _field("gateway_version", pa.string()),
        _field("status", pa.string(), doc="ok, failed or lost (lost: its worker died beyond the retries)"),
        _field("error", pa.string(), doc="why it failed"),
        _field("frames", pa.int64(), "frames", "frames the gateway received"),
        _field("accepted", pa.int64(), "frames", "gateway input frames accepted"),
        _field("rejected_total", pa.int64(), "frames", "frames rejected, all reasons"),
        _field("rejected", counters, "frames", "frames rejected per reason (null: no counters, the log failed)"),
        _field("lost", pa.int64(), "frames", "input frames inferred lost from counter gaps"),
        _field("faults_total", pa.int64(), "count", "faults raised, all wheels"),
        _field("faults", pa.struct([(w, per_wheel) for w in WHEELS]), "count",
               "times each fault was raised, per wheel (faults.FL.STALE_INPUT)"),
        _field("elapsed_s", pa.float64(), "s", "wall time of the log's task"),
        _field("worker", pa.string(), doc="the Dask worker that ran it"),
        _field("extra", pa.map_(pa.string(), pa.string()), doc="the manifest's free columns")])
    effects = _schema("effects", [
        vehicle, day, recorded_at, key, path,
        _field("wheel", pa.string()), _field("sensor", pa.string(), doc="sincos, encoder or pair"),
        _field("effect", pa.string(), doc="catalogue name (docs/analysis.md)"), _field("param", pa.string()),
        _field("value", pa.float64(), doc="fitted value, in the row's unit"),
        _field("sigma", pa.float64(), doc="its 1-sigma uncertainty, in the row's unit (null: none fitted)"),
        _field("unit", pa.string(), doc="unit of value and sigma"),
        _field("heldout_gain", pa.float64(), "1", "fraction of the held-out error the effect removed"),
        _field("heldout_z", pa.float64(), "1", "significance of that gain (z score)"),
        _field("trend", pa.bool_(), doc="followed over the days by fleet.md's trend rule")])
    return logs, effects


def _f(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def _widen(t, values):
    """A struct type with every key of ``values`` (dicts; ``"FL.STALE_INPUT"`` is key ``STALE_INPUT`` of child
    ``FL``): the known keys first, any other after them as int64, so that no counter is ever dropped."""
    import pyarrow as pa
    if not pa.types.is_struct(t):
        return t
    names = [c.name for c in t]
    seen: dict[str, list] = defaultdict(list)
    for v in values:
        for k, x in (v.items() if isinstance(v, dict) else ()):
            head, sep, tail = str(k).partition(".")
            if sep and head in names and pa.types.is_struct(t.field(head).type):
                seen[head].append({tail: x})
            else:
                seen[str(k)].append(x)
    children = [c.with_type(_widen(c.type, seen.get(c.name, ()))) for c in t]
    children += [pa.field(k, pa.int64()) for k in sorted(seen) if k not in names]
    return pa.struct(children)


def _fit(v, t):
    """A plain value (ISO strings, dicts of counters, NaN) as the Arrow type wants it."""
    import pyarrow as pa
    if v is None:
        return None
    if pa.types.is_timestamp(t):
        return recorded_time(v)
    if pa.types.is_date(t):
        return recorded_day(v)
    if pa.types.is_struct(t):
        d = dict(v)
        for k in list(d):
            head, sep, tail = str(k).partition(".")
            if sep and t.get_field_index(head) >= 0 and pa.types.is_struct(t.field(head).type):
                d.setdefault(head, {})[tail] = d.pop(k)
        # a counter the result does not name was not counted: 0 (the struct is null when there are no counters)
        return {c.name: _fit(d.get(c.name, 0 if pa.types.is_integer(c.type) else {} if pa.types.is_struct(c.type)
                                   else None), c.type) for c in t}
    if pa.types.is_map(t):
        return [(str(k), None if x is None else str(x)) for k, x in dict(v).items()]
    if pa.types.is_list(t):
        return [_fit(x, t.value_type) for x in v]
    if pa.types.is_floating(t):
        return float(v) if math.isfinite(float(v)) else None
    if pa.types.is_integer(t):
        return int(v)
    if pa.types.is_boolean(t):
        return bool(v)
    return v


def write_parquet(root: Path, rows: list[dict], schema) -> None:
    """Replace the dataset at ``root`` by ``rows``, partitioned hive style (``vehicle=V01/day=2026-11-02/``),
    never leaving half of one; ``_common_metadata`` holds the schema (also of an empty table). ``day`` comes from
    ``recorded_at`` when a row has none. Files and directories get the modes the umask gives."""
    import pyarrow as pa
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq

    from .store import make_unique_dir
    root.parent.mkdir(parents=True, exist_ok=True)
    schema = pa.schema([f.with_type(_widen(f.type, [r.get(f.name) for r in rows])) for f in schema],
                       metadata=schema.metadata)
    typed = [{f.name: _fit(r.get(f.name) if f.name != "day" or r.get("day") is not None else r.get("recorded_at"),
                           f.type) for f in schema} for r in rows]
    tmp = make_unique_dir(root.parent, f".{root.name}-")
    try:
        table = pa.Table.from_pylist(typed, schema=schema)
        if len(table):
            part = ds.partitioning(pa.schema([schema.field(p) for p in PARTITIONS]), flavor="hive")
            ds.write_dataset(table, tmp, format="parquet", partitioning=part, basename_template="part-{i}.parquet",
                             existing_data_behavior="overwrite_or_ignore")
        pq.write_metadata(schema, tmp / "_common_metadata")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = root.with_name(f".{root.name}-old")
    shutil.rmtree(old, ignore_errors=True)       # left by a run killed between the two renames
    if root.exists():
        os.replace(root, old)
    os.replace(tmp, root)
    shutil.rmtree(old, ignore_errors=True)


def read_table(root):
    """A table as written, every column typed (``day`` a date, not the string hive partitioning infers)."""
    import pyarrow as pa
    import pyarrow.dataset as ds
    import pyarrow.parquet as pq
    schema = pq.read_schema(Path(root) / "_common_metadata")
    part = ds.partitioning(pa.schema([schema.field(p) for p in PARTITIONS]), flavor="hive")
    return ds.dataset(root, schema=schema, partitioning=part).to_table()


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


# ---- fleet.md ----------------------------------------------------------------------------------------------

def md_text(value) -> str:
    """A value as the text of a Markdown table cell: a raw ``|`` would end the cell and a newline the row, a
    ``<W>`` would be read as an HTML tag; None is ``-``."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    text = " ".join(str(value).split())
    return text.replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;") or "-"


def md_code(value) -> str:
    """A value as a code span in a Markdown table cell (a path, an error text): shown as it is, ``|`` escaped
    (GitHub's tables split cells on a raw one even inside a code span), newlines as spaces."""
    if value is None:
        return "-"
    text = " ".join(str(value).split()).replace("|", "\\|")
    longest, n = 0, 0
    for c in text:
        n = n + 1 if c == "`" else 0
        longest = max(longest, n)
    fence = "`" * (longest + 1)
    pad = " " if text.startswith("`") or text.endswith("`") else ""
    return f"{fence}{pad}{text}{pad}{fence}" if text else "-"


FOLLOWED_SENSORS = ("sincos", "encoder")


def coverage(results: dict, lost=()) -> tuple[dict, dict]:
    """What the trends can judge: per vehicle its logs, those not analysed (failed or lost) and the days of the
    analysed ones; per (vehicle, wheel, sensor) the analysed logs in which the sensor was and their days."""
    vehicles = defaultdict(lambda: {"logs": 0, "not_analysed": 0, "days": set()})
    sensors = defaultdict(lambda: {"logs": 0, "days": set()})
    for _, r in results.values():
        v = vehicles[r.get("vehicle")]
        v["logs"] += 1
        if r.get("status") != "ok":
            v["not_analysed"] += 1
            continue
        day = str(r.get("recorded_at") or "")[:10]
        v["days"].add(day)
        wheels = (r.get("report") or {}).get("wheels") or {}
        seen = {(w, s) for w, ss in wheels.items() for s in ss if s in FOLLOWED_SENSORS} or \
            {(row["wheel"], row["sensor"]) for row in r.get("effects") or [] if row.get("sensor") in FOLLOWED_SENSORS}
        for w, sensor in seen:
            c = sensors[(r.get("vehicle"), w, sensor)]
            c["logs"] += 1
            c["days"].add(day)
    for e, _ in lost:
        vehicles[e.vehicle]["logs"] += 1
        vehicles[e.vehicle]["not_analysed"] += 1
    return dict(vehicles), dict(sensors)


def too_few_days(results: dict, lost=()) -> tuple[list[dict], int]:
    """The sensors (and vehicles without one analysed log) a trend cannot be judged on: analysed logs on fewer
    than ``MIN_DAYS`` days. Returns one row per vehicle and sensor (``wheel``, ``sensor`` None: a vehicle without
    an analysed log) and the number of sensors that could be judged."""
    vehicles, sensors = coverage(results, lost)
    rows = [{"vehicle": k[0], "wheel": k[1], "sensor": k[2], "logs": c["logs"], "days": len(c["days"]),
             "not_analysed": vehicles[k[0]]["not_analysed"]}
            for k, c in sorted(sensors.items(), key=lambda kc: tuple(map(str, kc[0]))) if len(c["days"]) < MIN_DAYS]
    have = {k[0] for k in sensors}
    rows += [{"vehicle": v, "wheel": None, "sensor": None, "logs": 0, "days": 0, "not_analysed": c["not_analysed"]}
             for v, c in sorted(vehicles.items(), key=lambda vc: str(vc[0])) if v not in have]
    return rows, sum(1 for c in sensors.values() if len(c["days"]) >= MIN_DAYS)


def _too_few_rows(unjudged: list[dict], results: dict) -> list[str]:
    """fleet.md's table of ``too_few_days``: a vehicle whose sensors all share the same counts in one row."""
    _, sensors = coverage(results)
    per_vehicle = defaultdict(list)
    for u in unjudged:
        per_vehicle[u["vehicle"]].append(u)
    lines = []
    for v, us in per_vehicle.items():
        counts = {(u["logs"], u["days"], u["not_analysed"]) for u in us}
        n_sensors = sum(1 for k in sensors if k[0] == v)
        if us[0]["wheel"] is None:
            names = ["none analysed"]
        elif len(counts) == 1 and len(us) == n_sensors and len(us) > 1:
            names = [f"all {len(us)} ({', '.join(sorted({u['wheel'] for u in us}))}: "
                     f"{' and '.join(sorted({u['sensor'] for u in us}, reverse=True))})"]
        else:
            names = None
        groups = [(names[0], us[0])] if names else [(f"{u['wheel']} {u['sensor']}", u) for u in us]
        lines += [f"| {md_text(v)} | {md_text(name)} | {u['logs']} | {u['days']} | {u['not_analysed']} |"
                  for name, u in groups]
    return lines


def _archive_lines(archive: dict | None) -> list[str]:
    """What OUT holds besides this run's logs: results carried from earlier runs, and those not in the tables."""
    if not archive:
        return []
    lines = []
    if archive.get("carried"):
        lines.append(f"{archive['carried']} of these logs were not given to this run: their results, stored in "
                     f"`results/` by earlier runs, are included (the tables and this report cover every result "
                     f"in this output).")
    other = [f"{n} {what}" for what, n in sorted((archive.get("other") or {}).items())]
    if archive.get("superseded"):
        other.append(f"{archive['superseded']} older results of logs whose content changed since")
    if other:
        lines.append(f"`results/` also holds {', '.join(other)}: not in these tables (give another --out to keep "
                     f"runs of another version or settings apart).")
    return lines


def write_analysis(out: Path, summary, plots: bool = True, archive: dict | None = None) -> dict:
    """Parquet tables, trend flags (``flags.json``) and ``fleet.md``; returns the flags and counts.

    ``summary.results`` is every result the report covers (this run's and, ``jobs.carry_over``, those of
    earlier runs in OUT); ``archive`` its counts for fleet.md."""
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
    n_lost = sum(r["status"] == "lost" for r in logs)
    unjudged, judged = too_few_days(summary.results, summary.lost)
    md = ["# Fleet analysis", "",
          f"{len(logs)} logs of {len({r['vehicle'] for r in logs})} vehicles: {len(logs) - len(failed)} analysed, "
          f"{len(failed) - n_lost} failed, {n_lost} lost; {summary.done} done in this run, {summary.skipped} by "
          f"earlier runs" + (", **run interrupted: rerun to finish**" if summary.interrupted else "") + ".", "",
          *[x for line in _archive_lines(archive) for x in (line, "")],
          "Tables: `logs.parquet/` (one row per log: counters, status, error) and `effects.parquet/` (one row "
          "per fitted parameter, sigma and held-out gain per log, wheel and sensor), partitioned by vehicle and day "
          "(schema and queries: docs/fleet.md).", "",
          "## Sensors whose parameters moved beyond their uncertainty", ""]
    if flags:
        md += ["| vehicle | wheel | sensor | parameter | unit | kind | day | before | after | change / sigma | "
               "delta chi-square vs constant | note |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for f in flags:
            md.append(f"| {md_text(f['vehicle'])} | {md_text(f['wheel'])} | {md_text(f['sensor'])} | "
                      f"{md_text(f['effect'] + '.' + f['param'])} | "
                      f"{md_text(f['unit'] or '-')} | {'sudden change' if f['kind'] == 'step' else 'drift'} | "
                      f"{md_text(f['day'])} | {f['before']:.4g} | {f['after']:.4g} | {f['z']:.1f} | "
                      f"{f['delta_chi2']:.1f} | {md_text(_note(f))} |")
    elif not unjudged:
        md.append("None: every sensor's parameters stayed within their uncertainty over the logs' days.")
    elif judged:
        md.append(f"None among the {judged} sensors with analysed logs on at least {MIN_DAYS} days; "
                  f"{len(unjudged)} have fewer and were not judged (see \"Too few days to judge a trend\").")
    else:
        md.append(f"None found, but nothing could be judged: no sensor has analysed logs on {MIN_DAYS} days "
                  f"(see \"Too few days to judge a trend\").")
    if unjudged:
        md += ["", "## Too few days to judge a trend", "",
               f"A drift or a sudden change needs analysed logs on at least {MIN_DAYS} days; these sensors have "
               f"fewer, so nothing can be said of them either way (their parameters are in the tables). Logs that "
               f"failed or were lost count for nothing.", "",
               "| vehicle | sensors | analysed logs | days | logs of the vehicle not analysed |",
               "|---|---|---|---|---|"]
        md += _too_few_rows(unjudged, summary.results)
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
        md += ["| vehicle | recorded | log | status | error |", "|---|---|---|---|---|"]
        for r in sorted(failed, key=lambda r: (str(r["vehicle"] or ""), str(r["path"] or ""))):
            md.append(f"| {md_text(r['vehicle'])} | {md_text(r['recorded_at'])} | {md_code(r['path'])} | "
                      f"{md_text(r['status'])} | {md_code(r['error'])} |")
    else:
        md.append("None.")
    if img:
        md += ["", "## Parameters over time", ""]
        for k in sorted(img, key=lambda k: (k not in flagged_sensors, k)):
            title = md_text(f"{k[0]} {k[1]} {k[2]}")
            md += [f"### {title}" + (" (flagged)" if k in flagged_sensors else ""), "",
                   f"![{title}](<{img[k]}>)", ""]
    (out / "fleet.md").write_text("\n".join(md) + "\n")
    return {"flags": flags, "logs": len(logs), "failed": len(failed) - n_lost, "lost": n_lost,
            "unjudged": sum(u["wheel"] is not None for u in unjudged),
            "unjudged_vehicles": len({u["vehicle"] for u in unjudged})}
