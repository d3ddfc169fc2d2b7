"""A fleet replay against its baseline: per log and wheel, speed differences, lock and fault decisions changed.

Outputs are compared tick by tick: the gateway's output grid is a pure function of an integer index, so the
same tick has the same time stamp (to the microsecond) in both runs. Lock and fault decisions are compared as
their transitions (time, new state): a decision changed is a transition in one run that the other lacks.
"""
from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np

from ..codec import WHEELS

US = 1e6


def _transitions(t, v) -> list[tuple[int, float]]:
    out, last = [], None
    for ti, vi in zip(np.asarray(t, float), np.asarray(v, float)):
        vi = -1.0 if math.isnan(vi) else float(vi)     # "not available" is a state of its own
        if vi != last:
            out.append((int(round(ti * US)), vi))
            last = vi
    return out


def _changed(base, new) -> list[dict]:
    a, b = Counter(base), Counter(new)
    only_a, only_b = a - b, b - a
    rows = [{"t": t / US, "baseline": v, "new": None} for (t, v) in sorted(only_a.elements())]
    rows += [{"t": t / US, "baseline": None, "new": v} for (t, v) in sorted(only_b.elements())]
    return sorted(rows, key=lambda r: r["t"])


def compare(base: dict, new: dict) -> dict:
    """``base``/``new``: arrays ``WHEEL/field`` (``tasks.output_summary``). Per wheel the differences."""
    out = {}
    for w in WHEELS:
        if f"{w}/t" not in base and f"{w}/t" not in new:
            continue
        g = lambda d, k: np.asarray(d.get(f"{w}/{k}", np.empty(0)), float)   # noqa: E731
        tb, tn = np.rint(g(base, "t") * US).astype(np.int64), np.rint(g(new, "t") * US).astype(np.int64)
        common, ib, i_n = np.intersect1d(tb, tn, return_indices=True)
        sb, sn = g(base, "speed")[ib], g(new, "speed")[i_n]
        both = np.isfinite(sb) & np.isfinite(sn)
        d = sn[both] - sb[both]
        qb, qn = g(base, "quality")[ib], g(new, "quality")[i_n]
        out[w] = {
            "ticks_baseline": int(len(tb)), "ticks_new": int(len(tn)), "ticks_matched": int(len(common)),
            "speed_max_abs_diff": float(np.max(np.abs(d))) if len(d) else 0.0,
            "speed_rms_diff": float(np.sqrt(np.mean(d * d))) if len(d) else 0.0,
            "speed_p99_abs_diff": float(np.percentile(np.abs(d), 99)) if len(d) else 0.0,
            "validity_changed": int(np.sum(np.isfinite(sb) != np.isfinite(sn))),
            "quality_changed": int(np.sum(~((qb == qn) | (np.isnan(qb) & np.isnan(qn))))),
            "lock_changes": _changed(_transitions(g(base, "lock_t"), g(base, "locked")),
                                     _transitions(g(new, "lock_t"), g(new, "locked"))),
            "fault_changes": _changed(_transitions(g(base, "diag_t"), g(base, "fault")),
                                      _transitions(g(new, "diag_t"), g(new, "fault"))),
        }
    return out


def differs(wheels: dict) -> bool:
    return any(c["speed_max_abs_diff"] > 0 or c["validity_changed"] or c["quality_changed"] or c["lock_changes"]
               or c["fault_changes"] or c["ticks_baseline"] != c["ticks_new"] or c["ticks_matched"] != c["ticks_new"]
               for c in wheels.values())


def _state(v, kind):
    if v is None:
        return "-"
    if v == -1.0:
        return "n/a"
    return ("locked" if v else "released") if kind == "lock" else str(int(v))


def _comparison_schema():
    """``comparison.parquet``: one row per log and wheel compared (a log not compared: one row, wheel null),
    with the conventions of the analysis tables (``report._key_fields``; docs/fleet.md)."""
    import pyarrow as pa

    from .report import _field, _key_fields, _schema
    change = pa.list_(pa.struct([("t", pa.float64()), ("baseline", pa.int8()), ("new", pa.int8())]))
    ticks = "ticks"
    return _schema("comparison", _key_fields() + [
        _field("status", pa.string(), doc="ok, failed or not finished"),
        _field("error", pa.string()), _field("note", pa.string(), doc="why a log was not compared"),
        _field("calibrated", pa.bool_(), doc="replayed with the vehicle's --calibration-dir file"),
        _field("wheel", pa.string(), doc="null: the log was not compared"),
        _field("differs", pa.bool_(), doc="any difference on this wheel"),
        _field("ticks_baseline", pa.int64(), ticks, "WHEEL_SPEED ticks in the baseline"),
        _field("ticks_new", pa.int64(), ticks, "WHEEL_SPEED ticks in the new replay"),
        _field("ticks_matched", pa.int64(), ticks, "ticks in both (same instant to the microsecond)"),
        _field("speed_max_abs_diff", pa.float64(), "rad/s", "largest |new - baseline| of Speed"),
        _field("speed_rms_diff", pa.float64(), "rad/s"), _field("speed_p99_abs_diff", pa.float64(), "rad/s"),
        _field("validity_changed", pa.int64(), ticks, "ticks valid in one run and not available in the other"),
        _field("quality_changed", pa.int64(), ticks, "ticks whose Quality changed"),
        _field("n_lock_changes", pa.int64(), "count", "lock decisions changed"),
        _field("n_fault_changes", pa.int64(), "count", "fault decisions changed"),
        _field("lock_changes", change, "s",
               "transitions in one run only: t (s, the log's time base), baseline/new state "
               "(1 locked, 0 released, -1 not available; null: not in that run)"),
        _field("fault_changes", change, "s",
               "as lock_changes, the WHEEL_DIAG FaultCode (-1 not available)")])


