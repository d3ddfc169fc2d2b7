"""Frames <-> typed per-wheel samples, over cantools and the project DBC.

This is the only place that knows bit layouts (cantools does the packing) and
the only place that handles wrap-around: the SINCOS sample counter (8 bit), the
ENC edge count (16 bit) and the ENC 1 MHz timestamps (24 bit) are unwrapped
here into monotonic integers, so nothing downstream ever sees a modulus.

Bad input never raises: ``InputDecoder.decode`` returns a ``Rejected`` with a
reason, and ``InputDecoder.rejected`` counts every reason.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import can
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


def nearest_congruent(raw: int, modulus: int, expected: float) -> int:
    """The integer congruent to ``raw`` modulo ``modulus`` that is nearest to ``expected``."""
    return raw + modulus * round((expected - raw) / modulus)


#: consecutive frames of one ECU that look older than the last accepted one before the gateway
#: concludes the ECU restarted (its counters jumped back) and starts a new epoch instead of
#: rejecting that wheel for ever; a single late frame is still just "reordered"
RESYNC_AFTER = 3
#: silence after which a stream is taken up afresh: beyond it the 8-bit Sin-Cos counter (256 ms)
#: cannot tell how many frames were missed, and an ECU that was quiet (unplugged, restarted) has not
#: "lost" frames on the bus; the wheel goes stale meanwhile, and that is what gets reported
SILENCE_RESYNC = 0.1


class _SinCosUnwrap:
    __slots__ = ("index", "t", "backwards")

    def __init__(self):
        self.index = None
        self.t = None
        self.backwards = 0


class _EncUnwrap:
    __slots__ = ("frame_us", "count", "t", "backwards")

    def __init__(self):
        self.frame_us = None
        self.count = None
        self.t = None
        self.backwards = 0


class InputDecoder:
    """Stateful decoder of the gateway's input frames (one instance per gateway)."""

    def __init__(self, db=None, ref_timeout: float = 0.1):
        self.db = db or load_dbc()
        self._sincos = {self.db.get_message_by_name(f"SINCOS_{w}").frame_id: (w, self.db.get_message_by_name(f"SINCOS_{w}")) for w in WHEELS}
        self._enc = {self.db.get_message_by_name(f"ENC_{w}").frame_id: (w, self.db.get_message_by_name(f"ENC_{w}")) for w in WHEELS}
        ref = self.db.get_message_by_name("VEHICLE_REF")
        self._ref_id, self._ref = ref.frame_id, ref
        self._sc_state = {w: _SinCosUnwrap() for w in WHEELS}
        sig = self.db.get_message_by_name("SINCOS_FL").get_signal_by_name("Sin0")
        if sig.offset != 0:
            raise ValueError("SINCOS samples with a non-zero offset are not supported by this decoder")
        self._sincos_scale = sig.scale
        for w in WHEELS:
            for name in ("Sin0", "Cos0", "Sin1", "Cos1"):
                s2 = self.db.get_message_by_name(f"SINCOS_{w}").get_signal_by_name(name)
                if (s2.scale, s2.offset) != (sig.scale, 0):
                    raise ValueError(f"SINCOS_{w}.{name}: all Sin-Cos samples must share one scaling")
        self._enc_state = {w: _EncUnwrap() for w in WHEELS}
        self._ref_counter = None
        self._ref_t = 0.0
        self.rejected: Counter[str] = Counter()
        self.flagged: Counter[str] = Counter()
        self.accepted = 0
        self.ignored = 0          # frames of other nodes outside the gateway's input range
        self.lost_frames = 0      # inferred from counter gaps

    def reset_wheel(self, wheel: str) -> None:
        self._sc_state[wheel] = _SinCosUnwrap()
        self._enc_state[wheel] = _EncUnwrap()

    def _reject(self, reason, wheel=None) -> Rejected:
        self.rejected[reason] += 1
        return Rejected(reason, wheel)

    def decode(self, msg: can.Message, t: float | None = None):
        """Typed frame, ``Rejected`` (counted by reason) or None for a foreign frame outside the input range.

        ``t`` overrides the arrival time (default ``msg.timestamp``)."""
        if msg.is_error_frame:
            return self._reject("error_frame")
        aid = msg.arbitration_id
        in_range = (aid & INPUT_ID_MASK) == INPUT_ID_BASE
        if msg.is_extended_id:
            # an extended id never belongs to the gateway; count those that alias its range
            return self._reject("extended_id") if (aid & 0x7FF) == aid and in_range else self._ignore()
        if not in_range:
            return self._ignore()
        if msg.is_remote_frame:
            return self._reject("remote_frame")
        if getattr(msg, "is_fd", False):
            return self._reject("fd_frame")
        if msg.dlc != 8 or len(msg.data) != 8:
            return self._reject("wrong_dlc")
        t = msg.timestamp if t is None else t
        if not math.isfinite(t):
            return self._reject("bad_timestamp")
        data = bytes(msg.data)
        if aid in self._sincos:
            return self._decode_sincos(*self._sincos[aid], t, data)
        if aid in self._enc:
            return self._decode_enc(*self._enc[aid], t, data)
        if aid == self._ref_id:
            return self._decode_ref(t, data)
        return self._reject("unknown_input_id")

    def _ignore(self):
        self.ignored += 1
        return None

    def _decode_sincos(self, wheel, m, t, data):
        # raw integers, scaled here with the DBC's own factor: cantools' per-signal scaling loop is
        # the biggest cost of the hot path and this gives the very same floats (raw * scale)
        s = m.decode(data, decode_choices=False, scaling=False)
        st = self._sc_state[wheel]
        raw = int(s["Counter"])
        if raw & 1:
            return self._reject("odd_counter", wheel)
        resync = False
        if st.index is None:
            index, gap = raw, 0
        elif t - st.t > SILENCE_RESYNC:
            index, gap, resync = raw, 0, True
        else:
            index = nearest_congruent(raw, 256, st.index + max(0.0, t - st.t) * SINCOS_RATE)
            if index <= st.index:
                st.backwards += 1
                if st.backwards < RESYNC_AFTER:
                    return self._reject("duplicate" if index == st.index else "reordered", wheel)
                self._reject("reordered", wheel)
                self.flagged["ecu_restart"] += 1
                index, gap, resync = raw, 0, True
            else:
                gap = index - st.index - 2
        st.index, st.t, st.backwards = index, t, 0
        status = int(s["Status"])
        if status & ~0x03:
            self.flagged["status_reserved_bits"] += 1   # the frame is still used, the oddity counted
        if gap:
            self.lost_frames += gap // 2
        self.accepted += 1
        k = self._sincos_scale
        return SinCosFrame(wheel, t, index, s["Sin0"] * k, s["Cos0"] * k, s["Sin1"] * k, s["Cos1"] * k, status, gap,
                           resync)

    def _decode_enc(self, wheel, m, t, data):
        s = m.decode(data, decode_choices=False)
        st = self._enc_state[wheel]
        frame_raw, last_raw, count_raw = int(s["FrameTime"]), int(s["LastEdgeTime"]), int(s["EdgeCount"])
        resync = False
        if st.frame_us is None:
            frame_us, count, gap = frame_raw, count_raw, 0
        elif t - st.t > SILENCE_RESYNC:
            frame_us, count, gap, resync = frame_raw, count_raw, 0, True
        else:
            frame_us = nearest_congruent(frame_raw, 1 << 24, st.frame_us + max(0.0, t - st.t) * 1e6)
            if frame_us <= st.frame_us:
                st.backwards += 1
                if st.backwards < RESYNC_AFTER:
                    return self._reject("duplicate" if frame_us == st.frame_us else "reordered", wheel)
                self._reject("reordered", wheel)
                self.flagged["ecu_restart"] += 1
                frame_us, count, gap, resync = frame_raw, count_raw, 0, True
            else:
                count = st.count + ((count_raw - st.count) % 65536)   # edges never go backwards
                gap = max(0, round((frame_us - st.frame_us) / 5000.0) - 1)
        last_us = frame_us - ((frame_raw - last_raw) % (1 << 24))
        st.frame_us, st.count, st.t, st.backwards = frame_us, count, t, 0
        if gap:
            self.lost_frames += gap
        self.accepted += 1
        return EncoderFrame(wheel, t, count, last_us * 1e-6, frame_us * 1e-6, gap, resync)

    def _decode_ref(self, t, data):
        s = self._ref.decode(data, decode_choices=False)
        raw = self._ref.get_signal_by_name("RefSpeed")
        counter = int(s["Counter"])
        if self._ref_counter is not None and t - self._ref_t <= SILENCE_RESYNC:
            step = (counter - self._ref_counter) % 16
            if step == 0:
                return self._reject("duplicate")
            self.lost_frames += step - 1 if step < 8 else 0
        self._ref_counter, self._ref_t = counter, t
        self.accepted += 1
        speed = s["RefSpeed"]
        na = round(speed / raw.scale) == 0xFFFF
        return RefSpeedFrame(t, None if na else float(speed), counter)


