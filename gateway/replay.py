"""Offline replay: the daemon's pipeline over a recorded log, as fast as possible.

Frames are fed to the same ``GatewayCore`` in log order, with the same timer
rule as the daemon (``on_time`` before each frame), so the outputs are those
the daemon would have sent, stamped when it would have sent them.
"""
from __future__ import annotations

from pathlib import Path

import can

from .config import GatewayConfig
from .core import GatewayCore


def read_log(path: str | Path):
    """Frames of any log format python-can reads (chosen by suffix: .log, .asc, .blf, .csv, .trc, .mf4 ...)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    return can.LogReader(str(p))


def replay_frames(core: GatewayCore, frames, sink) -> None:
    """Feed frames (time-ordered) through the core; every output frame goes to ``sink(msg)``."""
    for msg in frames:
        for out in core.on_time(msg.timestamp):
            sink(out)
        for out in core.on_message(msg):
            sink(out)


def replay_log(input_log, output_log, config: GatewayConfig, calibration=None) -> dict:
    """Replay ``input_log`` and write only the gateway's output frames to ``output_log``. Returns the counters."""
    core = GatewayCore(config, calibration=calibration)
    channel = None
    with can.Logger(str(output_log)) as writer:
        def sink(m):
            m.channel = channel
            writer.on_message_received(m)
        reader = read_log(input_log)
        try:
            def frames():
                nonlocal channel
                for m in reader:
                    if channel is None:
                        channel = m.channel if m.channel is not None else "can0"
                    yield m
            replay_frames(core, frames(), sink)
        finally:
            stop = getattr(reader, "stop", None)
            if stop:
                stop()
    return core.counters()
