"""Offline replay: the daemon's engine over a recorded log, as fast as it goes.

The log is read into columns (``gateway.offline.read_tables``: the fast candump reader for ``.log``, in
pieces parsed by a reader thread while the engine works on the previous one; python-can's readers
otherwise) and fed to the very engine the daemon runs (``GatewayCore``), in
chunks: every frame preceded by the daemon's quiet-bus timer rule, so the outputs are those the daemon
would have sent, stamped when it would have sent them. The chunk size changes nothing but speed (the
engine's chunk invariance, tested); ``chunk=1`` is the frame-by-frame drive of a live daemon.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from .config import GatewayConfig
from .core import GatewayCore
from .offline import read_tables, write_outputs
from .offline.frames import LogFormatError, expected_format, read_messages

CHUNK = 65536   # frames per engine call: large enough that the call costs nothing, small enough for the cache

log = logging.getLogger("gateway.replay")


def read_log(path: str | Path):
    """Frames of any log format python-can reads (chosen by suffix: .log, .asc, .blf, .csv, .trc, .mf4 ...);
    an unreadable file raises ``LogFormatError`` naming the file, the line and what was expected."""
    return read_messages(path)


def replay_frames(core: GatewayCore, frames, sink) -> None:
    """Feed frames (time-ordered) through the core; every output frame goes to ``sink(msg)``."""
    for msg in frames:
        for out in core.on_frames((msg,)):
            sink(out)


def replay_log(input_log, output_log, config: GatewayConfig, calibration=None, *, chunk: int = CHUNK,
               info: dict | None = None, allow_empty: bool = False, learning: bool = True) -> dict:
    """Replay ``input_log`` and write only the gateway's output frames to ``output_log``. Returns the counters.

    ``learning``: the online Sin-Cos calibration, on as in the daemon (False: ``--no-learning``, the offline
    calibration's effect alone). ``chunk`` frames go to the engine per call (1: frame by frame, as a daemon woken per frame would);
    ``info`` (a dict) receives the frame counts and the time of each stage. A log without one usable gateway
    input frame raises ``NoGatewayInput`` (and leaves no output) unless ``allow_empty``."""
    info = {} if info is None else info
    if int(chunk) < 1:
        raise ValueError(f"chunk must be >= 1 frame, got {chunk!r}")
    t0 = time.perf_counter()
    tables = read_tables(input_log)          # pieces, parsed by a reader thread while the engine works
    first = next(tables, None)
    t1 = time.perf_counter()
    core = GatewayCore(config, calibration=calibration)
    core.set_learning(learning)
    t2 = time.perf_counter()
    parts, frames, channel, waited, engine_s = [], 0, None, 0.0, 0.0
    tab = first
    while tab is not None:
        if channel is None and len(tab):
            c0 = tab.channels[int(tab.chan[0])]
            channel = c0 if c0 is not None else "can0"
        e0 = time.perf_counter()
        # the engine's chunk invariance: a piece boundary is one more chunk boundary, the outputs are the same
        parts += [core.process_table(tab.take(slice(k, k + chunk))) for k in range(0, len(tab), int(chunk))]
        frames += len(tab)
        e1 = time.perf_counter()
        tab = next(tables, None)
        engine_s, waited = engine_s + e1 - e0, waited + time.perf_counter() - e1
    t3 = time.perf_counter()
    ts, ids, data = _concat(parts)
    lengths = core.output_lengths(ids)
    counters = _usable(core.counters(), input_log, output_log, allow_empty)
    write_outputs(ts, ids, data, lengths, output_log, channel or "can0")
    t4 = time.perf_counter()
    # "reading": the time the engine waited for the reader (the first piece, then what it did not hide)
    info.update(path="engine", chunk=int(chunk), frames=frames, outputs=len(ts),
                stages={"reading": t1 - t0 + waited, "engine_setup": t2 - t1, "engine": engine_s,
                        "writing": t4 - t3})
    return counters


def _concat(parts):
    import numpy as np
    parts = [p for p in parts if len(p[0])]
    if not parts:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 8), np.uint8)
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))


class NoGatewayInput(LogFormatError):
    """The log holds no frame the gateway can use: its outputs would all be "not available"."""


def _usable(counters: dict, input_log, output_log, allow_empty: bool) -> dict:
    if counters["accepted"] or allow_empty:
        return counters
    Path(output_log).unlink(missing_ok=True)
    if not counters["received"]:
        raise NoGatewayInput(f"{input_log}: no CAN frame in it; expected {expected_format(input_log)} "
                             "(--allow-empty replays it anyway)")
    rejected = ", ".join(f"{k} {v}" for k, v in counters["rejected"].items() if v)
    raise NoGatewayInput(f"{input_log}: none of its {counters['received']} frames is a usable gateway input "
                         "(SINCOS_<W>, ENC_<W>, VEHICLE_REF of the DBC)" + (f"; rejected: {rejected}" if rejected else "")
                         + "; a foreign vehicle log needs 'analyze --map' (--allow-empty replays it anyway)")
