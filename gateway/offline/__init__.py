"""Recorded logs as columns: the fast candump reader and writer, and python-can for every other format.

``read_table`` gives a whole log as a ``FrameTable`` (``candump.read_candump`` for ``.log``, python-can's
``LogReader`` for every other format, errors naming the file and line); ``write_outputs`` writes output
frames (``candump.format_candump`` for ``.log``, python-can's writers otherwise). The gateway itself runs
in ``gateway.engine``, the same for a log as for a live bus.
"""
from __future__ import annotations

from pathlib import Path

import can

from .candump import format_candump, read_candump
from .frames import FrameTable, read_messages

__all__ = ["read_table", "write_outputs", "FrameTable", "read_candump"]


def read_table(path) -> FrameTable:
    """All frames of a log as a ``FrameTable``: the fast candump reader for ``.log``, python-can otherwise."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    if p.suffix.lower() == ".log":
        return read_candump(p)
    return FrameTable.from_messages(read_messages(p))   # errors name the file and line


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
