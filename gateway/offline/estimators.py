"""Whole-record estimator runs for the fast path, one adapter per supported estimator class.

Each adapter takes the *pipeline's own* estimator object (built by
``WheelPipeline`` exactly as in the streaming path) and returns, per input
sample (Sin-Cos) or frame (encoder), what ``update`` would have returned:
arrays ``t``, ``speed``, ``accel``, ``radius``, ``stale`` (``t`` NaN = None).
They use the estimator's ``batch`` (same numbers as ``update``, per the
estimator contract), except where that batch is itself a per-sample Python loop
(the phase tracker of ``phase-fit``), which is replaced by a vectorised form
that is verified to take the same unwrapping decision at every sample.

Supported: ``phase-fit`` and ``sg`` (Sin-Cos), ``mt``, ``m``, ``t``, ``dlmt``
(tone wheel). Anything else -> ``Unsupported`` -> the caller falls back to the
streaming path. Every adapter is spot-checked at run time against the real
streaming ``update`` on the first ``SPOT_SAMPLES`` inputs (and Sin-Cos ones also
on a window in the middle of the record): a mismatch also means fallback.
"""
from __future__ import annotations

import copy
import math

import numpy as np

from ..estimators.phase import TWO_PI, PhaseTracker, UnwrappedPhaseFit
from ..estimators.savgol import SavitzkyGolaySinCos
from ..estimators.tonewheel import DLMTMethod, MMethod, MTMethod, TMethod

SPOT_SAMPLES = 256        # inputs compared against the streaming estimator
REL_TOL = 1e-9            # relative agreement required (last-bit differences of BLAS reductions only)
UNWRAP_MARGIN = 1e-6      # rad: an innovation this close to +-pi is "too close to call"


class Unsupported(Exception):
    pass


class SpotCheckFailed(Exception):
    pass


def _rows(n):
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    return out


def _compare(fast: dict, ref: dict, lo: int, hi: int, what: str) -> None:
    for k in ("t", "speed", "accel", "radius"):
        a, b = fast[k][lo:hi], ref[k][lo:hi]
        na, nb = np.isnan(a), np.isnan(b)
        if not np.array_equal(na, nb):
            raise SpotCheckFailed(f"{what}: {k} is None/NaN at different inputs than the streaming estimator")
        ok = ~na
        if ok.any() and np.any(np.abs(a[ok] - b[ok]) > REL_TOL * np.maximum(1.0, np.abs(b[ok]))):
            i = int(np.flatnonzero(np.abs(a[ok] - b[ok]) > REL_TOL * np.maximum(1.0, np.abs(b[ok])))[0])
            raise SpotCheckFailed(f"{what}: {k} differs from the streaming estimator ({a[ok][i]!r} vs {b[ok][i]!r})")
    if not np.array_equal(fast["stale"][lo:hi], ref["stale"][lo:hi]):
        raise SpotCheckFailed(f"{what}: stale flags differ from the streaming estimator")


def _stream(est, *cols, start=0, stop=None):
    """The real streaming estimator (a fresh copy) over inputs [start, stop)."""
    e = copy.deepcopy(est)
    e.reset()
    n = len(cols[0])
    stop = n if stop is None else min(stop, n)
    out = _rows(n)
    for i in range(start, stop):
        r = e.update(*(c[i] for c in cols))
        if r is not None:
            out["t"][i], out["speed"][i], out["accel"][i], out["radius"][i] = r.t, r.speed, r.accel, r.radius
            out["stale"][i] = r.stale
    return out


# ---------------------------------------------------------------- Sin-Cos
def unwrap_vectorised(sin: np.ndarray, cos: np.ndarray, tracker: PhaseTracker):
    """``PhaseTracker`` over whole arrays without a Python loop, or None when it cannot be verified.

    The tracker's phase is atan2 + 2 pi K with K chosen so that the phase lies within pi of the prediction
    phase[n-1] + step[n-1], step being the exponential average (gain g) of the innovations. Candidate K from
    the plain nearest-increment rule, the step from that phase (a linear first-order filter), then the check
    that every innovation is within pi - UNWRAP_MARGIN of 0 - in which case the tracker takes the same
    decisions (by induction) and the phases agree to rounding. Samples below min_radius (coasting) are not
    handled: None."""
    s = np.asarray(sin, float)
    c = np.asarray(cos, float)
    n = len(s)
    r = np.hypot(c, s)
    if n == 0:
        return np.zeros(0), r
    mr = tracker.min_radius
    if np.any(r < mr + 1e-9) or np.any(r <= 0.0):
        return None
    a = np.arctan2(s, c)
    da = np.diff(a)
    k = -np.rint(da / TWO_PI)          # nearest increment
    inc = da + k * TWO_PI
    K = np.concatenate(([0.0], np.cumsum(k)))
    ph = a + K * TWO_PI
    g = tracker.gain
    big = float(np.max(np.abs(inc))) if len(inc) else 0.0
    # |step| <= max|inc| (an exponential average), so |innov| <= 2 max|inc|: nothing to check when small
    if 2.0 * big > math.pi - UNWRAP_MARGIN:
        # step[n] = (1 - g) step[n-1] + g inc[n],  step[0] = 0
        step = np.concatenate(([0.0], first_order_filter(g * inc, 1.0 - g)))
        innov = inc - step[:-1]
        if np.any(np.abs(innov) > math.pi - UNWRAP_MARGIN):
            return None
    return ph, r, inc


