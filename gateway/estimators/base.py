"""The estimator interface shared by every method.

Every estimator is a pure object: it never touches a bus, a clock or a file.
A *Sin-Cos* estimator is stepped once per ADC sample, an *encoder* estimator
once per ENC frame; each also has a batch function over numpy arrays that gives
the same numbers (see ``tests/test_estimators_*.py``).

Times are in seconds on the *sensor ECU's* clock (sample index / sample rate
for Sin-Cos, the 1 MHz counter for the tone wheel); the pipeline maps them to
the bus clock. ``Estimate.t`` is the instant the value describes, so that
``age = t_now - Estimate.t`` is the honest delay of the output.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Estimate:
    """One output of an estimator.

    t        instant (sensor clock, s) that speed and accel refer to
    speed    wheel angular speed, rad/s (mechanical, signed where the sensor knows the sign)
    accel    wheel angular acceleration, rad/s^2 (NaN when the method has none yet)
    radius   Sin-Cos radius sqrt(x^2 + y^2) in V at ``t`` (NaN for encoders)
    source   "sincos" or "encoder" (the fused estimator says which one it used)
    stale    True when the method is holding an old value (e.g. MT with no new edge)
    """

    t: float
    speed: float
    accel: float
    radius: float = float("nan")
    source: str = "sincos"
    stale: bool = False


def ms(seconds: float, digits: int = 6) -> str:
    """A delay as the user writes it: ``5 ms``, ``2.5 ms`` (``digits`` significant digits)."""
    return f"{seconds * 1e3:.{digits}g} ms"


def no_choosable_delay(name: str, why: str, delay, accel_delay) -> dict:
    """``delay_parameters`` of an estimator whose delay is not a parameter: {} when none is asked for."""
    for key, value in (("delay", delay), ("accel-delay", accel_delay)):
        if value is not None:
            raise ValueError(f"estimator {name}: {key} = {ms(value)} cannot be given; {why}")
    return {}


def one_delay_for_both(name: str, delay, accel_delay, gives) -> float | None:
    """The one delay of an estimator that gives speed and acceleration at the same instant: ``delay``, or
    ``accel_delay`` when only that is given; an error when both are given and differ (beyond 1 ns)."""
    if delay is not None and accel_delay is not None and abs(delay - accel_delay) > 1e-9:
        raise ValueError(f"estimator {name}: accel-delay = {ms(accel_delay)} cannot differ from delay = "
                         f"{ms(delay)}; {name} gives speed and acceleration from one {gives} "
                         f"(accel-delay = delay)")
    return delay if delay is not None else accel_delay


class KernelState:
    """The state arrays of an estimator whose arithmetic is its module's njit kernel (docs/engine.md):
    subclasses set ``kind`` (kinds.py) and ``_reset_kernel`` and adopt the (f, i) of ``build_<kind>``."""

    kind: int = 0
    _reset_kernel = None      # staticmethod(reset_<kind>)

    def _adopt(self, f: np.ndarray, i: np.ndarray) -> None:
        from .kinds import EST_SIZE
        self._f, self._i = f, i
        self._out = np.empty(EST_SIZE)

    def reset(self) -> None:
        self._reset_kernel(self._f, self._i)


class SinCosEstimator(ABC):
    """Streaming estimator fed with Sin-Cos ADC samples at a fixed sample rate."""

    sensor = "sincos"
    #: delay between the newest sample and ``Estimate.t``, seconds (declared, constant)
    delay_s: float = 0.0

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1):
        if sample_rate <= 0:
            raise ValueError(f"sample_rate must be > 0 Hz, got {sample_rate!r}")
        if int(periods) != periods or periods < 1:
            raise ValueError(f"periods must be an integer >= 1, got {periods!r}")
        self.sample_rate = float(sample_rate)
        self.dt = 1.0 / self.sample_rate
        self.periods = int(periods)

    @property
    def warmup_samples(self) -> int:
        """Samples needed after a reset before the first estimate."""
        return 1

    @classmethod
    def delay_parameters(cls, delay: float | None, accel_delay: float | None,
                         sample_rate: float = 1000.0) -> dict:
        """Constructor parameters that give speed ``delay`` and acceleration ``accel_delay`` (s; None: the
        estimator's own); ValueError naming the estimator, the value and what it can give. Subclasses with
        a window or a bandwidth map the delays onto it."""
        return no_choosable_delay(cls.name, "its delay is not a parameter", delay, accel_delay)

    @abstractmethod
    def reset(self) -> None:
        """Forget all history (after a gap the pipeline cannot bridge)."""

    @abstractmethod
    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        """Take one sample taken at sensor time ``t``; return the newest estimate or None while warming up."""

    def push(self, t: float, sin: float, cos: float) -> None:
        """Take one sample without asking for an estimate. The pipeline pushes both samples of a frame
        and calls ``estimate`` once: window methods override both so that only asked-for estimates
        are computed; recursive ones (PLL, filters) keep this default, which steps ``update``."""
        self._latest = self.update(t, sin, cos)

    def estimate(self) -> Estimate | None:
        """The estimate for the newest pushed sample (same value ``update`` would have returned)."""
        return getattr(self, "_latest", None)

    @classmethod
    @abstractmethod
    def batch(cls, t: np.ndarray, sin: np.ndarray, cos: np.ndarray, **params) -> dict[str, np.ndarray]:
        """Whole-record form: returns arrays ``t``, ``speed``, ``accel``, ``radius`` (NaN during warm-up),
        one entry per input sample, equal to what ``update`` returns sample by sample."""


class EncoderEstimator(ABC):
    """Streaming estimator fed with tone-wheel ENC frames (edge count and edge time stamps)."""

    sensor = "encoder"

    def __init__(self, ppr: int = 48):
        if int(ppr) != ppr or ppr < 1:
            raise ValueError(f"ppr must be an integer >= 1, got {ppr!r}")
        self.ppr = int(ppr)

    @property
    def nominal_delay_s(self) -> float:
        """Typical delay of the estimate; for edge-based methods it depends on speed (see each class)."""
        return 0.0

    @property
    def nominal_accel_delay_s(self) -> float:
        """Typical delay of the acceleration (the speed's unless a method says otherwise)."""
        return self.nominal_delay_s

    @classmethod
    def delay_parameters(cls, delay: float | None, accel_delay: float | None,
                         sample_rate: float = 1000.0) -> dict:
        """As ``SinCosEstimator.delay_parameters``."""
        return no_choosable_delay(cls.name, "its delay is set by the edge times, not by a parameter", delay,
                                  accel_delay)

    @abstractmethod
    def reset(self) -> None:
        ...

    @abstractmethod
    def update(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        """Take one ENC frame: unwrapped edge count, ECU time of its last edge and of the frame (s)."""

    @classmethod
    @abstractmethod
    def batch(cls, edge_count: np.ndarray, last_edge_time: np.ndarray, frame_time: np.ndarray,
              **params) -> dict[str, np.ndarray]:
        """Whole-record form, one entry per frame: ``t``, ``speed``, ``accel``, ``stale``."""


def run_streaming(est, *columns) -> dict[str, np.ndarray]:
    """Feed arrays to a streaming estimator row by row and stack the results like ``batch`` does."""
    n = len(columns[0])
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    for i in range(n):
        e = est.update(*(float(c[i]) for c in columns))
        if e is not None:
            out["t"][i], out["speed"][i], out["accel"][i], out["radius"][i] = e.t, e.speed, e.accel, e.radius
            out["stale"][i] = e.stale
    return out
