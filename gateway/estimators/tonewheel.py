"""Classic tone-wheel (ABS encoder) speed methods: M, T, MT and divisionless MT.

Alcazar Vargas et al., Sensors 21 (2021) 577, section 3.1, Fig. 5 and eqs. 12-13
(``../shared/papers/sincos-savitzky-golay-wheel-speed.md``). Every method runs at
a calculation period T_calc of ``calc_frames`` ENC frames (default 2 = 10 ms, the
paper's 100 Hz). Between calculations there is nothing new: ``update`` returns None
(the kernel False) and the pipeline keeps the previous estimate, which is *not* stale.
Only a calculation that finds no new edge (mt, dlmt) holds its last value marked stale.

Each method is a module-level njit kernel over two state arrays (docs/engine.md):
``build_<kind>`` in Python, ``reset_<kind>`` and ``update_<kind>`` compiled; the classes
only hold the arrays, and ``batch`` is the driver loop ``dispatch_encoder.encoder_batch``.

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
          the frame reports. Holds (stale) when a calculation period has no edge.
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

import numpy as np

from .base import EncoderEstimator, Estimate, KernelState, ms, no_choosable_delay
from .kinds import EST_ACCEL, EST_RADIUS, EST_SIZE, EST_SPEED, EST_STALE, EST_T, K_DLMT, K_M, K_MT, K_T

FRAME_PERIOD = 0.005   # s, ENC frame period of the ICD

#: the decorator of every encoder kernel: compiled once, kept on disk (NUMBA_DISABLE_JIT=1: plain Python)
from ..engine._jit import njit  # noqa: E402


def _check_calc_frames(calc_frames, minimum=1):
    if isinstance(calc_frames, bool) or int(calc_frames) != calc_frames or calc_frames < minimum:
        raise ValueError(f"calc_frames must be an integer >= {minimum}, got {calc_frames!r}")
    return int(calc_frames)


def _check_ppr(ppr):
    if isinstance(ppr, bool) or int(ppr) != ppr or ppr < 1:
        raise ValueError(f"ppr must be an integer >= 1, got {ppr!r}")
    return int(ppr)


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


@njit
def _held(f, i, out, have, last):
    """The last value again (f[last:last+3] = t, speed, accel, valid when i[have]), marked stale;
    False before the first one."""
    if not i[have]:
        return False
    return _emit(out, f[last], f[last + 1], f[last + 2], True)


@njit
def _fresh(f, i, out, have, last, t, speed, accel):
    """A new value: kept in f[last:last+3] for later holds, and written to ``out``."""
    i[have] = 1
    f[last], f[last + 1], f[last + 2] = t, speed, accel
    return _emit(out, t, speed, accel, False)


class KernelEncoder(KernelState, EncoderEstimator):
    """An encoder estimator whose arithmetic is its module's njit kernel (docs/engine.md).

    Subclasses set ``kind`` (kinds.py), ``_update_kernel`` and ``_reset_kernel`` and adopt the arrays of
    their module's ``build_<kind>``; ``update`` calls the kernel, ``batch`` the njit driver loop
    ``dispatch_encoder.encoder_batch`` over the same kernel."""

    _update_kernel = None     # staticmethod(update_<kind>)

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
    if x <= 0 or not t_mt > 0.0:
        return _held(f, i, out, MT_HAVE_LAST, MT_LAST_T)   # no edge in this calculation period
    if not i[MT_REF_VALID]:
        # first period with an edge: its last edge is the first trustworthy reference
        _mt_set_ref(f, i, edge_count, last_edge_time, frame_time)
        i[MT_REF_VALID] = 1
        return _held(f, i, out, MT_HAVE_LAST, MT_LAST_T)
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
    return _fresh(f, i, out, MT_HAVE_LAST, MT_LAST_T, t, speed, accel)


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

    @property
    def nominal_accel_delay_s(self) -> float:
        # eq. 12 differences two speeds one calculation period apart: half a period older than either
        return self.calc_frames * FRAME_PERIOD

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        """The calculation period: ``calc_frames`` ENC frames give a speed delay of half of it and an
        acceleration delay of all of it (speed 2.5 ms steps, acceleration = 2 x speed)."""
        half = 0.5 * FRAME_PERIOD
        n_speed = None if delay is None else delay / half
        n_accel = None if accel_delay is None else accel_delay / FRAME_PERIOD
        n = n_speed if n_speed is not None else n_accel
        if n is None:
            return {}
        given = ("delay", delay) if n_speed is not None else ("accel-delay", accel_delay)
        if abs(n - round(n)) > 1e-6 or not 1 <= round(n) <= 200:
            raise ValueError(f"estimator {cls.name}: {given[0]} = {ms(given[1])} cannot be given; it gives a "
                             f"speed delay of half its calculation period, {ms(half)} to {ms(200 * half)} in steps "
                             f"of {ms(half)}, and an acceleration delay of twice that")
        if n_speed is not None and n_accel is not None and abs(n_speed - n_accel) > 1e-6:
            raise ValueError(f"estimator {cls.name}: accel-delay = {ms(accel_delay)} cannot be given with "
                             f"delay = {ms(delay)}; its acceleration delay is twice the speed's "
                             f"({ms(2 * delay)})")
        return {"calc_frames": int(round(n))}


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


# ----------------------------------------------------------------------------- m
M_PPR, M_CALC, M_FRAMES, M_HAVE_REF, M_REF_COUNT, M_HAVE_LAST = range(6)
M_I_SIZE = 6
M_REF_FT, M_LAST_T, M_LAST_SPEED, M_LAST_ACCEL = range(4)
M_F_SIZE = 4


def build_m(ppr: int = 48, calc_frames: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """State of ``m``, as after ``reset_m``."""
    f = np.zeros(M_F_SIZE)
    i = np.zeros(M_I_SIZE, dtype=np.int64)
    i[M_PPR], i[M_CALC] = _check_ppr(ppr), _check_calc_frames(calc_frames)
    reset_m(f, i)
    return f, i


@njit
def reset_m(f, i):
    i[M_FRAMES] = 0
    i[M_HAVE_REF] = 0       # (edge count, frame time) at the previous calculation point
    i[M_REF_COUNT] = 0
    i[M_HAVE_LAST] = 0
    f[M_REF_FT] = 0.0
    f[M_LAST_T] = math.nan
    f[M_LAST_SPEED] = math.nan
    f[M_LAST_ACCEL] = math.nan


@njit
def update_m(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into m; True at each calculation (a fresh value, 0 when no edge fell in the period)."""
    i[M_FRAMES] += 1
    if not i[M_HAVE_REF]:
        i[M_HAVE_REF] = 1
        i[M_REF_COUNT] = edge_count
        f[M_REF_FT] = frame_time
        return False
    if i[M_FRAMES] % i[M_CALC]:
        return False                                  # between calculations: nothing new
    period = frame_time - f[M_REF_FT]
    if not period > 0.0:
        # frame times not increasing (corrupt input): nothing to divide, the last value held
        return _held(f, i, out, M_HAVE_LAST, M_LAST_T)
    speed = 2.0 * math.pi * (edge_count - i[M_REF_COUNT]) / (i[M_PPR] * period)
    accel = (speed - f[M_LAST_SPEED]) / period if i[M_HAVE_LAST] else math.nan     # eq. 12
    i[M_REF_COUNT] = edge_count
    f[M_REF_FT] = frame_time
    return _fresh(f, i, out, M_HAVE_LAST, M_LAST_T, frame_time - 0.5 * period, speed, accel)


