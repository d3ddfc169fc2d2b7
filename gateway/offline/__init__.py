"""Fast offline replay: the gateway over a whole recorded log at once (numpy), same outputs as streaming.

``fast_replay_log`` is what ``can-gateway replay`` runs by default; it falls
back to the streaming path (``gateway.replay.replay_frames`` through
``GatewayCore``, the reference) for the whole log whenever the fast path cannot
guarantee the streaming path's outputs (``engine.NotEligible``: any fault,
rejected frame, unsupported option - see ``engine``'s docstring). ``info`` says
which path ran, why, and how long each stage took.

Stages: reading (``candump.read_candump`` for ``.log``, python-can's
``LogReader`` for every other format), decoding (``bitcodec``, from the DBC),
estimating (``estimators`` adapters over numpy arrays per wheel, fault and lock
logic), outputs (vectorised scheduling and encoding), writing
(``candump.format_candump`` for ``.log``, python-can's writers otherwise).
"""
from __future__ import annotations

import time
from pathlib import Path

import can

from .candump import format_candump, read_candump
from .engine import FastResult, NotEligible, run_fast
from .frames import FrameTable

__all__ = ["fast_replay_log", "read_table", "write_outputs", "run_fast", "NotEligible", "FrameTable",
           "read_candump", "FastResult"]


def read_table(path) -> FrameTable:
    """All frames of a log as a ``FrameTable``: the fast candump reader for ``.log``, python-can otherwise."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"log {p} does not exist")
    if p.suffix.lower() == ".log":
        return read_candump(p)
    reader = can.LogReader(str(p))
    try:
        return FrameTable.from_messages(reader)
    finally:
        stop = getattr(reader, "stop", None)
        if stop:
            stop()


def _channel_name(channel) -> str:
    """mirror: CanutilsLogWriter's channel text."""
    if isinstance(channel, int) or (isinstance(channel, str) and channel.isdigit()):
        return f"can{channel}"
    return channel


def write_outputs(res: FastResult, output_log, channel) -> None:
    """Write the output frames as ``replay_log`` does (every frame's channel = the input's first channel)."""
    out = Path(output_log)
    if out.suffix.lower() == ".log":
        name = _channel_name(channel)
        text = None
        if isinstance(name, str) and name.isascii() and " " not in name:
            text = format_candump(res.ts, res.arb_id, res.data, res.dlen, name, is_rx=False)
        if text is not None:
            out.write_bytes(text)
            return
    with can.Logger(str(out)) as writer:
        for i in range(len(res.ts)):
            m = can.Message(timestamp=float(res.ts[i]), arbitration_id=int(res.arb_id[i]), is_extended_id=False,
                            is_rx=False, data=bytes(res.data[i, :res.dlen[i]]), channel=channel)
            writer.on_message_received(m)


def fast_replay_log(input_log, output_log, config, calibration=None, info: dict | None = None):
    """The fast path of ``replay_log``: counters, or ``NotEligible`` (nothing written then)."""
    info = {} if info is None else info
    t0, c0_ = time.perf_counter(), time.process_time()
    tab = read_table(input_log)
    t1, c1_ = time.perf_counter(), time.process_time()
    if len(tab):
        c0 = tab.channels[int(tab.chan[0])]
        channel = c0 if c0 is not None else "can0"
    else:
        channel = None
    try:
        res = run_fast(tab, config, calibration=calibration)
    except NotEligible:
        info["stages"] = {"reading": t1 - t0}
        info["stages_cpu"] = {"reading": c1_ - c0_}
        info["frames"] = len(tab)
        raise
    t2, c2_ = time.perf_counter(), time.process_time()
    write_outputs(res, output_log, channel)
    t3, c3_ = time.perf_counter(), time.process_time()
    info.update(res.info)
    info["stages"] = {"reading": t1 - t0, **res.info["stages"], "writing": t3 - t2}
    info["stages_cpu"] = {"reading": c1_ - c0_, **res.info["stages_cpu"], "writing": c3_ - c2_}
    info["frames"] = len(tab)
    info["outputs"] = len(res.ts)
    return res.counters
