"""Classic tone-wheel (ABS encoder) speed methods: M, T, MT and divisionless MT.

Alcazar Vargas et al., Sensors 21 (2021) 577, section 3.1, Fig. 5 and eqs. 12-13
(``../shared/papers/sincos-savitzky-golay-wheel-speed.md``). Every method runs at
a calculation period T_calc of ``calc_frames`` ENC frames (default 2 = 10 ms, the
paper's 100 Hz); between calculations the last value is held and marked stale.

What the gateway can compute from ENC frames -- and how it differs from the paper
----------------------------------------------------------------------------------
The paper's methods read every encoder edge. The gateway only gets, every 5 ms,
the unwrapped edge count, the ECU time of the *most recent* edge and the frame
time (``gateway/sim/ecu.py::_encoder_frames``). So:

``m``     omega = 2 pi n_M / (N T_calc), n_M the edges in the current period.
          The counts at the period boundaries are latched by the ECU: this is
          exactly the paper's M method. Quantised to 2 pi / (N T_calc) (13 rad/s
          for 48 ppr at 10 ms); gives 0 when no edge falls in the period.
``t``     The paper divides one pulse period (time between the last two pulses of
          the current period) into 2 pi / N. Consecutive pulse times are *not*
          available: only the last edge of each frame is. The nearest honest
          equivalent: the last two edges whose times are known inside the current
          period (the last edges of the two most recent frames of the period that
          saw edges), omega = 2 pi x / (N T_T) with x >= 1 the edges between them.
          When the frames saw one edge each, x = 1 and this is the paper's T
          method; at speed x ~ edges per frame, so it averages over x pulses (less
          pitch-error noise than the paper's T, which sees single teeth). It needs
          two frames with edges in the period: 0 below about 2 pi / (N * 5 ms)
          (26 rad/s at 48 ppr), the paper's f_ABS >= 2 f_calc failure at frame
          granularity. ``calc_frames`` must be >= 2.
``mt``    Exactly the paper's MT (eq. 13): the last edge of each period is what
          the frame reports. Holds (stale) when a period has no edge.
``dlmt``  Divisionless MT (Hace & Curkovic 2018, ref. [16] of the paper), our
          reading: the division by T_MT is replaced by a first-order expansion
          about the nominal calculation period T_s, 1/T_MT ~ (2 - T_MT/T_s)/T_s,
          so only the constant 1/T_s is needed. Accurate while T_MT ~ T_s (edges
          in every period); when periods without edges make T_MT = n T_s the
          expansion fails (0 at n = 2, negative beyond): the paper's "high
          fluctuations at low speed" (its fix, storing [(n-1) T_s]^-1, is what
          makes DLMT costly and is not applied).

Acceleration of all four: the two-point rule of eq. 12 with the calculation
frequency measured from the frame times between the two updates.

A tone wheel cannot sense direction: speeds are magnitudes (the edge count
increases in either direction of rotation).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from .base import EncoderEstimator, Estimate
from .kinds import EST_ACCEL, EST_RADIUS, EST_SIZE, EST_SPEED, EST_STALE, EST_T, K_DLMT, K_MT

FRAME_PERIOD = 0.005   # s, ENC frame period of the ICD

#: the decorator of every encoder kernel: compiled once, kept on disk (NUMBA_DISABLE_JIT=1: plain Python)
njit = numba.njit(cache=True, nogil=True)


def _check_calc_frames(calc_frames, minimum=1):
    if isinstance(calc_frames, bool) or int(calc_frames) != calc_frames or calc_frames < minimum:
        raise ValueError(f"calc_frames must be an integer >= {minimum}, got {calc_frames!r}")
    return int(calc_frames)


def _check_ppr(ppr):
    if isinstance(ppr, bool) or int(ppr) != ppr or ppr < 1:
        raise ValueError(f"ppr must be an integer >= 1, got {ppr!r}")
    return int(ppr)


def _hold_frames(n: int, ui: np.ndarray, t, speed, accel) -> dict[str, np.ndarray]:
    """Per-frame outputs: fresh values at frames ``ui``, the last one held (stale) in between."""
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    last = np.full(n, -1)
    last[ui] = np.arange(len(ui))
    last = np.maximum.accumulate(last)
    have = last >= 0
    j = last[have]
    out["t"][have], out["speed"][have], out["accel"][have] = \
        np.asarray(t)[j], np.asarray(speed)[j], np.asarray(accel)[j]
    out["stale"][have] = True
    out["stale"][ui] = False
    return out


class _Holding:
    """Hold-last-value behaviour shared by the tone-wheel methods."""

    _last: Estimate | None

    def _hold(self) -> Estimate | None:
        if self._last is None:
            return None
        e = self._last
        return Estimate(e.t, e.speed, e.accel, source="encoder", stale=True)


# ----------------------------------------------------------------------------- the thin Python face
@njit
def _emit(out, t, speed, accel, stale):
    """Write one estimate into ``out`` (slots of kinds.py); encoders have no radius. Returns True."""
    out[EST_T] = t
    out[EST_SPEED] = speed
    out[EST_ACCEL] = accel
    out[EST_RADIUS] = math.nan
    out[EST_STALE] = 1.0 if stale else 0.0
    return True


class KernelEncoder(EncoderEstimator):
    """An encoder estimator whose arithmetic is its module's njit kernel (docs/engine.md).

    Subclasses set ``kind`` (kinds.py), ``_update_kernel`` and ``_reset_kernel`` and adopt the arrays of
    their module's ``build_<kind>``; ``update`` calls the kernel, ``batch`` the njit driver loop
    ``dispatch_encoder.encoder_batch`` over the same kernel."""

    kind: int = 0
    _update_kernel = None     # staticmethod(update_<kind>)
    _reset_kernel = None      # staticmethod(reset_<kind>)

    def _adopt(self, f: np.ndarray, i: np.ndarray) -> None:
        self._f, self._i = f, i
        self._out = np.empty(EST_SIZE)

    def reset(self) -> None:
        self._reset_kernel(self._f, self._i)

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        # int/float here: one compiled signature, whatever numeric types the caller holds
        if not self._update_kernel(self._f, self._i, int(edge_count), float(last_edge_time), float(frame_time),
                                   self._out):
            return None
        t, speed, accel, _, stale = self._out.tolist()
        return Estimate(t, speed, accel, source="encoder", stale=stale != 0.0)

    def run_batch(self, edge_count, last_edge_time, frame_time) -> dict[str, np.ndarray]:
        """Feed whole arrays from the current state through the njit driver (one row per frame, NaN where
        ``update`` would have returned None)."""
        from .dispatch_encoder import encoder_batch   # here: dispatch_encoder imports every kernel module
        count = np.ascontiguousarray(edge_count, dtype=np.int64)
        le = np.ascontiguousarray(last_edge_time, dtype=float)
        ft = np.ascontiguousarray(frame_time, dtype=float)
        if not len(count) == len(le) == len(ft):
            raise ValueError(f"edge_count, last_edge_time and frame_time must have one entry per frame, "
                             f"got {len(count)}, {len(le)}, {len(ft)}")
        rows = np.empty((len(count), EST_SIZE))
        encoder_batch(self.kind, self._f, self._i, count, le, ft, rows)
        return {"t": rows[:, EST_T].copy(), "speed": rows[:, EST_SPEED].copy(),
                "accel": rows[:, EST_ACCEL].copy(), "radius": rows[:, EST_RADIUS].copy(),
                "stale": rows[:, EST_STALE] == 1.0}

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, **params) -> dict[str, np.ndarray]:
        return cls(**params).run_batch(edge_count, last_edge_time, frame_time)


# ----------------------------------------------------------------------------- mt and dlmt
# state of one mt/dlmt instance: i slots ...
MT_PPR, MT_CALC, MT_DIVISIONLESS, MT_FRAMES, MT_HAVE_REF, MT_REF_COUNT, MT_REF_VALID, MT_HAVE_LAST = range(8)
MT_I_SIZE = 8
# ... and f slots
MT_INV_TS, MT_REF_TIME, MT_REF_FT, MT_LAST_T, MT_LAST_SPEED, MT_LAST_ACCEL = range(6)
MT_F_SIZE = 6


def build_mt(ppr: int = 48, calc_frames: int = 2, divisionless: bool = False,
             frame_period: float = FRAME_PERIOD) -> tuple[np.ndarray, np.ndarray]:
    """State of ``mt`` (or ``dlmt`` with ``divisionless``), as after ``reset_mt``."""
    ppr = _check_ppr(ppr)
    calc_frames = _check_calc_frames(calc_frames)
    if not frame_period > 0:
        raise ValueError(f"frame_period must be > 0 s, got {frame_period!r}")
    f = np.zeros(MT_F_SIZE)
    i = np.zeros(MT_I_SIZE, dtype=np.int64)
    i[MT_PPR], i[MT_CALC], i[MT_DIVISIONLESS] = ppr, calc_frames, int(bool(divisionless))
    f[MT_INV_TS] = 1.0 / (calc_frames * float(frame_period))   # dlmt's one stored constant 1 / T_s
    reset_mt(f, i)
    return f, i


@njit
def reset_mt(f, i):
    i[MT_FRAMES] = 0
    i[MT_HAVE_REF] = 0      # no reference edge yet
    i[MT_REF_COUNT] = 0
    i[MT_REF_VALID] = 0     # the first frame's LastEdgeTime may predate any counted edge
    i[MT_HAVE_LAST] = 0
    f[MT_REF_TIME] = 0.0
    f[MT_REF_FT] = 0.0
    f[MT_LAST_T] = math.nan
    f[MT_LAST_SPEED] = math.nan
    f[MT_LAST_ACCEL] = math.nan


@njit
def _mt_set_ref(f, i, edge_count, last_edge_time, frame_time):
    i[MT_REF_COUNT] = edge_count
    f[MT_REF_TIME] = last_edge_time
    f[MT_REF_FT] = frame_time


@njit
def _mt_hold(f, i, out):
    """A calculation found no new edge: the last value again, marked stale (nothing before the first)."""
    if not i[MT_HAVE_LAST]:
        return False
    return _emit(out, f[MT_LAST_T], f[MT_LAST_SPEED], f[MT_LAST_ACCEL], True)


@njit
def update_mt(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into mt/dlmt; True at a calculation (every ``calc_frames`` frames) with a value."""
    i[MT_FRAMES] += 1
    if not i[MT_HAVE_REF]:
        i[MT_HAVE_REF] = 1
        _mt_set_ref(f, i, edge_count, last_edge_time, frame_time)
        return False
    if i[MT_FRAMES] % i[MT_CALC]:
        return False                                  # between calculations: nothing new
    x = edge_count - i[MT_REF_COUNT]
    t_mt = last_edge_time - f[MT_REF_TIME]
    if x <= 0 or t_mt <= 0.0:
        return _mt_hold(f, i, out)                    # no edge in this calculation period
    if not i[MT_REF_VALID]:
        # first period with an edge: its last edge is the first trustworthy reference
        _mt_set_ref(f, i, edge_count, last_edge_time, frame_time)
        i[MT_REF_VALID] = 1
        return _mt_hold(f, i, out)
    if i[MT_DIVISIONLESS]:
        # dlmt: 1 / T_MT ~ (2 - T_MT / T_s) / T_s, first order about T_s
        k = 2.0 * math.pi * x / i[MT_PPR] * f[MT_INV_TS]
        speed = k * (2.0 - t_mt * f[MT_INV_TS])
    else:
        speed = 2.0 * math.pi * x / (i[MT_PPR] * t_mt)           # eq. 13
    t = last_edge_time - 0.5 * t_mt
    # eq. 12 with the calculation frequency measured between the two updates
    dt = frame_time - f[MT_REF_FT]
    accel = (speed - f[MT_LAST_SPEED]) / dt if i[MT_HAVE_LAST] and dt > 0.0 else math.nan
    _mt_set_ref(f, i, edge_count, last_edge_time, frame_time)
    i[MT_HAVE_LAST] = 1
    f[MT_LAST_T], f[MT_LAST_SPEED], f[MT_LAST_ACCEL] = t, speed, accel
    return _emit(out, t, speed, accel, False)


