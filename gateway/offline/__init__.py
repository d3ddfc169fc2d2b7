"""Recorded logs as columns: the fast candump reader and writer, and python-can for every other format.

``read_table`` gives a whole log as a ``FrameTable`` (``candump.read_candump`` for ``.log``, python-can's
``LogReader`` for every other format, errors naming the file and line); ``write_outputs`` writes output
frames (``candump.format_candump`` for ``.log``, python-can's writers otherwise). The gateway itself runs
in ``gateway.engine``, the same for a log as for a live bus.
"""
from __future__ import annotations

import queue
import threading
from pathlib import Path

import can

from .candump import format_candump, iter_candump, read_candump
from .frames import FrameTable, read_messages

__all__ = ["read_table", "read_tables", "write_outputs", "FrameTable", "read_candump"]


def read_table(path) -> FrameTable:
    """All frames of a log as a ``FrameTable``: the fast candump reader for ``.log``, python-can otherwise."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    if p.suffix.lower() == ".log":
        return read_candump(p)
    return FrameTable.from_messages(read_messages(p))   # errors name the file and line


def read_tables(path, read_ahead: int = 2, lines: int = 262_144):
    """A log's frames as consecutive ``FrameTable``s in file order (a ``.log`` in pieces of ``lines`` lines,
    any other format as one), parsed by a reader thread up to ``read_ahead`` pieces ahead of the consumer:
    the candump parser's numpy passes and a compiled engine both release the GIL, so on two cores reading
    hides behind the engine. The reader's errors (``LogFormatError`` naming the file and line, ...) are
    raised here, at the piece where they occur."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    if p.suffix.lower() != ".log":
        yield read_table(p)
        return
    pieces: queue.Queue = queue.Queue(maxsize=max(1, read_ahead))
    stop = threading.Event()
    done = object()

    def offer(item) -> bool:
        """Queue ``item`` for the consumer; False once the consumer has gone (stopped early)."""
        while not stop.is_set():
            try:
                pieces.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def reader():
        try:
            for tab in iter_candump(p, lines=lines):
                if not offer(tab):
                    return
            offer(done)
        except BaseException as exc:   # handed to the consumer, raised there
            offer(exc)

    thread = threading.Thread(target=reader, name="log-reader", daemon=True)
    thread.start()
    try:
        while (item := pieces.get()) is not done:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def _channel_name(channel) -> str:
    """The channel text python-can's candump writer (CanutilsLogWriter) puts on each line."""
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{channel}"
    return channel


def write_outputs(ts, arb_id, data, dlen, output_log, channel) -> None:
    """Write output frames (columns) to ``output_log``, every frame on ``channel`` (the input's first)."""
    out = Path(output_log)
    if out.suffix.lower() == ".log":
        name = _channel_name(channel)
        text = None
        if isinstance(name, str) and name.isascii() and " " not in name:
            text = format_candump(ts, arb_id, data, dlen, name, is_rx=False)   # None: python-can must write it
        if text is not None:
            out.write_bytes(text)
            return
    with can.Logger(str(out)) as writer:
        for i in range(len(ts)):
            m = can.Message(timestamp=float(ts[i]), arbitration_id=int(arb_id[i]), is_extended_id=False,
                            is_rx=False, data=bytes(data[i, :dlen[i]]), channel=channel)
            writer.on_message_received(m)
