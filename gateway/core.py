"""The gateway as a pure state machine: CAN frames in, CAN frames out, no I/O.

Like can-isotp's protocol layer, ``GatewayCore`` never touches a bus or a clock. It is the compiled
engine (``gateway.engine``, one implementation of every per-frame rule), and the asyncio daemon
(``gateway.daemon``), the offline replay (``gateway.replay``) and the tests all drive it:

``on_table(frames)`` / ``on_frames(msgs)``
    a batch of received frames in arrival order (a socket drain, a log chunk): each frame is preceded by
    the quiet-bus timer rule, so any batching gives the outputs of frame-by-frame processing;
``on_message(msg)``
    one received frame (its ``timestamp`` is the arrival time), then every output due by that time;
``on_time(now)``
    the outputs whose tick passed more than ``GRACE`` ago without any frame arriving (the bus went
    quiet) - so outputs never stop, and a quiet bus is reported as stale rather than by silence.

Output ticks sit on fixed grids (``k / rate`` on the bus clock, ``tick_time``), so live and replayed
runs on the same frames give the same outputs.
"""
from __future__ import annotations

from .engine.api import Engine
from .engine.run import (DIAG_PHASE, DIAG_RATE, GRACE, LOCK_RATE, MAX_CATCH_UP, REF_TIMEOUT, STATUS_RATE,
                         first_tick, frame_bits, tick_time, to_microseconds)

__all__ = ["GatewayCore", "GRACE", "LOCK_RATE", "DIAG_RATE", "STATUS_RATE", "DIAG_PHASE", "REF_TIMEOUT",
           "MAX_CATCH_UP", "tick_time", "first_tick", "to_microseconds", "frame_bits"]


class GatewayCore(Engine):
    """The whole gateway for one configuration: ``GatewayCore(config, db=None, calibration=None)``."""
