"""Small state files written so that a power cut never leaves half of one (the learned calibration's).

``write_atomic`` writes the new text to a temporary file beside the target (always the same name,
``.<name>.tmp``: a crash leaves at most one), fsyncs it and renames it over the target; ``fsync_dir``
then makes the renames themselves durable. Whatever instant the process dies at - inside the write,
before the fsync, between two files' renames - each target file is its old text or its new one, whole;
the reader (``read_json``) sees nothing else, and ``discard_unfinished`` removes the temporary a death
left behind. No numba, no numpy: the power-cut test kills processes that import only this module.
"""
from __future__ import annotations

import json
import os
from pathlib import Path


def temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp")


def write_atomic(path: str | Path, text: str) -> None:
    """``text`` into ``path``: the old file or the new one, whole, whatever happens (OSError on failure, the
    temporary removed; the old file untouched)."""
    path = Path(path)
    tmp = temporary(path)
    data = text.encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def fsync_dir(directory: str | Path) -> None:
    """Make the renames in ``directory`` durable (a power cut after it keeps them); errors ignored."""
    try:
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def discard_unfinished(directory: str | Path, pattern: str = ".*.tmp") -> list[Path]:
    """Remove the temporaries of saves that never finished (a kill, a power cut); returns them."""
    gone = []
    for p in sorted(Path(directory).glob(pattern)):
        try:
            p.unlink()
            gone.append(p)
        except OSError:
            pass
    return gone


def read_json(path: str | Path) -> dict:
    """The document in ``path``; ValueError for a file that is not one whole JSON object."""
    doc = json.loads(Path(path).read_text())
    if not isinstance(doc, dict):
        raise ValueError("not a JSON object")
    return doc