# ---------------------------------------------------------------- outputs
def _limits(sig):
    """Range of a signal that excludes its 'not available' raw pattern."""
    return sig.minimum, sig.maximum


class OutputEncoder:
    """Encodes estimates into the ICD's output frames.

    Non-finite values go out as the signal's "NotAvailable" pattern, values
    outside the signal range are saturated; both are reported to the caller
    (``encode_*`` return the message and whether anything was clipped or missing)
    so the frame's Quality can say why. Rolling counters live here.
    """

    def __init__(self, db=None):
        self.db = db or load_dbc()
        self._msgs = {}
        for name in ("WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG"):
            for w in WHEELS:
                self._msgs[(name, w)] = self.db.get_message_by_name(f"{name}_{w}")
        self._msgs[("GATEWAY_STATUS", None)] = self.db.get_message_by_name("GATEWAY_STATUS")
        self._counter: dict[tuple, int] = {}
        self.saturated = Counter()

    def _next(self, key) -> int:
        c = self._counter.get(key, -1) + 1 & 0x0F
        self._counter[key] = c
        return c

    def _value(self, m, name, value, key):
        """Saturate ``value`` into the signal's range; non-finite -> 'NotAvailable'."""
        sig = m.get_signal_by_name(name)
        if value is None or not math.isfinite(value):
            if sig.choices and "NotAvailable" in [str(v) for v in sig.choices.values()]:
                return "NotAvailable", True
            return sig.minimum, True
        lo, hi = _limits(sig)
        if value < lo or value > hi:
            self.saturated[(key, name)] += 1
            return (lo if value < lo else hi), True
        return value, False

    def _message(self, m, values, t):
        # strict=False: every value has been saturated into its range (or is "NotAvailable") above
        return can.Message(timestamp=t, arbitration_id=m.frame_id, is_extended_id=False, is_rx=False,
                           data=m.encode(values, scaling=True, padding=False, strict=False))

    def speed(self, wheel, t, speed, radius, quality):
        m = self._msgs[("WHEEL_SPEED", wheel)]
        v, bad1 = self._value(m, "Speed", speed, wheel)
        lin = radius * abs(speed) if speed is not None and math.isfinite(speed) else float("nan")
        l, bad2 = self._value(m, "LinearSpeed", lin, wheel)
        q = max(quality, QUALITY_DEGRADED) if (bad1 or bad2) and quality == QUALITY_VALID else quality
        if v == "NotAvailable" and q < QUALITY_INVALID:
            q = QUALITY_INVALID if q != QUALITY_INITIALISING else q
        return self._message(m, {"Speed": v, "LinearSpeed": l, "Quality": q,
                                 "Counter": self._next(("S", wheel))}, t), q

    def accel(self, wheel, t, accel, quality):
        m = self._msgs[("WHEEL_ACCEL", wheel)]
        a, bad = self._value(m, "Accel", accel, wheel)
        q = QUALITY_DEGRADED if bad and quality == QUALITY_VALID else quality
        if a == "NotAvailable" and q < QUALITY_INVALID:
            q = QUALITY_INVALID
        return self._message(m, {"Accel": a, "Quality": q, "Counter": self._next(("A", wheel))}, t), q

    def lock(self, wheel, t, locked: bool, slip_percent, locked_time_ms):
        m = self._msgs[("WHEEL_LOCK", wheel)]
        s, _ = self._value(m, "Slip", slip_percent, wheel)
        if s != "NotAvailable":
            s = round(s)
        lt = min(65535, max(0, int(locked_time_ms)))
        return self._message(m, {"Locked": int(bool(locked)), "Slip": s, "LockedTime": lt,
                                 "Counter": self._next(("L", wheel))}, t)

    def diag(self, wheel, t, model: dict, fault_code: int):
        m = self._msgs[("WHEEL_DIAG", wheel)]
        values = {"FaultCode": min(63, max(0, int(fault_code)))}
        for name in ("Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError", "ResidualRms"):
            values[name], _ = self._value(m, name, model.get(name), wheel)
        return self._message(m, values, t)

    def status(self, t, uptime_s, faults: dict[str, int], received, rejected, lost, bus_load_percent):
        m = self._msgs[("GATEWAY_STATUS", None)]
        values = {"Uptime": min(65535, int(uptime_s)),
                  "FramesReceived": min(65535, int(received)), "FramesRejected": min(255, int(rejected)),
                  "FramesLost": min(255, int(lost)), "BusLoad": min(127.5, max(0.0, round(bus_load_percent * 2) / 2))}
        for w in WHEELS:
            values[f"Fault{w}"] = faults.get(w, 3)
        return self._message(m, values, t)
