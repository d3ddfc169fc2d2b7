"""The thin Python face of a Sin-Cos estimator kernel (docs/engine.md): holds the state arrays (f, i),
calls the module's njit ``push``/``estimate``/``reset`` and, for ``batch``, the njit driver loop
``dispatch_sincos.sincos_batch`` over the same kernels. No arithmetic of its own."""
from __future__ import annotations

import numpy as np

from ..engine._jit import njit_noalloc
from .base import Estimate, KernelState, SinCosEstimator
from .kinds import EST_ACCEL, EST_RADIUS, EST_SIZE, EST_SPEED, EST_STALE, EST_T


def check_rate_and_periods(sample_rate, periods) -> tuple[float, int]:
    """The parameters every Sin-Cos kernel's build takes, validated: (sample rate Hz, periods)."""
    if not sample_rate > 0:
        raise ValueError(f"sample_rate must be > 0 Hz, got {sample_rate!r}")
    if int(periods) != periods or periods < 1:
        raise ValueError(f"periods must be an integer >= 1, got {periods!r}")
    return float(sample_rate), int(periods)


@njit_noalloc
def ring_put(f, at, w, k, value):
    """Write slot k of a doubled ring of w entries at f[at:at + 2 w]: the newest w entries are then always
    one contiguous slice (oldest first), whatever k."""
    f[at + k] = value
    f[at + k + w] = value


class KernelSinCos(KernelState, SinCosEstimator):
    """Subclasses set ``kind`` (kinds.py) and the three kernels, and fill ``self._f``, ``self._i`` in
    ``__init__`` from their module's ``build_<kind>``."""

    _push_kernel = None       # staticmethod(push_<kind>)
    _estimate_kernel = None   # staticmethod(estimate_<kind>)

    def push(self, t: float, sin: float, cos: float) -> None:
        # floats here: one compiled signature, whatever numeric types the caller holds
        self._push_kernel(self._f, self._i, float(t), float(sin), float(cos))

    def estimate(self) -> Estimate | None:
        if not self._estimate_kernel(self._f, self._i, self._out):
            return None
        t, speed, accel, radius, stale = self._out.tolist()
        return Estimate(t, speed, accel, radius, "sincos", stale != 0.0)

    def update(self, t: float, sin: float, cos: float) -> Estimate | None:
        self._push_kernel(self._f, self._i, float(t), float(sin), float(cos))
        return self.estimate()

    def run_batch(self, t, sin, cos) -> dict[str, np.ndarray]:
        """Feed whole arrays from the current state through the njit driver (one row per sample)."""
        from .dispatch_sincos import sincos_batch   # here: dispatch_sincos imports every kernel module
        t = np.ascontiguousarray(t, dtype=float)
        s = np.ascontiguousarray(sin, dtype=float)
        c = np.ascontiguousarray(cos, dtype=float)
        rows = np.empty((len(t), EST_SIZE))
        sincos_batch(self.kind, self._f, self._i, t, s, c, rows)
        return {"t": rows[:, EST_T].copy(), "speed": rows[:, EST_SPEED].copy(),
                "accel": rows[:, EST_ACCEL].copy(), "radius": rows[:, EST_RADIUS].copy(),
                "stale": rows[:, EST_STALE] == 1.0}

    @classmethod
    def batch(cls, t, sin, cos, **params) -> dict[str, np.ndarray]:
        return cls(**params).run_batch(t, sin, cos)