def comparison_rows(rows: list[dict]) -> list[dict]:
    """``comparison.json``'s rows flattened: one per log and wheel."""
    out = []
    for r in rows:
        base = {k: r.get(k) for k in ("vehicle", "recorded_at", "path", "key", "status", "error", "note",
                                      "calibrated")}
        if not r.get("wheels"):
            out.append({**base, "wheel": None})
            continue
        for w, c in r["wheels"].items():
            out.append({**base, "wheel": w, "differs": differs({w: c}), "n_lock_changes": len(c["lock_changes"]),
                        "n_fault_changes": len(c["fault_changes"]), **c})
    return out


def write_summary(out, rows: list[dict], title: str, against: str) -> None:
    """``summary.md`` (what a reviewer reads before a release), ``comparison.json`` (every number) and
    ``comparison.parquet/`` (the same per log and wheel, partitioned by vehicle and day)."""
    from .report import write_parquet
    (out / "comparison.json").write_text(json.dumps(rows, indent=1))
    write_parquet(out / "comparison.parquet", comparison_rows(rows), _comparison_schema())
    ok = [r for r in rows if r["status"] == "ok" and r.get("wheels") is not None]
    changed = [r for r in ok if differs(r["wheels"])]
    failed = [r for r in rows if r["status"] != "ok"]
    nobase = [r for r in rows if r["status"] == "ok" and r.get("wheels") is None]
    n_lock = sum(len(c["lock_changes"]) for r in ok for c in r["wheels"].values())
    n_fault = sum(len(c["fault_changes"]) for r in ok for c in r["wheels"].values())
    md = [f"# {title}", "", f"Baseline: {against}.", "",
          f"{len(rows)} logs: {len(ok)} compared, {len(changed)} with a difference, {len(nobase)} without a "
          f"baseline, {len(failed)} failed. Lock decisions changed: {n_lock}; fault decisions changed: {n_fault}.",
          ""]
    md += ["## Lock decisions changed", ""]
    locks = [(r, w, c) for r in ok for w, c in r["wheels"].items() for c in c["lock_changes"]]
    if locks:
        md += ["| vehicle | log | wheel | time s | baseline | new |", "|---|---|---|---|---|---|"]
        md += [f"| {r['vehicle']} | `{r['path']}` | {w} | {c['t']:.6f} | {_state(c['baseline'], 'lock')} | "
               f"{_state(c['new'], 'lock')} |" for r, w, c in locks]
    else:
        md.append("None.")
    md += ["", "## Fault decisions changed", ""]
    faults = [(r, w, c) for r in ok for w, c in r["wheels"].items() for c in c["fault_changes"]]
    if faults:
        md += ["| vehicle | log | wheel | time s | baseline code | new code |", "|---|---|---|---|---|---|"]
        md += [f"| {r['vehicle']} | `{r['path']}` | {w} | {c['t']:.6f} | {_state(c['baseline'], 'fault')} | "
               f"{_state(c['new'], 'fault')} |" for r, w, c in faults[:500]]
    else:
        md.append("None.")
    md += ["", "## Speed per log and wheel (ticks with a difference only)", ""]
    sp = [(r, w, c) for r in ok for w, c in r["wheels"].items()
          if c["speed_max_abs_diff"] > 0 or c["validity_changed"] or c["ticks_baseline"] != c["ticks_new"]]
    if sp:
        md += ["| vehicle | log | wheel | ticks base/new/matched | max abs rad/s | rms rad/s | validity changed |",
               "|---|---|---|---|---|---|---|"]
        md += [f"| {r['vehicle']} | `{r['path']}` | {w} | {c['ticks_baseline']}/{c['ticks_new']}/"
               f"{c['ticks_matched']} | {c['speed_max_abs_diff']:.4g} | {c['speed_rms_diff']:.4g} | "
               f"{c['validity_changed']} |" for r, w, c in sp]
    else:
        md.append("No difference in any speed output.")
    if nobase or failed:
        md += ["", "## Not compared", "", "| vehicle | log | why |", "|---|---|---|"]
        md += [f"| {r['vehicle']} | `{r['path']}` | {r.get('error') or r.get('note')} |" for r in failed + nobase]
    (out / "summary.md").write_text("\n".join(md) + "\n")
