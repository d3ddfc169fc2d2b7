"""The ICD's constants, the DBC loader and the typed frames of the gateway's inputs.

The decoding and encoding rules themselves live once, compiled, in ``gateway.engine.decode`` (classify,
bit-decode from tables cantools derives from the DBC, unwrap the 8-bit Sin-Cos counter, the 16-bit edge
count and the 24-bit 1 MHz times into monotonic integers, reject by reason) and ``gateway.engine.encode``
(saturation, NotAvailable, Quality, rolling counters). ``InputDecoder`` and ``OutputEncoder`` are those
stages' Python faces (``engine.decode.Decoder``, ``engine.encode.Encoder``) for tests and tools.

Bad input never raises: ``InputDecoder.decode`` returns a ``Rejected`` with a reason, and
``InputDecoder.rejected`` counts every reason.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cantools

WHEELS = ("FL", "FR", "RL", "RR")
INPUT_ID_BASE, INPUT_ID_MASK = 0x080, 0x7F0   # one acceptance filter admits every input (see the DBC)
SINCOS_RATE = 1000.0                          # Hz, nominal ECU sample rate

QUALITY_VALID, QUALITY_DEGRADED, QUALITY_INVALID, QUALITY_INITIALISING = 0, 1, 2, 3


def default_dbc_path() -> Path:
    here = Path(__file__).resolve().parent
    for p in (here.parent / "dbc" / "wheel_gateway.dbc", here / "data" / "wheel_gateway.dbc"):
        if p.exists():
            return p
    raise FileNotFoundError("wheel_gateway.dbc not found next to the package")


def load_dbc(path: str | Path | None = None) -> cantools.database.can.Database:
    try:
        return cantools.database.load_file(str(path or default_dbc_path()), strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise ValueError(f"cannot load DBC {path}: {exc}") from exc


# ---------------------------------------------------------------- typed inputs
@dataclass(slots=True)
class SinCosFrame:
    wheel: str
    t: float          # arrival time on the bus clock, s
    index: int        # unwrapped ECU sample index of sample 0 (sample 1 is index + 1)
    sin0: float
    cos0: float
    sin1: float
    cos1: float
    status: int       # bit 0 ADC over-range, bit 1 supply fault
    gap: int = 0      # samples missing since the previous accepted frame of this wheel
    resync: bool = False  # the ECU's counter jumped back (restart): a new epoch, history is void


@dataclass(slots=True)
class EncoderFrame:
    wheel: str
    t: float
    edge_count: int          # unwrapped edges since power-up
    last_edge_time: float    # ECU time of the newest edge, s (unwrapped)
    frame_time: float        # ECU time at which the frame was latched, s (unwrapped)
    gap: int = 0             # frames missing since the previous accepted frame (from FrameTime)
    resync: bool = False     # the ECU's clock jumped back (restart): a new epoch, history is void


@dataclass(slots=True)
class RefSpeedFrame:
    t: float
    speed: float | None      # m/s, None = not available
    counter: int


@dataclass(slots=True)
class Rejected:
    reason: str
    wheel: str | None = None


#: consecutive frames of one ECU that look older than the last accepted one before the gateway
#: concludes the ECU restarted (its counters jumped back) and starts a new epoch instead of
#: rejecting that wheel for ever; a single late frame is still just "reordered"
RESYNC_AFTER = 3
#: silence after which a stream is taken up afresh: beyond it the 8-bit Sin-Cos counter (256 ms)
#: cannot tell how many frames were missed, and an ECU that was quiet (unplugged, restarted) has not
#: "lost" frames on the bus; the wheel goes stale meanwhile, and that is what gets reported
SILENCE_RESYNC = 0.1


def __getattr__(name):
    # the compiled stages under their historical names (imported on use: they import this module)
    if name == "InputDecoder":
        from .engine.decode import Decoder
        return Decoder
    if name == "OutputEncoder":
        from .engine.encode import Encoder
        return Encoder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