class MTMethod(KernelEncoder):
    """MT method (``mt``), one calculation per ``calc_frames`` ENC frames (default 2 = 100 Hz at 5 ms frames).

    omega_MT = 2 pi x / (N T_MT) (eq. 13): x is the number of edges since the last
    calculation period that saw an edge, T_MT the time between that period's last
    edge and the newest edge, N the pulses per revolution. Acceleration by the
    two-point rule of eq. 12. ``update`` returns None between calculations (nothing new).

    Known failure, kept visible on purpose: when a calculation finds no new edge (wheel
    crawling or locked) MT has nothing to divide and *holds its last value*, marked
    ``stale`` so the pipeline can flag it instead of believing it.
    """

    name = "mt"
    kind = K_MT
    _update_kernel = staticmethod(update_mt)
    _reset_kernel = staticmethod(reset_mt)

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        self.calc_frames = _check_calc_frames(calc_frames)
        self._adopt(*build_mt(self.ppr, self.calc_frames))

    @property
    def nominal_delay_s(self) -> float:
        # The value describes the middle of T_MT, which ends at the newest edge; at
        # speed that is about half a calculation period (5 ms at 100 Hz).
        return 0.5 * self.calc_frames * FRAME_PERIOD


class DLMTMethod(MTMethod):
    """Divisionless MT method (``dlmt``): MT's x and T_MT, no division by T_MT.

    omega = (2 pi x / (N T_s)) (2 - T_MT / T_s), the first-order expansion of eq. 13
    about the nominal calculation period T_s = calc_frames * frame_period (see the
    module docstring). Same references, holds and eq.-12 acceleration as ``mt`` (one
    kernel, ``update_mt``); deliberately *no* correction for periods without edges, so the
    method's known failure -- large fluctuations (0, then negative values) at low speed,
    Alcazar Vargas et al. sec. 3.1, Figs. 6-7 -- stays visible.
    """

    name = "dlmt"
    kind = K_DLMT

    def __init__(self, ppr: int = 48, calc_frames: int = 2, frame_period: float = FRAME_PERIOD):
        if not frame_period > 0:
            raise ValueError(f"frame_period must be > 0 s, got {frame_period!r}")
        self.frame_period = float(frame_period)
        EncoderEstimator.__init__(self, ppr)
        self.calc_frames = _check_calc_frames(calc_frames)
        self._adopt(*build_mt(self.ppr, self.calc_frames, divisionless=True, frame_period=self.frame_period))
        self._inv_ts = float(self._f[MT_INV_TS])


