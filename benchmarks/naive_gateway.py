"""A naive wheel-speed gateway: the baseline of benchmarks/realtime.py.

What a first implementation of the paper's method would look like, with the
same interface as ``GatewayCore`` (``on_message`` / ``on_time`` return output
frames) so that it runs under the very same daemon shell (``gateway.daemon.serve``):

* every frame decoded with cantools (``Message.decode``: scaling and choices);
* the paper's real-time Savitzky-Golay Sin-Cos method (Alcazar Vargas et al.
  2021, eqs. 7-11: cubic over 2*5+1 samples, value and first two derivatives
  at the window centre) in plain Python per sample - lists and loops, no numpy
  in the inner loop (the kernels are computed once at start-up);
* WHEEL_SPEED and WHEEL_ACCEL of each wheel at 100 Hz on a fixed grid, sent
  when the first frame at or after the tick arrives (or by ``on_time`` after
  20 ms of silence), encoded with cantools; no lock, diagnostics or status.

It is deliberately not optimised: it is what the gateway's hot path is compared with.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import can
import numpy as np

from gateway.codec import WHEELS, load_dbc
from gateway.core import GRACE as CORE_GRACE
from gateway.core import first_tick, tick_time

SIDE = 5                 # side points of the paper's real-time method
ORDER = 3                # cubic
RATE = 1000.0            # Hz, Sin-Cos samples
OUTPUT_RATE = 100.0      # Hz
GRACE = 0.02


def sg_kernels(side: int = SIDE, order: int = ORDER, dt: float = 1.0 / RATE) -> list[list[float]]:
    """Value, 1st and 2nd derivative kernels at the window centre (oldest sample first), as Python lists."""
    u = np.arange(-side, side + 1, dtype=float)
    pinv = np.linalg.pinv(np.vander(u, order + 1, increasing=True))
    return [list(map(float, pinv[0])), list(map(float, pinv[1] / dt)), list(map(float, 2.0 * pinv[2] / dt ** 2))]


@dataclass
class _Stats:
    received: int = 0
    accepted: int = 0
    ignored: int = 0
    sent: Counter = field(default_factory=Counter)


class _NoFaults:
    def active(self, t):
        return []

    def code(self, t):
        return 0


class _Wheel:
    def __init__(self):
        self.sin: list[float] = []
        self.cos: list[float] = []
        self.speed = float("nan")
        self.accel = float("nan")
        self.counter = 0
        self.next_tick: float | None = None
        self.faults = _NoFaults()


class NaiveGateway:
    def __init__(self, config=None, db=None):
        self.db = db or load_dbc()
        self.k0, self.k1, self.k2 = sg_kernels()
        self.window = 2 * SIDE + 1
        self.by_id = {m.frame_id: m for m in self.db.messages}
        self.kind = {}
        for w in WHEELS:
            self.kind[self.db.get_message_by_name(f"SINCOS_{w}").frame_id] = ("sincos", w)
            self.kind[self.db.get_message_by_name(f"ENC_{w}").frame_id] = ("enc", w)
        self.kind[self.db.get_message_by_name("VEHICLE_REF").frame_id] = ("ref", None)
        self.speed_msg = {w: self.db.get_message_by_name(f"WHEEL_SPEED_{w}") for w in WHEELS}
        self.accel_msg = {w: self.db.get_message_by_name(f"WHEEL_ACCEL_{w}") for w in WHEELS}
        self.state = {w: _Wheel() for w in WHEELS}
        self.wheels: dict = {}          # no per-wheel fault pipelines (the daemon's status line reads this)
        self.stats = _Stats()
        self.period = 1.0 / OUTPUT_RATE
        self.start = None
        self._last = 0.0
        self.ref_speed = None

    # ------------------------------------------------------------ the paper's method, one sample at a time
    def _sample(self, st: _Wheel, s: float, c: float) -> None:
        st.sin.append(s)
        st.cos.append(c)
        if len(st.sin) > self.window:
            del st.sin[0]
            del st.cos[0]
        if len(st.sin) < self.window:
            return
        x = x1 = x2 = y = y1 = y2 = 0.0
        for i in range(self.window):
            ci, si = st.cos[i], st.sin[i]
            a, b, d = self.k0[i], self.k1[i], self.k2[i]
            x += a * ci
            x1 += b * ci
            x2 += d * ci
            y += a * si
            y1 += b * si
            y2 += d * si
        r2 = x * x + y * y
        if r2 > 0.0:
            st.speed = (x * y1 - x1 * y) / r2          # eq. 7 with the measured radius
            st.accel = (x * y2 - x2 * y) / r2          # eq. 8
        else:
            st.speed = st.accel = float("nan")

    # ------------------------------------------------------------ GatewayCore's interface
    def start_clock(self, t: float) -> None:
        if self.start is None:
            self._begin(t)

    def _begin(self, t: float) -> None:
        self.start = t
        for st in self.state.values():
            st.next_tick = (math.floor(t / self.period) + 1) * self.period

    def on_message(self, msg: can.Message) -> list[can.Message]:
        t = msg.timestamp
        if self.start is None:
            self._begin(t)
        self._last = t
        self.stats.received += 1
        entry = self.kind.get(msg.arbitration_id)
        if entry is None or msg.is_error_frame or msg.is_remote_frame or len(msg.data) != 8:
            self.stats.ignored += 1
            return self._due(t, None)
        values = self.by_id[msg.arbitration_id].decode(bytes(msg.data))
        self.stats.accepted += 1
        kind, w = entry
        if kind == "sincos":
            st = self.state[w]
            self._sample(st, values["Sin0"], values["Cos0"])
            self._sample(st, values["Sin1"], values["Cos1"])
        elif kind == "ref":
            v = values["RefSpeed"]
            self.ref_speed = v if isinstance(v, (int, float)) else None
        return self._due(t, None)

    def on_time(self, now: float) -> list[can.Message]:
        if self.start is None:
            return []
        return self._due(now - GRACE, GRACE)

    def on_frames(self, msgs) -> list[can.Message]:
        """A batch, as ``GatewayCore.on_frames``: the timer rule, then the frame, for each frame in turn."""
        out: list[can.Message] = []
        for m in msgs:
            out += self.on_time(m.timestamp)
            out += self.on_message(m)
        return out

    def _due(self, limit: float, delay) -> list[can.Message]:
        out = []
        for w, st in self.state.items():
            while st.next_tick <= limit:
                stamp = limit if delay is None else st.next_tick + delay
                out += self._frames(w, st, stamp)
                st.next_tick += self.period
        return out

    def _frames(self, w, st, stamp):
        ok = math.isfinite(st.speed)
        sm, am = self.speed_msg[w], self.accel_msg[w]
        speed = min(max(st.speed, -327.67), 327.67) if ok else "NotAvailable"
        lin = min(0.30 * abs(st.speed), 655.34) if ok else "NotAvailable"
        accel = min(max(st.accel, -3276.7), 3276.7) if ok and math.isfinite(st.accel) else "NotAvailable"
        q = 0 if ok else 2
        st.counter = (st.counter + 1) & 0x0F
        a = can.Message(timestamp=stamp, arbitration_id=sm.frame_id, is_extended_id=False, is_rx=False,
                        data=sm.encode({"Speed": speed, "LinearSpeed": lin, "Quality": q, "Counter": st.counter}))
        b = can.Message(timestamp=stamp, arbitration_id=am.frame_id, is_extended_id=False, is_rx=False,
                        data=am.encode({"Accel": accel, "Quality": q, "Counter": st.counter}))
        self.stats.sent["WHEEL_SPEED"] += 1
        self.stats.sent["WHEEL_ACCEL"] += 1
        return [a, b]

    def next_due(self):
        if self.start is None:
            return None
        return min(st.next_tick for st in self.state.values())

    def last_time(self) -> float:
        return self._last

    def report_lost(self, n: int) -> None:
        pass

    def report_tx_dropped(self, total: int) -> None:
        pass

    def counters(self) -> dict:
        return {"received": self.stats.received, "accepted": self.stats.accepted, "ignored": self.stats.ignored,
                "rejected": {}, "lost_input_frames": 0, "sent": dict(self.stats.sent)}


class FloorGateway(NaiveGateway):
    """Does nothing with a frame but count it: what the daemon shell itself costs (the receive path, the
    batch hand-off, ``serve``'s bookkeeping) - the floor under any core. It keeps the gateway's tick
    schedule (``next_due``: 100 Hz, the 10 Hz WHEEL_DIAG grid on the same ticks), passed by frames and
    the quiet-bus timer as the real core's are, so that the shell wakes exactly as often as for the gateway."""

    GRIDS = ((100.0, 0.0), (10.0, 0.0))   # (rate Hz, phase s): speed, and WHEEL_DIAG on the same ticks

    def _begin(self, t: float) -> None:
        self.start = t
        self._k = [first_tick(t, r, p) for r, p in self.GRIDS]
        self._due_at = self._earliest()

    def _earliest(self) -> float:
        return min(tick_time(k, r, p) for k, (r, p) in zip(self._k, self.GRIDS))

    def _pass(self, limit: float) -> None:
        """Every tick up to ``limit`` has gone by (nothing is sent)."""
        if limit < self._due_at:
            return
        self._k = [k if tick_time(k, r, p) > limit else first_tick(limit, r, p)
                   for k, (r, p) in zip(self._k, self.GRIDS)]
        self._due_at = self._earliest()

    def on_message(self, msg: can.Message) -> list[can.Message]:
        if self.start is None:
            self._begin(msg.timestamp)
        self._last = msg.timestamp
        self.stats.received += 1
        self.stats.accepted += 1
        self._pass(msg.timestamp)
        return []

    def on_time(self, now: float) -> list[can.Message]:
        if self.start is not None:
            self._pass(now - CORE_GRACE)      # the gateway's quiet-bus rule, not the naive one's
        return []

    def on_frames(self, msgs) -> list[can.Message]:
        for m in msgs:
            self.on_message(m)
        return []

    def on_table(self, table) -> list[can.Message]:
        """A socket drain as arrays, as the gateway's engine takes it (no can.Message is built)."""
        n = len(table)
        if n:
            t = float(table.ts[-1])
            if self.start is None:
                self._begin(float(table.ts[0]))
            self._last = t
            self.stats.received += n
            self.stats.accepted += n
            self._pass(t)
        return []

    def next_due(self):
        return None if self.start is None else self._due_at