class MMethod(KernelEncoder):
    """M method (``m``): edges counted in the calculation period, omega = 2 pi n_M / (N T_calc).

    T_calc is measured from the frame times (ECU clock). The value is the mean speed
    over the period, so it describes the period's middle: ``t = frame_time - T_calc/2``.
    Known failures kept visible: quantisation of 2 pi / (N T_calc) and 0 when no edge
    falls in the period (a fresh value, not stale: the method really says 0).
    """

    name = "m"
    kind = K_M
    _update_kernel = staticmethod(update_m)
    _reset_kernel = staticmethod(reset_m)

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        self.calc_frames = _check_calc_frames(calc_frames)
        self._adopt(*build_m(self.ppr, self.calc_frames))

    @property
    def nominal_delay_s(self) -> float:
        # Middle of the period, measured from the frame time that closes it.
        return 0.5 * self.calc_frames * FRAME_PERIOD

    # the same calculation period as MT sets both delays
    nominal_accel_delay_s = MTMethod.nominal_accel_delay_s
    delay_parameters = classmethod(MTMethod.delay_parameters.__func__)


# ----------------------------------------------------------------------------- t
(T_PPR, T_CALC, T_FRAMES, T_HAVE_PREV, T_PREV_COUNT, T_HAVE_PA, T_PA_COUNT, T_HAVE_PB, T_PB_COUNT, T_WARM,
 T_HAVE_LAST) = range(11)