class MMethod(_Holding, EncoderEstimator):
    """M method (``m``): edges counted in the calculation period, omega = 2 pi n_M / (N T_calc).

    T_calc is measured from the frame times (ECU clock). The value is the mean speed
    over the period, so it describes the period's middle: ``t = frame_time - T_calc/2``.
    Known failures kept visible: quantisation of 2 pi / (N T_calc) and 0 when no edge
    falls in the period (a fresh value, not stale: the method really says 0).
    """

    name = "m"

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        self.calc_frames = _check_calc_frames(calc_frames)
        self.reset()

    @property
    def nominal_delay_s(self) -> float:
        # Middle of the period, measured from the frame time that closes it.
        return 0.5 * self.calc_frames * FRAME_PERIOD

    def reset(self) -> None:
        self._frames = 0
        self._ref = None            # (edge count, frame time) at the previous calculation point
        self._last: Estimate | None = None

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        self._frames += 1
        if self._ref is None:
            self._ref = (edge_count, frame_time)
            return None
        if self._frames % self.calc_frames:
            return self._hold()
        c0, f0 = self._ref
        period = frame_time - f0
        speed = 2.0 * math.pi * (edge_count - c0) / (self.ppr * period)
        accel = float("nan") if self._last is None else (speed - self._last.speed) / period   # eq. 12
        self._ref = (edge_count, frame_time)
        self._last = Estimate(frame_time - 0.5 * period, speed, accel, source="encoder")
        return self._last

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, calc_frames: int = 2):
        count = np.asarray(edge_count, dtype=np.int64)
        ft = np.asarray(frame_time, dtype=float)
        n = len(count)
        calc = np.arange(calc_frames - 1, n, calc_frames)
        calc = calc[calc > 0]
        if not len(calc):
            return _hold_frames(n, calc, [], [], [])
        pts = np.concatenate(([0], calc))
        period = np.diff(ft[pts])
        speed = 2.0 * np.pi * np.diff(count[pts]) / (ppr * period)
        accel = np.concatenate(([np.nan], np.diff(speed) / period[1:])) if len(speed) else speed
        return _hold_frames(n, calc, ft[calc] - 0.5 * period, speed, accel)


