"""``--record DIR``: every frame received and sent, to rotating log files (python-can's SizedRotatingLogger).

Files are candump ``-L`` text (``.log``; received frames marked R, sent ones T),
so any python-can reader and can-utils read them. The writer is flushed after
every batch the daemon handles, so after SIGTERM, SIGINT *or* a kill the files
hold every frame up to the last one processed, as whole lines.

A write that fails (disk full, a read-only remount, an I/O error) never stops the gateway: the recorder
closes the file, cuts it back to its last whole line (so every closed file reads), moves it aside under a
rotation name, says so in the log and in ``GATEWAY_STATUS.RecordingFailing`` (``failing``), drops frames
(counted) and tries again every ``RETRY_S`` with a new file; the first write that goes through ends the
episode ("recording resumed"). Nothing here is a gateway rule: it only moves frames to a disk.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import can

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
RETRY_S = 1.0      # s between attempts to write again while the recording is failing

log = logging.getLogger("gateway.record")


def cut_to_whole_lines(path: Path) -> int:
    """Truncate ``path`` after its last newline (a line half written when the disk filled); returns its size."""
    with open(path, "r+b") as f:
        size = f.seek(0, os.SEEK_END)
        pos = size
        while pos > 0:
            step = min(4096, pos)
            f.seek(pos - step)
            chunk = f.read(step)
            k = chunk.rfind(b"\n")
            if k >= 0:
                pos = pos - step + k + 1
                break
            pos -= step
        if pos != size:
            f.truncate(pos)
        return pos


class Recorder:
    def __init__(self, directory: str | Path, channel: str = "can0", max_bytes: int = DEFAULT_MAX_BYTES,
                 suffix: str = ".log", clock=time.monotonic):
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--record {directory}: cannot create the directory: {exc.strerror}") from None
        self.channel = channel
        self.clock = clock
        self.base = self.directory / f"{channel}{suffix}"
        self.logger = can.SizedRotatingLogger(base_filename=str(self.base), max_bytes=max_bytes)
        self.frames = 0
        self.dropped = 0          # frames not recorded because writing failed
        self.failures = 0         # episodes of failing
        self.failing = False      # GATEWAY_STATUS.RecordingFailing: from the first failed write to the first good flush
        self._open = True         # a writer to write to (False while waiting RETRY_S)
        self._pending = 0         # frames written since the last good flush
        self._good_size = 0       # bytes of the current file at the last good flush
        self._retry_at = 0.0
        self._dirty = False

    # ------------------------------------------------------------ writing
    def __call__(self, msg: can.Message) -> None:
        if not self._open and not self._resume():
            self.dropped += 1
            return
        if msg.channel is None:
            msg.channel = self.channel
        try:
            self.logger.on_message_received(msg)
        except OSError as exc:
            self._fail(exc)
            self.dropped += 1
            return
        self.frames += 1
        self._pending += 1
        self._dirty = True

    def flush(self) -> None:
        if not self._open:
            self._resume()
            return
        if self._dirty:
            f = getattr(self.logger.writer, "file", None)
            try:
                if f is not None:
                    f.flush()
            except OSError as exc:
                self._fail(exc)
                return
            self._dirty = False
            self._pending = 0
            try:
                self._good_size = os.fstat(f.fileno()).st_size if f is not None else 0
            except (OSError, ValueError):
                pass
            if self.failing:
                self.failing = False
                log.warning("recording resumed in %s; %d frames were not recorded while it failed", self.base,
                            self.dropped)

    def close(self) -> None:
        if not self._open:
            return
        try:
            self.flush()
            self.logger.stop()
        except OSError as exc:
            self._fail(exc)

    def files(self) -> list[Path]:
        return sorted(self.directory.glob(f"{self.channel}*"))

    # ------------------------------------------------------------ failing and resuming
    def _fail(self, exc: OSError) -> None:
        """Close the file quietly, cut it to whole lines, move it aside; drop frames until RETRY_S has passed."""
        pending = self._pending
        self._open = False
        try:
            self.logger.writer.stop()          # flushes what it can; the file is closed even when that fails
        except (OSError, ValueError):
            f = getattr(self.logger.writer, "file", None)
            try:
                if f is not None:
                    f.close()
            except (OSError, ValueError):
                pass
        survived = self._set_aside(self._good_size)
        lost_buffer = max(0, pending - survived)
        self.frames -= lost_buffer             # written to a buffer that never reached the disk whole
        self.dropped += lost_buffer
        self._pending = 0
        self._good_size = 0
        self._dirty = False
        self._retry_at = self.clock() + RETRY_S
        if not self.failing:
            self.failing = True
            self.failures += 1
            log.error("recording failing: cannot write %s (%s); the gateway keeps running, frames are not "
                      "recorded until it can write again (GATEWAY_STATUS.RecordingFailing = 1)%s", self.base,
                      exc.strerror or exc,
                      f"; {lost_buffer} frames buffered since the last flush are lost" if lost_buffer else "")

    def _set_aside(self, good_size: int = 0) -> int:
        """The base file as a closed, readable file under a rotation name (an empty one is removed); returns
        the whole lines it holds beyond ``good_size`` (frames of a failed flush that reached the disk)."""
        survived = 0
        try:
            if not self.base.exists():
                return 0
            size = cut_to_whole_lines(self.base)
            if 0 <= good_size < size:
                with open(self.base, "rb") as f:
                    f.seek(good_size)
                    survived = f.read(size - good_size).count(b"\n")
            if size == 0:
                self.base.unlink()
                return 0
            self.logger.rollover_count += 1
            os.replace(self.base, self.logger.rotation_filename(self.logger._default_name()))
        except OSError as exc:
            log.warning("recording: could not set %s aside (%s)", self.base, exc.strerror or exc)
        return survived

    def _resume(self) -> bool:
        """Try a new file once RETRY_S has passed; True when recording goes on."""
        now = self.clock()
        if now < self._retry_at:
            return False
        self._retry_at = now + RETRY_S
        if self.base.exists():
            self._set_aside()                  # never truncate a file that holds frames
            if self.base.exists():
                return False
        try:
            writer = self.logger._get_new_writer(str(self.base))
        except OSError:
            return False
        self.logger._writer = writer
        self._open = True                      # still failing until a flush goes through
        return True
