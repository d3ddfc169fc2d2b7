"""Offline replay: the daemon's pipeline over a recorded log, as fast as possible.

Two paths give the same output frames:

* the **streaming path** (``replay_frames``, the reference and the fallback):
  frames are fed to the same ``GatewayCore`` in log order, with the same timer
  rule as the daemon (``on_time`` before each frame), so the outputs are those
  the daemon would have sent, stamped when it would have sent them;
* the **fast path** (``gateway.offline``, the default of ``replay_log``): the
  whole log at once with numpy. It runs only where it can guarantee the
  streaming path's outputs (a healthy log: no fault, nothing rejected, options
  it supports) and otherwise falls back to the streaming path for the whole
  log. ``info["path"]`` says which ran, ``info["fallback_reason"]`` why.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import can

from .config import GatewayConfig
from .core import GatewayCore

log = logging.getLogger("gateway.replay")


def read_log(path: str | Path):
    """Frames of any log format python-can reads (chosen by suffix: .log, .asc, .blf, .csv, .trc, .mf4 ...)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    return can.LogReader(str(p))


def replay_frames(core: GatewayCore, frames, sink) -> None:
    """Feed frames (time-ordered) through the core; every output frame goes to ``sink(msg)``."""
    for msg in frames:
        for out in core.on_frames((msg,)):
            sink(out)


def replay_log(input_log, output_log, config: GatewayConfig, calibration=None, *, streaming: bool = False,
               info: dict | None = None) -> dict:
    """Replay ``input_log`` and write only the gateway's output frames to ``output_log``. Returns the counters.

    ``streaming=True`` forces the streaming path; ``info`` (a dict) receives which path ran and why."""
    info = {} if info is None else info
    if not streaming:
        from .offline import NotEligible, fast_replay_log
        try:
            counters = fast_replay_log(input_log, output_log, config, calibration=calibration, info=info)
            info["path"] = "fast"
            info["fallback_reason"] = None
            return counters
        except NotEligible as exc:
            info["fallback_reason"] = str(exc)
            log.info("fast replay not applicable (%s): streaming path", exc)
        except FileNotFoundError:
            raise
        except Exception as exc:   # a defect of the fast path must never cost a result: the reference runs
            info["fallback_reason"] = f"fast path failed: {type(exc).__name__}: {exc}"
            log.warning("fast replay failed (%s: %s); streaming path used", type(exc).__name__, exc)
    else:
        info["fallback_reason"] = "streaming path requested"
    info["path"] = "streaming"
    t0 = time.perf_counter()
    counters = replay_log_streaming(input_log, output_log, config, calibration=calibration)
    info["streaming_s"] = time.perf_counter() - t0
    return counters


def replay_log_streaming(input_log, output_log, config: GatewayConfig, calibration=None) -> dict:
    """The streaming path: python-can's reader, ``replay_frames`` through ``GatewayCore``, python-can's writer."""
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
