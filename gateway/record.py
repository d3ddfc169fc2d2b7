"""``--record DIR``: every frame received and sent, to rotating log files (python-can's SizedRotatingLogger).

Files are candump ``-L`` text (``.log``; received frames marked R, sent ones T),
so any python-can reader and can-utils read them. The writer is flushed after
every batch the daemon handles, so after SIGTERM, SIGINT *or* a kill the files
hold every frame up to the last one processed, as whole lines.
"""
from __future__ import annotations

from pathlib import Path

import can

DEFAULT_MAX_BYTES = 64 * 1024 * 1024


class Recorder:
    def __init__(self, directory: str | Path, channel: str = "can0", max_bytes: int = DEFAULT_MAX_BYTES,
                 suffix: str = ".log"):
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--record {directory}: cannot create the directory: {exc.strerror}") from None
        self.channel = channel
        self.logger = can.SizedRotatingLogger(base_filename=str(self.directory / f"{channel}{suffix}"),
                                              max_bytes=max_bytes)
        self.frames = 0
        self._dirty = False

    def __call__(self, msg: can.Message) -> None:
        if msg.channel is None:
            msg.channel = self.channel
        self.logger.on_message_received(msg)
        self.frames += 1
        self._dirty = True

    def flush(self) -> None:
        if self._dirty:
            f = getattr(self.logger.writer, "file", None)
            if f is not None:
                f.flush()
            self._dirty = False

    def close(self) -> None:
        self.flush()
        self.logger.stop()

    def files(self) -> list[Path]:
        return sorted(self.directory.glob(f"{self.channel}*"))
