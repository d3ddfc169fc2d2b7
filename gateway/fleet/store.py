"""Per-log results on disk: one JSON file per log, written atomically when the log finishes.

``OUT/results/<vehicle>/<sha256[:16]>-<version>[-<config>].json``: a file exists only complete (written to a
temporary name in the same directory, then ``os.replace``), so an interrupted run leaves finished logs and
nothing half-written, and a rerun skips every key it finds. Arrays (replay outputs) go to a ``.npz`` beside it,
written before the JSON that marks the log done.
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import secrets
from pathlib import Path

import numpy as np


def safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name) or "_"


def result_key(sha: str, version: str, config_hash: str | None = None) -> str:
    return f"{sha[:16]}-{safe(version)}" + (f"-{config_hash[:8]}" if config_hash else "")


def _create_exclusive(parent: Path, prefix: str, suffix: str) -> tuple[int, str]:
    """A new file of a unique name in ``parent``, opened for writing, with the mode the umask gives (0666 less
    the umask, as ``open`` does; ``tempfile.mkstemp`` would make it 0600 whatever the umask, and colleagues on a
    shared disk could not read the results)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_BINARY", 0)
    while True:
        tmp = str(parent / f"{prefix}{secrets.token_hex(8)}{suffix}")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue


def make_unique_dir(parent: Path, prefix: str) -> Path:
    """A new directory of a unique name in ``parent`` with the mode the umask gives (``tempfile.mkdtemp``
    makes it 0700 whatever the umask)."""
    while True:
        d = parent / f"{prefix}{secrets.token_hex(8)}"
        try:
            d.mkdir(mode=0o777)
            return d
        except FileExistsError:
            continue


def atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_exclusive(path.parent, ".tmp-", ".part")   # never matches *.json
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        _unlink_quietly(tmp)
        raise


def _unlink_quietly(p) -> None:
    try:
        os.unlink(p)
    except OSError:
        pass


def _clean(x):
    """JSON with NaN as null (strict JSON readers refuse NaN)."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


class ResultStore:
    def __init__(self, out_dir: str | Path):
        self.root = Path(out_dir)
        self.dir = self.root / "results"

    def path(self, vehicle: str, key: str) -> Path:
        return self.dir / safe(vehicle) / f"{key}.json"

    def write(self, vehicle: str, key: str, result: dict, arrays: dict | None = None) -> Path:
        p = self.path(vehicle, key)
        if arrays:
            buf = io.BytesIO()
            np.savez_compressed(buf, **{k.replace("/", "__"): v for k, v in arrays.items()})
            atomic_write(p.with_suffix(".npz"), buf.getvalue())
        atomic_write(p, json.dumps(_clean(result)).encode())
        return p

    def arrays(self, vehicle: str, key: str) -> dict[str, np.ndarray]:
        p = self.path(vehicle, key).with_suffix(".npz")
        if not p.exists():
            return {}
        with np.load(p) as z:
            return {k.replace("__", "/"): z[k] for k in z.files}

    def all(self):
        """Every finished result: (path of the file, result dict)."""
        if not self.dir.exists():
            return
        for p in sorted(self.dir.glob("*/*.json")):
            try:
                yield p, json.loads(p.read_text())
            except (OSError, ValueError):
                continue      # not ours or unreadable: the log will simply be redone