T_I_SIZE = 11
T_PA_T, T_PB_T, T_PREV_CALC_FT, T_LAST_SPEED = range(4)
T_F_SIZE = 4


def build_t(ppr: int = 48, calc_frames: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """State of ``t``, as after ``reset_t``; one last-edge time per frame, so two known edges need
    ``calc_frames`` >= 2."""
    f = np.zeros(T_F_SIZE)
    i = np.zeros(T_I_SIZE, dtype=np.int64)
    i[T_PPR], i[T_CALC] = _check_ppr(ppr), _check_calc_frames(calc_frames, minimum=2)
    reset_t(f, i)
    return f, i


@njit
def reset_t(f, i):
    i[T_FRAMES] = 0
    i[T_HAVE_PREV] = 0      # edge count of the previous frame
    i[T_PREV_COUNT] = 0
    i[T_HAVE_PA] = 0        # second-to-last known edge of the period (count, time)
    i[T_PA_COUNT] = 0
    i[T_HAVE_PB] = 0        # last known edge of the period
    i[T_PB_COUNT] = 0
    i[T_WARM] = 0           # 1 once a complete period has started
    i[T_HAVE_LAST] = 0
    f[T_PA_T] = 0.0
    f[T_PB_T] = 0.0
    f[T_PREV_CALC_FT] = 0.0
    f[T_LAST_SPEED] = math.nan


@njit
def update_t(f, i, edge_count, last_edge_time, frame_time, out):
    """One ENC frame into t; True at each calculation after the first complete period."""
    i[T_FRAMES] += 1
    if not i[T_HAVE_PREV]:
        i[T_HAVE_PREV] = 1
        i[T_PREV_COUNT] = edge_count
        return False
    if edge_count > i[T_PREV_COUNT]:
        i[T_HAVE_PA], i[T_PA_COUNT], f[T_PA_T] = i[T_HAVE_PB], i[T_PB_COUNT], f[T_PB_T]
        i[T_HAVE_PB], i[T_PB_COUNT], f[T_PB_T] = 1, edge_count, last_edge_time
    i[T_PREV_COUNT] = edge_count
    if i[T_FRAMES] % i[T_CALC]:
        return False                                  # between calculations: nothing new
    pair = i[T_HAVE_PA] == 1
    i[T_HAVE_PA] = 0                                  # the next period starts empty
    i[T_HAVE_PB] = 0
    prev_ft = f[T_PREV_CALC_FT]
    f[T_PREV_CALC_FT] = frame_time
    if not i[T_WARM]:
        i[T_WARM] = 1
        return False
    period = frame_time - prev_ft
    span = f[T_PB_T] - f[T_PA_T]
    if pair and span > 0.0:
        speed = 2.0 * math.pi * (i[T_PB_COUNT] - i[T_PA_COUNT]) / (i[T_PPR] * span)
        t = f[T_PB_T] - 0.5 * span
    else:
        # fewer than two known edges in the period (or two at one instant: corrupt input)
        speed = 0.0
        t = frame_time - 0.5 * period
    accel = (speed - f[T_LAST_SPEED]) / period if i[T_HAVE_LAST] and period > 0.0 else math.nan   # eq. 12
    i[T_HAVE_LAST] = 1
    f[T_LAST_SPEED] = speed
    return _emit(out, t, speed, accel, False)


class TMethod(KernelEncoder):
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
    kind = K_T
    _update_kernel = staticmethod(update_t)
    _reset_kernel = staticmethod(reset_t)

    def __init__(self, ppr: int = 48, calc_frames: int = 2):
        super().__init__(ppr)
        self.calc_frames = _check_calc_frames(calc_frames, minimum=2)
        self._adopt(*build_t(self.ppr, self.calc_frames))

    @property
    def nominal_delay_s(self) -> float:
        # Middle of T_T, which at speed spans the last frame of the period (half a frame
        # before its last edge); at low speed it spans up to the whole period.
        return 0.5 * FRAME_PERIOD

    @property
    def nominal_accel_delay_s(self) -> float:
        # eq. 12 over two speeds one calculation period apart
        return 0.5 * FRAME_PERIOD + 0.5 * self.calc_frames * FRAME_PERIOD

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0) -> dict:
        return no_choosable_delay(cls.name, "its speed describes the last pulse period (half a frame, "
                                  f"{ms(0.5 * FRAME_PERIOD)}) whatever its calculation period", delay, accel_delay)
