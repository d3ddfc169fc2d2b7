"""Classic tone-wheel (ABS encoder) speed methods.

Alcazar Vargas et al., Sensors 21 (2021) 577, section 3.1, Fig. 5 and eq. 13:

    omega_MT = 2 pi x / (N T_MT)

x is the number of edges since the last calculation period that saw an edge,
T_MT the time between that period's last edge and the newest edge, N the pulses
per revolution. Acceleration by the two-point rule of eq. 12.

Known failure, kept visible on purpose: when no edge arrives (wheel crawling or
locked) MT has nothing new to divide and *holds its last value*; every such
output is marked ``stale`` so the pipeline can flag it instead of believing it.
A tone wheel cannot sense direction: speeds are magnitudes.
"""
from __future__ import annotations

import math

import numpy as np

from .base import EncoderEstimator, Estimate


class MTMethod(EncoderEstimator):
    """MT method (``mt``), one calculation per ``calc_frames`` ENC frames (default 2 = 100 Hz at 5 ms frames)."""

    name = "mt"

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        if int(calc_frames) != calc_frames or calc_frames < 1:
            raise ValueError(f"calc_frames must be an integer >= 1, got {calc_frames!r}")
        self.calc_frames = int(calc_frames)
        self.reset()

    @property
    def nominal_delay_s(self) -> float:
        # The value describes the middle of T_MT, which ends at the newest edge; at
        # speed that is about half a calculation period (5 ms at 100 Hz).
        return 0.5 * self.calc_frames * 0.005

    def reset(self) -> None:
        self._ref_count = None   # edge count at the last edge used as reference
        self._ref_time = None    # ECU time of that edge
        self._ref_valid = False  # the first frame's LastEdgeTime may predate any counted edge
        self._frames = 0
        self._last: Estimate | None = None
        self._prev_speed = None
        self._prev_t = None

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        self._frames += 1
        if self._ref_count is None:
            self._ref_count, self._ref_time, self._ref_frame_time = edge_count, last_edge_time, frame_time
            return None
        if self._frames % self.calc_frames:
            return self._hold()
        x = edge_count - self._ref_count
        t_mt = last_edge_time - self._ref_time
        if x <= 0 or t_mt <= 0:
            return self._hold()
        if not self._ref_valid:
            # first period with an edge: its last edge is the first trustworthy reference
            self._ref_count, self._ref_time, self._ref_frame_time = edge_count, last_edge_time, frame_time
            self._ref_valid = True
            return self._hold()
        speed = 2.0 * math.pi * x / (self.ppr * t_mt)          # eq. 13
        t = last_edge_time - 0.5 * t_mt
        # eq. 12 with the calculation frequency measured between the two updates
        accel = float("nan") if self._last is None else \
            (speed - self._last.speed) / (frame_time - self._ref_frame_time)
        self._ref_count, self._ref_time, self._ref_frame_time = edge_count, last_edge_time, frame_time
        self._last = Estimate(t, speed, accel, source="encoder")
        return self._last

    def _hold(self) -> Estimate | None:
        if self._last is None:
            return None
        e = self._last
        return Estimate(e.t, e.speed, e.accel, source="encoder", stale=True)

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, calc_frames: int = 2):
        count = np.asarray(edge_count, dtype=np.int64)
        le = np.asarray(last_edge_time, dtype=float)
        ft = np.asarray(frame_time, dtype=float)
        n = len(count)
        out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
        out["stale"] = np.zeros(n, dtype=bool)
        if n < 2:
            return out
        # Calculation points: the first frame (reference only), then every calc_frames-th frame.
        calc = np.arange(calc_frames - 1, n, calc_frames)
        calc = calc[calc > 0]
        pts = np.concatenate(([0], calc))
        x = np.diff(count[pts])
        t_mt = np.diff(le[pts])
        upd = (x > 0) & (t_mt > 0)            # calculation periods that saw an edge
        first = np.argmax(upd)
        if upd.any():
            upd[first] = False                # it only becomes the first trustworthy reference
        ui = calc[upd]
        speed = 2.0 * np.pi * x[upd] / (ppr * t_mt[upd])
        t = le[ui] - 0.5 * t_mt[upd]
        ref_ft = np.concatenate(([ft[0]], ft[ui][:-1]))   # frame time of the previous update
        accel = np.concatenate(([np.nan], np.diff(speed))) / (ft[ui] - ref_ft)
        accel[0] = np.nan
        # Between updates every frame holds the last value, marked stale.
        last = np.full(n, -1)
        last[ui] = np.arange(len(ui))
        last = np.maximum.accumulate(last)
        have = last >= 0
        j = last[have]
        out["t"][have], out["speed"][have], out["accel"][have] = t[j], speed[j], accel[j]
        out["stale"][have] = True
        out["stale"][ui] = False
        return out