class TMethod(_Holding, EncoderEstimator):
    """T method (``t``) at frame granularity: omega = 2 pi x / (N T_T).

    T_T is the time between the last two edges of the current calculation period
    whose times are known, i.e. the last edges of its two most recent frames that
    saw edges, and x >= 1 the edges between them (x = 1 gives the paper's T method
    exactly; see the module docstring for why consecutive pulses are not available).
    0 when fewer than two such edges fall in the period (the paper's failure: it
    needs at least two edges per period). The value describes the middle of T_T.
    The first period after a reset is incomplete (its first frame is only the
    reference) and gives no output.
    """

    name = "t"

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        # One frame per period reports one edge time: two known edges need >= 2 frames.
        self.calc_frames = _check_calc_frames(calc_frames, minimum=2)
        self.reset()

    @property
    def nominal_delay_s(self) -> float:
        # Middle of T_T, which at speed spans the last frame of the period (half a frame
        # before its last edge); at low speed it spans up to the whole period.
        return 0.5 * FRAME_PERIOD

    def reset(self) -> None:
        self._frames = 0
        self._prev_count = None
        self._pa = None             # second-to-last known edge of the period (count, time)
        self._pb = None             # last known edge of the period
        self._prev_calc_ft = None
        self._warm = False          # True once a complete period has started
        self._last: Estimate | None = None

    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        self._frames += 1
        if self._prev_count is None:
            self._prev_count = edge_count
            return None
        if edge_count > self._prev_count:
            self._pa, self._pb = self._pb, (edge_count, last_edge_time)
        self._prev_count = edge_count
        if self._frames % self.calc_frames:
            return self._hold()
        pa, pb = self._pa, self._pb
        self._pa = self._pb = None            # the next period starts empty
        prev_ft, self._prev_calc_ft = self._prev_calc_ft, frame_time
        if not self._warm:
            self._warm = True
            return None
        period = frame_time - prev_ft
        if pa is not None:
            span = pb[1] - pa[1]
            speed = 2.0 * math.pi * (pb[0] - pa[0]) / (self.ppr * span)
            t = pb[1] - 0.5 * span
        else:
            speed, t = 0.0, frame_time - 0.5 * period
        accel = float("nan") if self._last is None else (speed - self._last.speed) / period   # eq. 12
        self._last = Estimate(t, speed, accel, source="encoder")
        return self._last

    @classmethod
    def batch(cls, edge_count, last_edge_time, frame_time, ppr: int = 48, calc_frames: int = 2):
        calc_frames = _check_calc_frames(calc_frames, minimum=2)
        count = np.asarray(edge_count, dtype=np.int64)
        le = np.asarray(last_edge_time, dtype=float)
        ft = np.asarray(frame_time, dtype=float)
        n = len(count)
        calc = np.arange(calc_frames - 1, n, calc_frames)
        calc = calc[calc > 0]
        if len(calc) < 2:
            return _hold_frames(n, np.zeros(0, int), [], [], [])
        idx = np.arange(n)
        pulse = np.zeros(n, dtype=bool)
        pulse[1:] = np.diff(count) > 0
        last_pulse = np.maximum.accumulate(np.where(pulse, idx, -1))   # newest frame with edges, <= i
        before = np.concatenate(([-1], last_pulse[:-1]))               # ... strictly before i
        start = calc[:-1]                   # the period (start, end] of each output
        end = calc[1:]
        b = last_pulse[end]
        a = np.where(b >= 0, before[np.maximum(b, 0)], -1)
        ok = (a > start) & (b > start)
        a_, b_ = np.maximum(a, 0), np.maximum(b, 0)
        span = le[b_] - le[a_]
        with np.errstate(divide="ignore", invalid="ignore"):
            speed = np.where(ok, 2.0 * np.pi * (count[b_] - count[a_]) / (ppr * np.where(ok, span, 1.0)), 0.0)
        period = ft[end] - ft[start]
        t = np.where(ok, le[b_] - 0.5 * span, ft[end] - 0.5 * period)
        accel = np.concatenate(([np.nan], np.diff(speed) / period[1:]))
        return _hold_frames(n, end, t, speed, accel)