def first_order_filter(x: np.ndarray, a: float, block: int = 64) -> np.ndarray:
    """y[n] = a y[n-1] + x[n], y[-1] = 0, for 0 <= a <= 1 (blocked: a B x B matrix product per block, then one
    carry per block). scipy.signal.lfilter would do, but importing scipy.signal costs seconds."""
    n = len(x)
    if n == 0:
        return np.zeros(0)
    nb = -(-n // block)
    X = np.zeros(nb * block)
    X[:n] = x
    X = X.reshape(nb, block)
    k = np.arange(block)
    Lm = np.where(k[:, None] >= k[None, :], a ** np.maximum(k[:, None] - k[None, :], 0), 0.0)
    local = X @ Lm.T                                # within-block response from zero state
    aB = a ** block
    ends = local[:, -1].tolist()
    carry = [0.0] * nb
    c = 0.0
    for b in range(nb):                             # state entering block b
        carry[b] = c
        c = aB * c + ends[b]
    y = local + np.asarray(carry)[:, None] * (a ** (k + 1))[None, :]
    return y.ravel()[:n]


class PhaseFitAdapter:
    """``phase-fit``: vectorised unwrap, then the estimator's kernels as FIR filters, evaluated at the
    requested samples only (the pipeline asks for one estimate per frame, after its second sample).

    The windowed dot products sum_k kv[k] (phi[n-L+1+k] - phi[n]) are rewritten over the phase
    increments d[j] = phi[j] - phi[j-1] (small numbers, so no cancellation against the large absolute
    phase): -sum_m C[m] d[n-L+2+m] with C = cumsum(kv). Values agree with ``update`` to the rounding of
    the streaming path's own absolute phase (checked at run time by ``spot_check``)."""

    kind = "sincos"

    def __init__(self, est: UnwrappedPhaseFit):
        self.est = est
        self.name = est.name
        self.notes: list[str] = []

    def run(self, t, sin, cos, at) -> dict:
        est = self.est
        v = unwrap_vectorised(sin, cos, est._tracker)
        if v is None:
            from ..estimators.phase import unwrap_phase
            self.notes.append("phase unwrap: exact per-sample tracker (vectorised form could not be verified)")
            ph, r = unwrap_phase(sin, cos, est._tracker.min_radius, est._tracker.gain)
            inc = np.diff(ph)
        else:
            ph, r, inc = v
        self._phase_scale = float(np.max(np.abs(ph))) if len(ph) else 0.0
        at = np.asarray(at)
        n, w = len(t), est.window
        out = _rows(len(at))
        ok = at >= w - 1
        a = at[ok]
        if len(a):
            d = np.concatenate(([0.0], inc))          # d[j] = phi[j] - phi[j-1]
            for key, kern in (("speed", est.kv), ("accel", est.ka)):
                L = len(kern)
                C = np.cumsum(kern)[:-1]                # C[m] = kern[0] + ... + kern[m]
                # window of d ending at n: d[n-L+2 .. n]; value = -sum_m C[m] d[n-L+2+m] = -corr[n-L+2]
                corr = np.convolve(d, C[::-1], mode="valid")
                out[key][ok] = -corr[a - (L - 2)]
            k0 = int(math.floor(est.lag))
            f = est.lag - k0
            ra = r[a - k0]
            out["radius"][ok] = ra if f == 0.0 else ra + f * (r[a - k0 - 1] - ra)
            out["t"][ok] = np.asarray(t, float)[a] - est.delay_s
        return out

    def spot_check(self, t, sin, cos, at, rows) -> None:
        n = len(t)
        k = min(n, SPOT_SAMPLES)
        ref = _stream(self.est, t, sin, cos, stop=k)
        sel = np.flatnonzero(np.asarray(at) < k)
        _compare(_subset(rows, sel), _subset(ref, np.asarray(at)[sel]), 0, len(sel),
                 f"{self.name} (first {k} samples)")
        w = self.est.window
        if n > 4 * SPOT_SAMPLES:
            m = (n // 2) & ~1
            ref = _stream(self.est, t, sin, cos, start=m, stop=m + SPOT_SAMPLES)
            sel = np.flatnonzero((np.asarray(at) >= m + w - 1) & (np.asarray(at) < m + SPOT_SAMPLES))
            ra = _subset(ref, np.asarray(at)[sel])
            # a fresh tracker started mid-record unwraps to the same phase up to 2 pi K, so speed and accel agree
            # up to the rounding of the (large) absolute phase of the whole record: |kernel|_1 * ulp(phase)
            ulp = 64 * np.finfo(float).eps * max(1.0, getattr(self, "_phase_scale", 1.0))
            for key, kern in (("speed", self.est.kv), ("accel", self.est.ka), ("radius", None)):
                a, b = rows[key][sel], ra[key]
                tol = REL_TOL * np.maximum(1.0, np.abs(b)) + (0.0 if kern is None else ulp * np.abs(kern).sum())
                if np.any(np.abs(a - b) > tol) or np.isnan(a).any():
                    raise SpotCheckFailed(f"{self.name}: {key} differs from the streaming estimator mid-record")


def _subset(rows: dict, idx) -> dict:
    return {k: v[idx] for k, v in rows.items()}


class SavgolAdapter:
    kind = "sincos"

    def __init__(self, est: SavitzkyGolaySinCos):
        self.est = est
        self.name = est.name
        self.notes: list[str] = []

    def run(self, t, sin, cos, at) -> dict:
        e = self.est
        rows = type(e).batch(t, sin, cos, sample_rate=e.sample_rate, periods=e.periods, side_points=e.side_points,
                             order=e.order)
        return _subset(rows, np.asarray(at))

    def spot_check(self, t, sin, cos, at, rows) -> None:
        at = np.asarray(at)
        n = len(t)
        k = min(n, SPOT_SAMPLES)
        sel = np.flatnonzero(at < k)
        ref = _stream(self.est, t, sin, cos, stop=k)
        _compare(_subset(rows, sel), _subset(ref, at[sel]), 0, len(sel), f"{self.name} (first {k} samples)")
        if n > 4 * SPOT_SAMPLES:
            m = n // 2
            ref = _stream(self.est, t, sin, cos, start=m, stop=m + SPOT_SAMPLES)
            sel = np.flatnonzero((at >= m + self.est.window - 1) & (at < m + SPOT_SAMPLES))
            _compare(_subset(rows, sel), _subset(ref, at[sel]), 0, len(sel), f"{self.name} (mid-record)")


# ---------------------------------------------------------------- tone wheel
class ToneWheelAdapter:
    kind = "encoder"

    def __init__(self, est):
        self.est = est
        self.name = est.name
        self.notes: list[str] = []

    def params(self) -> dict:
        e = self.est
        p = {"ppr": e.ppr, "calc_frames": e.calc_frames}
        if isinstance(e, DLMTMethod):
            p["frame_period"] = e.frame_period
        return p

    def run(self, edge_count, last_edge_time, frame_time) -> dict:
        return type(self.est).batch(edge_count, last_edge_time, frame_time, **self.params())

    def spot_check(self, edge_count, last_edge_time, frame_time, rows) -> None:
        k = min(len(edge_count), SPOT_SAMPLES)
        ec = [int(x) for x in edge_count[:k]]
        le, ft = last_edge_time[:k].tolist(), frame_time[:k].tolist()
        ref = _stream(self.est, ec, le, ft)
        _compare({key: v[:k] for key, v in rows.items()}, ref, 0, k, f"{self.name} (first {k} frames)")


ADAPTERS = {
    UnwrappedPhaseFit: PhaseFitAdapter,
    SavitzkyGolaySinCos: SavgolAdapter,
    MTMethod: ToneWheelAdapter,
    DLMTMethod: ToneWheelAdapter,
    MMethod: ToneWheelAdapter,
    TMethod: ToneWheelAdapter,
}


def adapter_for(est):
    """The adapter for the pipeline's estimator object, or ``Unsupported`` (exact class match only: a subclass
    may change the arithmetic)."""
    cls = ADAPTERS.get(type(est))
    if cls is None:
        raise Unsupported(f"estimator {getattr(est, 'name', type(est).__name__)!r} has no fast-path adapter")
    return cls(est)
