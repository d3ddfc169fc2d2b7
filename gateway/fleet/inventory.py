"""Which logs a fleet run covers, and which vehicle and day each belongs to.

Either a manifest CSV (columns ``path``, ``vehicle``, ``recorded_at``, any further free columns; a relative
``path`` is relative to the manifest's directory) or, without one, the directory layout
``VEHICLE/YYYY-MM-DD/*.log`` (any suffix python-can reads, each also ``.gz`` as ``replay`` reads them). Paths may
be fsspec URLs (``s3://...``) that every worker can open. A log outside the layout (``VEHICLE/misc/x.log``) is
not the end of a run: its entry carries the reason (``problem``) and becomes a failed row of the tables.
"""
from __future__ import annotations

import csv
import datetime as dt
import glob
import os
from dataclasses import dataclass, field
from pathlib import Path

LOG_SUFFIXES = (".log", ".blf", ".asc", ".mf4", ".csv", ".trc")
COMPRESSED = ".gz"          # any of them gzip-compressed (x.log.gz), read as replay and analyze read it


class FleetError(ValueError):
    """A user error in a fleet command's input (path, manifest, option): one line, exit code 2."""


@dataclass(frozen=True)
class LogEntry:
    path: str                  # absolute local path or fsspec URL, as the workers open it
    vehicle: str
    recorded_at: str | None    # ISO date or date-time (None: not known, ``problem`` says why)
    extra: dict = field(default_factory=dict, hash=False, compare=False)
    source: str = field(default="layout", compare=False)      # "layout" or "manifest": who said vehicle and time
    problem: str | None = field(default=None, compare=False)  # why it cannot be run (a failed row, not a task)

    @property
    def day(self) -> str | None:
        return self.recorded_at[:10] if self.recorded_at else None


def is_url(path: str) -> bool:
    return "://" in path and not path.startswith("file://")


def _is_log(name: str) -> bool:
    n = name.lower()
    n = n[: -len(COMPRESSED)] if n.endswith(COMPRESSED) else n
    return n.endswith(LOG_SUFFIXES)


def expand(patterns) -> list[str]:
    """Files named by paths, directories (searched recursively) or glob patterns; each pattern must match."""
    out = []
    for pat in patterns:
        if is_url(pat):
            import fsspec
            fs, _, paths = fsspec.get_fs_token_paths(pat)
            found = sorted(fs.unstrip_protocol(p) for p in paths if _is_log(p))
        elif any(c in pat for c in "*?["):
            found = sorted(str(Path(p).resolve()) for p in glob.glob(pat, recursive=True)
                           if os.path.isfile(p) and _is_log(p))
        elif os.path.isdir(pat):
            found = sorted(str(p.resolve()) for p in Path(pat).rglob("*") if p.is_file() and _is_log(p.name))
        elif os.path.isfile(pat):
            found = [str(Path(pat).resolve())]
        else:
            raise FleetError(f"{pat}: no such file or directory")
        if not found:
            raise FleetError(f"{pat}: matches no log file ({', '.join(LOG_SUFFIXES)}, each also {COMPRESSED})")
        out += found
    return list(dict.fromkeys(out))


def _iso(value: str, where: str) -> str:
    try:
        return (dt.datetime.fromisoformat(value.strip()).isoformat() if "T" in value or " " in value.strip()
                else dt.date.fromisoformat(value.strip()).isoformat())
    except ValueError:
        raise FleetError(f"{where}: recorded_at {value!r} is not an ISO date (YYYY-MM-DD[THH:MM:SS])") from None


def _layout_problem(p: str) -> str | None:
    parts = p.rstrip("/").split("/")
    if len(parts) < 3:
        return "cannot tell vehicle and day; give --manifest FILE or use the layout VEHICLE/YYYY-MM-DD/FILE"
    try:
        dt.date.fromisoformat(parts[-2])
    except ValueError:
        return (f"directory {parts[-2]!r} is not a day YYYY-MM-DD; give --manifest FILE or use the layout "
                f"VEHICLE/YYYY-MM-DD/FILE")
    return None


def from_layout(paths) -> list[LogEntry]:
    """VEHICLE/YYYY-MM-DD/FILE: the vehicle is the grandparent directory, the day the parent.

    A file outside the layout (``VEHICLE/misc/x.log``) is an entry with its ``problem`` (vehicle: its
    grandparent directory as the layout would read it, no time), reported as a failed row while the others
    run; only when no file at all is in the layout is it a user error (``FleetError``)."""
    entries = []
    for p in paths:
        why = _layout_problem(p)
        if why is None:
            parts = p.rstrip("/").split("/")
            entries.append(LogEntry(p, parts[-3], parts[-2]))
        else:
            parts = p.rstrip("/").split("/")
            vehicle = parts[-3] if len(parts) >= 3 and parts[-3] else "(unknown)"
            entries.append(LogEntry(p, vehicle, None, problem=f"not in the layout: {why}"))
    bad = [e for e in entries if e.problem]
    if bad and len(bad) == len(entries):
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise FleetError(f"{bad[0].path}: {_layout_problem(bad[0].path)}{more}")
    return entries


def from_manifest(manifest: str, patterns=()) -> list[LogEntry]:
    """The manifest's logs; with patterns, only those among the files they name."""
    base = Path(manifest).resolve().parent
    try:
        with open(manifest, newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise FleetError(f"manifest {manifest}: cannot read: {exc.strerror}") from None
    need = {"path", "vehicle", "recorded_at"}
    if not rows or not need <= set(rows[0]):
        raise FleetError(f"manifest {manifest}: needs the columns path, vehicle, recorded_at "
                         f"(found {', '.join(rows[0]) if rows else 'no rows'})")
    entries = []
    for n, row in enumerate(rows, start=2):
        where = f"manifest {manifest} line {n}"
        path = (row["path"] or "").strip()
        if not path or not (row["vehicle"] or "").strip():
            raise FleetError(f"{where}: empty path or vehicle")
        if not is_url(path):
            path = str((base / path).resolve())
            if not os.path.isfile(path):
                raise FleetError(f"{where}: {row['path']}: no such file")
        extra = {k: v for k, v in row.items() if k not in need and k is not None}
        entries.append(LogEntry(path, row["vehicle"].strip(), _iso(row["recorded_at"], where), extra,
                                source="manifest"))
    if patterns:
        wanted = set(expand(patterns))
        missing = wanted - {e.path for e in entries}
        if missing:
            raise FleetError(f"{sorted(missing)[0]}: not in manifest {manifest}")
        entries = [e for e in entries if e.path in wanted]
    return entries


def inventory(patterns, manifest: str | None = None) -> list[LogEntry]:
    if manifest:
        return from_manifest(manifest, patterns)
    if not patterns:
        raise FleetError("give PATH_OR_GLOB... (layout VEHICLE/YYYY-MM-DD/FILE) or --manifest FILE")
    return from_layout(expand(patterns))
