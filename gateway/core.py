"""The gateway as a pure state machine: CAN frames in, CAN frames out, no I/O.

Like can-isotp's protocol layer, ``GatewayCore`` never touches a bus or a
clock. The asyncio daemon (``gateway.daemon``) and the offline replay
(``gateway.replay``) both drive it with the same two calls:

``on_message(msg)``
    decode and process one received frame (its ``timestamp`` is the arrival
    time), then return every output frame that has fallen due by that time;
``on_time(now)``
    return the outputs whose tick passed more than ``GRACE`` ago without any
    frame arriving (the bus went quiet) - so outputs never stop, and a quiet
    bus is reported as stale rather than by silence.

Output ticks sit on a fixed grid (multiples of the period on the bus clock), so
live and replayed runs on the same frames give the same outputs.
"""
from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass, field

import can

from .codec import (WHEELS, EncoderFrame, InputDecoder, OutputEncoder, RefSpeedFrame, Rejected, SinCosFrame,
                    load_dbc)
from .config import GatewayConfig
from .faults import Fault
from .pipeline import WheelPipeline

log = logging.getLogger("gateway")

GRACE = 0.05          # s: a tick is emitted by the timer only after this long without frames (a quiet bus);
                      # long enough that a loaded machine delivering frames late does not race it
LOCK_RATE = 10.0      # Hz, WHEEL_LOCK periodic repeat
DIAG_RATE = 10.0      # Hz, WHEEL_DIAG
STATUS_RATE = 1.0     # Hz, GATEWAY_STATUS
LOCK_PERIOD, DIAG_PERIOD, STATUS_PERIOD = 1 / LOCK_RATE, 1 / DIAG_RATE, 1 / STATUS_RATE   # s
DIAG_PHASE = {w: 0.002 * (1 + i) for i, w in enumerate(WHEELS)}
                      # s: each wheel's WHEEL_DIAG ticks sit between the 100 Hz speed ticks, one wheel at a
                      # time, so an ellipse fit (0.1-0.3 ms) never delays speed frames or another wheel's fit
REF_TIMEOUT = 0.1     # s: VEHICLE_REF older than this is not used
MAX_CATCH_UP = 10.0   # s: longer silences (a pause in a log) skip ticks instead of filling them


def tick_time(k: int, rate: float, phase: float = 0.0) -> float:
    """Instant of tick ``k`` of a ``rate`` Hz grid on the bus clock: ``k / rate + phase``, a fixed expression.

    A running sum of periods drifts (at 1.8e9 s since 1970 a double resolves 0.24 us, and each addition of
    0.01 s rounds the same way: ~20 us in a minute), so a daemon started at another instant than its replay
    would put ticks on either side of a frame. An integer index keeps every run on the same grid."""
    return k / rate + phase


def first_tick(t: float, rate: float, phase: float = 0.0) -> int:
    """Index of the first tick after bus time ``t`` (the grid's first tick at or before ``t`` is skipped)."""
    return math.floor((t - phase) * rate) + 1


def to_microseconds(t: float) -> float:
    """Bus time at 1 us, exactly as a log writer stores it (``f"{t:f}"``, correctly rounded) and reads it back.

    SocketCAN stamps in ns; ``floor(t * 1e6 + 0.5)`` rounds the product first and disagrees with the log's
    decimal on 1 frame in 8 near a half microsecond, so the live core and the replay of its own record would
    see different times. The fast product is used only where its rounding error (<= 0.125 us below 4e9 s)
    cannot change the result; otherwise ``round`` (correctly rounded, as the writer's format)."""
    x = t * 1e6
    n = math.floor(x + 0.5)
    if -0.25 < x - n < 0.25 and -4e9 < t < 4e9:
        return n / 1e6
    return round(float(t), 6)   # float(): numpy scalars round by a product, not correctly


def frame_bits(dlc: int) -> int:
    """Worst-case bits of a classic 11-bit frame incl. stuffing and interframe space."""
    return 8 * dlc + 44 + (34 + 8 * dlc - 1) // 4 + 3


FRAME_BITS = [frame_bits(d) for d in range(9)]   # per DLC: a table lookup on the per-frame hot path


@dataclass
class Stats:
    received: int = 0
    accepted: int = 0
    ignored: int = 0
    rejected: Counter = field(default_factory=Counter)
    sent: Counter = field(default_factory=Counter)
    skipped_ticks: int = 0
    timer_outputs: int = 0            # outputs the quiet-bus timer sent (not triggered by a frame)
    last_timer_output: float = float("-inf")
    late_frames: int = 0              # frames that arrived after the timer had emitted a tick they belong to


class GatewayCore:
    def __init__(self, config: GatewayConfig, db=None, calibration=None):
        self.config = config
        self.db = db or load_dbc(config.bus.dbc)
        self.decoder = InputDecoder(self.db)
        self.encoder = OutputEncoder(self.db)
        cal = calibration or {}
        self.wheels = {pos: WheelPipeline(spec, calibration=cal.get(pos)) for pos, spec in config.wheels.items()}
        self.stats = Stats()
        self.start: float | None = None
        # next tick of each grid, as an integer index (see tick_time)
        self._next_tick: dict[str, int] = {}
        self._next_lock: dict[str, int] = {}
        self._next_diag: dict[str, int] = {}
        self._next_status = 0
        self._ref: tuple[float, float | None] | None = None
        self._period_bits = 0
        self._period = Counter()
        self._last_faults: dict[str, Fault] = {w: Fault.NONE for w in self.wheels}
        self.last_outputs: dict[str, object] = {}
        self._last_time = 0.0
        self._due_at = math.inf   # earliest pending tick
        self.kernel_drops = 0
        self.tx_dropped = 0

    # ------------------------------------------------------------ inputs
    def on_message(self, msg: can.Message) -> list[can.Message]:
        # Arrival times are used at 1 us resolution, the resolution of candump logs, so that a live
        # run and the replay of its own log take the same decisions at every tick boundary.
        t = msg.timestamp
        if not math.isfinite(t):
            self.stats.received += 1
            self._reject("bad_timestamp")
            return []
        t = to_microseconds(t)
        if self.start is None:
            self._begin(t)
        if t < self.stats.last_timer_output - 1e-7:
            # delivered after the quiet-bus timer spoke for its tick (a frame held up between its kernel time
            # stamp and the socket): that tick went out without it, where a replay would include it
            self.stats.late_frames += 1
            n = self.stats.late_frames
            if n <= 10 or n % 1000 == 0:
                log.warning("late frame %d: arrival t=%.6f, but the timer already sent the outputs up to "
                            "t=%.6f without it", n, t, self.stats.last_timer_output)
        self._last_time = t
        self.stats.received += 1
        self._period["received"] += 1
        self._period_bits += FRAME_BITS[min(msg.dlc, 8)]
        r = self.decoder.decode(msg, t)
        out: list[can.Message] = []
        if r is None:
            self.stats.ignored += 1
        elif isinstance(r, Rejected):
            self._reject(r.reason)
        elif isinstance(r, RefSpeedFrame):
            self.stats.accepted += 1
            self._ref = (t, r.speed)
        else:
            pipe = self.wheels.get(r.wheel)
            if pipe is None:
                self._reject("unconfigured_wheel")
            elif isinstance(r, SinCosFrame):
                if not pipe.spec.has_sincos:
                    self._reject("unconfigured_sensor")
                else:
                    self.stats.accepted += 1
                    pipe.on_sincos(r)
                    out += self._lock_event(pipe, t)
            elif isinstance(r, EncoderFrame):
                if not pipe.spec.has_encoder:
                    self._reject("unconfigured_sensor")
                else:
                    self.stats.accepted += 1
                    pipe.on_encoder(r)
                    out += self._lock_event(pipe, t)
        out += self._due(t, None)
        return out

    def on_frames(self, msgs) -> list[can.Message]:
        """A batch of received frames in arrival order (a drain of the socket, a chunk of a log): the outputs
        are exactly those of ``on_time(m.timestamp)`` + ``on_message(m)`` frame by frame, so a batch's size
        never changes a decision (the engine's chunk invariance)."""
        out: list[can.Message] = []
        for m in msgs:
            out += self.on_time(m.timestamp)
            out += self.on_message(m)
        return out

    def on_time(self, now: float) -> list[can.Message]:
        if self.start is None or not math.isfinite(now):
            return []
        out = self._due(to_microseconds(now) - GRACE, GRACE)
        if out:
            self.stats.timer_outputs += len(out)
            self.stats.last_timer_output = out[-1].timestamp
        return out

    def start_clock(self, t: float) -> None:
        """Start the output grid at bus time ``t`` before the first frame (the daemon, at start-up)."""
        if self.start is None:
            self._begin(to_microseconds(t))
            self._last_time = to_microseconds(t)

    def report_lost(self, n: int) -> None:
        """Input frames known lost outside the core (kernel receive-queue drops): counted in
        GATEWAY_STATUS.FramesLost and the counters."""
        self.kernel_drops += n

    def report_tx_dropped(self, total: int) -> None:
        """Output frames the transmit queue refused so far (the daemon's send policy drops them)."""
        self.tx_dropped = total

    def _reject(self, reason: str) -> None:
        self.stats.rejected[reason] += 1
        self._period["rejected"] += 1

    def _begin(self, t: float) -> None:
        self.start = t
        for pos, pipe in self.wheels.items():
            pipe.start_time = t
            self._next_tick[pos] = first_tick(t, pipe.spec.output_rate)
            self._next_lock[pos] = first_tick(t, LOCK_RATE)
            self._next_diag[pos] = first_tick(t, DIAG_RATE, DIAG_PHASE[pos])
        self._next_status = first_tick(t, STATUS_RATE)
        self._set_due_at()

    def _set_due_at(self) -> None:
        self._due_at = min([*(tick_time(k, p.spec.output_rate) for k, p in zip(self._next_tick.values(),
                                                                                 self.wheels.values())),
                            *(tick_time(k, LOCK_RATE) for k in self._next_lock.values()),
                            *(tick_time(k, DIAG_RATE, DIAG_PHASE[w]) for w, k in self._next_diag.items()),
                            tick_time(self._next_status, STATUS_RATE)])

    # ------------------------------------------------------------ reference and lock
    def reference_speed(self, now: float, exclude: str | None = None) -> float | None:
        """VEHICLE_REF when fresh, else the fastest other wheel (the usual ABS reference while braking)."""
        if self._ref is not None and now - self._ref[0] <= REF_TIMEOUT and self._ref[1] is not None:
            return self._ref[1]
        others = [p.linear_speed(now) for w, p in self.wheels.items() if w != exclude]
        others = [v for v in others if v is not None]
        return max(others) if others else None

    def _lock_event(self, pipe: WheelPipeline, t: float) -> list[can.Message]:
        if pipe.update_lock(t, self.reference_speed(t, exclude=pipe.position)):
            log.info("%s %s at t=%.3f", pipe.position, "LOCKED" if pipe.lock.locked else "lock released", t)
            return [self._lock_frame(pipe, t, t)]
        return []

    def _lock_frame(self, pipe, t_state, stamp):
        self.stats.sent["WHEEL_LOCK"] += 1
        return self.encoder.lock(pipe.position, stamp, pipe.lock.locked, pipe.lock.slip,
                                 pipe.lock.locked_time_ms(t_state))

    # ------------------------------------------------------------ periodic outputs
    def _due(self, limit: float, stamp_delay: float | None) -> list[can.Message]:
        """Every output with its tick <= limit, stamped at the tick + stamp_delay (timer) or at limit (frame)."""
        if limit < self._due_at:
            return []   # the common case on the per-frame hot path: nothing due yet
        events: list[tuple[float, int, object]] = []

        def collect(k: int, rate: float, kind: int, pos, count_skipped: bool = False, phase: float = 0.0) -> int:
            """Append every tick of the grid from index k up to limit; return the next index."""
            behind = limit - tick_time(k, rate, phase)
            if behind > MAX_CATCH_UP:
                skipped = int(behind * rate)
                if count_skipped:
                    self.stats.skipped_ticks += skipped
                k += skipped
            T = tick_time(k, rate, phase)
            while T <= limit:
                events.append((T, kind, pos))
                k += 1
                T = tick_time(k, rate, phase)
            return k

        for pos, pipe in self.wheels.items():
            self._next_tick[pos] = collect(self._next_tick[pos], pipe.spec.output_rate, 0, pos, True)
            self._next_lock[pos] = collect(self._next_lock[pos], LOCK_RATE, 1, pos)
            self._next_diag[pos] = collect(self._next_diag[pos], DIAG_RATE, 2, pos, phase=DIAG_PHASE[pos])
        self._next_status = collect(self._next_status, STATUS_RATE, 3, None)
        self._set_due_at()
        if not events:
            return []
        events.sort(key=lambda e: (e[0], e[1], str(e[2])))
        out = []
        for T, kind, pos in events:
            stamp = T + stamp_delay if stamp_delay is not None else limit
            if kind == 0:
                out += self._speed_frames(self.wheels[pos], T, stamp)
            elif kind == 1:
                out.append(self._lock_frame(self.wheels[pos], T, stamp))
            elif kind == 2:
                out.append(self._diag_frame(self.wheels[pos], T, stamp))
            else:
                out.append(self._status_frame(T, stamp))
        return out

    def _speed_frames(self, pipe: WheelPipeline, T: float, stamp: float) -> list[can.Message]:
        o = pipe.output(T)
        self.last_outputs[pipe.position] = o
        ms, q = self.encoder.speed(pipe.position, stamp, o.speed, pipe.spec.radius, o.quality)
        ma, _ = self.encoder.accel(pipe.position, stamp, o.accel, q)
        self.stats.sent["WHEEL_SPEED"] += 1
        self.stats.sent["WHEEL_ACCEL"] += 1
        return [ms, ma]

    def _diag_frame(self, pipe: WheelPipeline, T: float, stamp: float) -> can.Message:
        pos = pipe.position
        code = pipe.faults.code(T)
        if code != self._last_faults[pos]:
            (log.warning if code else log.info)("%s fault %s -> %s at t=%.3f", pos,
                                                  self._last_faults[pos].name, code.name, T)
            self._last_faults[pos] = code
        self.stats.sent["WHEEL_DIAG"] += 1
        return self.encoder.diag(pos, stamp, pipe.sensor_model(), int(code))

    def _status_frame(self, T: float, stamp: float) -> can.Message:
        faults = {pos: pipe.fault_class(T) for pos, pipe in self.wheels.items()}
        lost = self.decoder.lost_frames + self.kernel_drops
        lost_period = lost - self._period.get("lost_mark", 0)
        self._period["lost_mark"] = lost
        msg = self.encoder.status(stamp, T - self.start, faults, self._period["received"],
                                  self._period["rejected"], lost_period,
                                  100.0 * self._period_bits / STATUS_PERIOD / 1e6)
        self._period["received"] = self._period["rejected"] = 0
        self._period_bits = 0
        self.stats.sent["GATEWAY_STATUS"] += 1
        return msg

    def next_due(self) -> float | None:
        """Earliest pending tick of any periodic output (bus clock), or None before the first frame."""
        return None if self.start is None else self._due_at

    def last_time(self) -> float:
        """Bus time of the newest frame or tick seen."""
        return self._last_time

    def counters(self) -> dict:
        """Every counter, for the log, GATEWAY_STATUS and tests."""
        return {
            "received": self.stats.received, "accepted": self.stats.accepted, "ignored": self.stats.ignored,
            "rejected": dict(self.stats.rejected),
            "flagged": dict(self.decoder.flagged),
            "lost_input_frames": self.decoder.lost_frames + self.kernel_drops,
            "kernel_drops": self.kernel_drops, "tx_dropped": self.tx_dropped,
            "sent": dict(self.stats.sent), "skipped_ticks": self.stats.skipped_ticks,
            "late_frames": self.stats.late_frames,
            "saturated": sum(self.encoder.saturated.values()),
            "wheels": {pos: dict(p.counters, faults_raised={f.name: n for f, n in p.faults.raised.items() if n})
                       for pos, p in self.wheels.items()},
        }


