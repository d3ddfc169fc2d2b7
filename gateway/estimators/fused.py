"""Fused estimator for a wheel with both a Sin-Cos encoder and a tone wheel (``fused``).

Policy (deliberately simple, every rule visible):

1. **Sin-Cos is the output whenever it is healthy**: its estimate is finite and its
   radius is at least ``los_radius`` (1.0 V, the pipeline's loss-of-signal level).
   That covers standstill, crawl, reversal and lock, where a tone wheel has no edges
   (MT then holds a stale value, Alcazar Vargas et al. 2021 Fig. 15-16) and where the
   Sin-Cos signal is continuous.
2. **The tone wheel is the fallback**: while the Sin-Cos input is unhealthy (radius
   collapsed, estimator warming up after ``reset_sincos``, or no Sin-Cos sample at all
   between more than ``stale_frames`` successive ENC frames - counted, not timed, since
   the clocks cannot be compared) the newest encoder estimate is the output, with
   ``source = "encoder"``.
3. **The tone wheel is a cross-check**: at each fresh (not stale) encoder estimate
   with a healthy Sin-Cos, the speed magnitudes are compared (a tone wheel cannot
   sense direction). ``disagreement`` becomes True after ``agree_frames`` successive
   encoder estimates differing by more than the tolerance, and False at the next
   agreement. It is reported, not acted upon: which sensor is wrong cannot be told
   from two, and the pipeline raises its own SENSOR_DISAGREEMENT fault.

Clocks. The two sensors run on different ECU clocks (Sin-Cos: sample index / 1 kHz;
encoder: its own 1 MHz counter) with an unknown offset, so raw times are never
compared. Each output keeps its own sensor's clock in ``Estimate.t`` and says which in
``source`` (the pipeline maps each to the bus clock). For the cross-check, only ages
measured on one clock are used: the encoder estimate's age ``frame_time - t`` (encoder
clock) and the Sin-Cos estimator's declared delay; the remaining misalignment (arrival
order, frame packing) is bounded by ``max_skew`` and enters the tolerance as
``|accel| * skew``, so a decelerating wheel does not read as a disagreement.

``update_sincos`` returns the Sin-Cos estimate when healthy, else the fallback (or
None); ``update_encoder`` returns None while the Sin-Cos output is healthy (the
previous Sin-Cos estimate stays the best one) and the encoder estimate otherwise.
"""
from __future__ import annotations

import math

import numpy as np

from .base import Estimate


from ..engine._jit import njit_noalloc as njit
from .kinds import EST_RADIUS, EST_SIZE, EST_SPEED

# the policy's state: int64[POLICY_SIZE]
P_SC_OK = 0          # the Sin-Cos input is healthy
P_ENC_SINCE_SC = 1   # ENC frames since the last Sin-Cos sample
P_SOURCE = 2         # which estimate the fused output holds: SRC_*
POLICY_SIZE = 3
SRC_NONE, SRC_SINCOS, SRC_ENCODER = 0, 1, 2


@njit
def _copy(src, dst):
    for k in range(EST_SIZE):   # element by element: a slice-to-slice copy needs numba's runtime
        dst[k] = src[k]


@njit
def fused_on_sincos(p, fu, sc_valid, sc, en_valid, en, los_radius):
    """Rules 1-2 at a Sin-Cos estimate step: Sin-Cos whenever healthy, else the newest tone-wheel estimate.

    ``sc``/``en`` are the two estimators' newest estimates (EST_* slots, ``*_valid`` whether there is one);
    the output goes to ``fu`` and its source to ``p[P_SOURCE]``."""
    p[P_ENC_SINCE_SC] = 0
    ok = sc_valid and math.isfinite(sc[EST_SPEED]) and sc[EST_RADIUS] >= los_radius
    p[P_SC_OK] = 1 if ok else 0
    if ok:
        _copy(sc, fu)
        p[P_SOURCE] = SRC_SINCOS
    elif en_valid:
        _copy(en, fu)
        p[P_SOURCE] = SRC_ENCODER
    else:
        p[P_SOURCE] = SRC_NONE


@njit
def fused_on_encoder(p, fu, new_estimate, en, stale_frames) -> bool:
    """Rule 2 at an ENC frame: the tone wheel's new estimate is the output only while Sin-Cos is unhealthy
    or silent (more than ``stale_frames`` ENC frames without a Sin-Cos sample: counted, not timed, since
    the clocks cannot be compared). True when the output changed to it."""
    p[P_ENC_SINCE_SC] += 1
    if p[P_ENC_SINCE_SC] > stale_frames:
        p[P_SC_OK] = 0
    if new_estimate and p[P_SC_OK] == 0:
        _copy(en, fu)
        p[P_SOURCE] = SRC_ENCODER
        return True
    return False


def _as_row(e):
    from .kinds import EST_ACCEL, EST_STALE, EST_T
    row = np.full(EST_SIZE, np.nan)
    if e is not None:
        row[EST_T], row[EST_SPEED], row[EST_ACCEL], row[EST_RADIUS] = e.t, e.speed, e.accel, e.radius
        row[EST_STALE] = 1.0 if e.stale else 0.0
    return row


class FusedSinCosEncoder:
    """Sin-Cos primary, tone-wheel cross-check and fallback (``fused``)."""

    name = "fused"
    sensor = "both"

    def __init__(self, sample_rate: float = 1000.0, periods: int = 1, ppr: int = 48, sincos: str | None = None,
                 encoder: str | None = None, los_radius: float = 1.0, agree_abs: float = 2.0,
                 agree_rel: float = 0.10, agree_frames: int = 10, max_skew: float = 0.010, stale_frames: int = 2,
                 sincos_params: dict | None = None, encoder_params: dict | None = None):
        from . import DEFAULT_ENCODER, DEFAULT_SINCOS, ESTIMATORS, make_estimator  # registry (no import cycle)
        self.sincos_name = sincos or DEFAULT_SINCOS
        self.encoder_name = encoder or DEFAULT_ENCODER
        if self.sincos_name == self.name or ESTIMATORS.get(self.sincos_name) is None or \
                ESTIMATORS[self.sincos_name].sensor != "sincos":
            raise ValueError(f"sincos = {self.sincos_name!r} is not a Sin-Cos estimator")
        if ESTIMATORS.get(self.encoder_name) is None or ESTIMATORS[self.encoder_name].sensor != "encoder":
            raise ValueError(f"encoder = {self.encoder_name!r} is not an encoder estimator")
        if agree_frames < 1:
            raise ValueError(f"agree_frames must be >= 1, got {agree_frames!r}")
        self.sc = make_estimator(self.sincos_name, sample_rate=sample_rate, periods=periods, **(sincos_params or {}))
        self.enc = make_estimator(self.encoder_name, ppr=ppr, **(encoder_params or {}))
        self.sample_rate, self.periods, self.ppr = float(sample_rate), int(periods), int(ppr)
        self.los_radius = float(los_radius)
        self.agree_abs, self.agree_rel = float(agree_abs), float(agree_rel)
        self.agree_frames = int(agree_frames)
        self.max_skew = float(max_skew)
        if stale_frames < 1:
            raise ValueError(f"stale_frames must be >= 1, got {stale_frames!r}")
        self.stale_frames = int(stale_frames)
        self.delay_s = self.sc.delay_s
        self.accel_delay_s = getattr(self.sc, "accel_delay_s", self.sc.delay_s)
        self.reset()

    @classmethod
    def delay_parameters(cls, delay, accel_delay, sample_rate: float = 1000.0, sincos: str | None = None) -> dict:
        """The delays are its Sin-Cos estimator's (the primary); the tone-wheel fallback keeps its own."""
        from . import DEFAULT_SINCOS, ESTIMATORS
        inner = ESTIMATORS[sincos or DEFAULT_SINCOS].delay_parameters(delay, accel_delay, sample_rate)
        return {"sincos_params": inner} if inner else {}

    @property
    def warmup_samples(self) -> int:
        return self.sc.warmup_samples

    # ------------------------------------------------------------ state
    def reset(self) -> None:
        self.sc.reset()
        self.enc.reset()
        self._p = np.zeros(POLICY_SIZE, np.int64)
        self._fu = np.full(EST_SIZE, np.nan)
        self._sc_last: Estimate | None = None
        self._enc_last: Estimate | None = None
        self._bad = 0
        self.disagreement = False
        self.counters = {"sincos": 0, "fallback": 0, "cross_checks": 0, "disagreeing_checks": 0}

    def reset_sincos(self) -> None:
        """The Sin-Cos stream broke (missing samples): restart its estimator; the encoder covers."""
        self.sc.reset()
        self._p[P_SC_OK] = 0
        self._sc_last = None
        self._bad = 0

    # ------------------------------------------------------------ inputs
    def update_sincos(self, t: float, sin: float, cos: float) -> Estimate | None:
        return self._on_sincos(self.sc.update(t, sin, cos))

    def update_encoder(self, edge_count: int, last_edge_time: float, frame_time: float) -> Estimate | None:
        return self._on_encoder(self.enc.update(edge_count, last_edge_time, frame_time), frame_time)

    # The policy is the njit pair above - the very code the gateway's wheel step runs for ``fused``.
    def _on_sincos(self, e: Estimate | None) -> Estimate | None:
        fused_on_sincos(self._p, self._fu, e is not None, _as_row(e), self._enc_last is not None,
                        _as_row(self._enc_last), self.los_radius)
        if self._p[P_SOURCE] == SRC_SINCOS:
            self._sc_last = e
            self.counters["sincos"] += 1
            return e if e.source == "sincos" else Estimate(e.t, e.speed, e.accel, e.radius, "sincos", e.stale)
        return self._enc_last if self._p[P_SOURCE] == SRC_ENCODER else None

    def _on_encoder(self, e: Estimate | None, frame_time: float) -> Estimate | None:
        if e is not None and e.source != "encoder":
            e = Estimate(e.t, e.speed, e.accel, e.radius, "encoder", e.stale)
        if e is not None:
            self._enc_last = e
        if fused_on_encoder(self._p, self._fu, e is not None, _as_row(e), self.stale_frames):
            self.counters["fallback"] += 1
            return e
        if e is not None and self._p[P_SC_OK]:
            self._cross_check(e, frame_time)
        return None

    def _cross_check(self, e: Estimate, frame_time: float) -> None:
        sc = self._sc_last
        if e.stale or sc is None or not math.isfinite(e.speed):
            return
        self.counters["cross_checks"] += 1
        # Ages on each sensor's own clock; their difference is the known part of the misalignment.
        skew = abs((frame_time - e.t) - self.sc.delay_s) + self.max_skew
        a = sc.accel if math.isfinite(sc.accel) else 0.0
        v = max(abs(sc.speed), abs(e.speed))
        tol = max(self.agree_abs, self.agree_rel * v) + abs(a) * skew
        if abs(abs(sc.speed) - abs(e.speed)) > tol:
            self.counters["disagreeing_checks"] += 1
            self._bad += 1
            if self._bad >= self.agree_frames:
                self.disagreement = True
        else:
            self._bad = 0
            self.disagreement = False

    # ------------------------------------------------------------ whole record
    @classmethod
    def batch(cls, t, sin, cos, edge_count=(), last_edge_time=(), frame_time=(), sincos_arrival=None,
              encoder_arrival=None, **params) -> dict[str, dict[str, np.ndarray]]:
        """Both streams at once. Events are taken in arrival order (``sincos_arrival``,
        ``encoder_arrival``: any common clock, e.g. bus time; by default each stream's own
        times, which is only right when the two clocks happen to agree). Returns
        ``{"sincos": rows per sample, "encoder": rows per frame}``, each with ``t``, ``speed``,
        ``accel``, ``radius``, ``stale``, ``source`` ("" where the call returned None) - what
        ``update_sincos``/``update_encoder`` return call by call (see ``run_fused``).

        The inner estimators are run by their own ``batch``; only the policy walks the events."""
        est = cls(**params)
        t = np.asarray(t, float)
        sc_params = dict(sample_rate=est.sample_rate, periods=est.periods, **(params.get("sincos_params") or {}))
        en_params = dict(ppr=est.ppr, **(params.get("encoder_params") or {}))
        from . import ESTIMATORS
        sc_cls, en_cls = ESTIMATORS[est.sincos_name], ESTIMATORS[est.encoder_name]
        sc_rows = sc_cls.batch(t, sin, cos, **_accepted(sc_cls, sc_params))
        ec = np.asarray(edge_count)
        ft = np.asarray(frame_time, float)
        en_rows = en_cls.batch(ec, np.asarray(last_edge_time, float), ft, **_accepted(en_cls, en_params)) \
            if len(ec) else None
        order = _event_order(t, ft, sincos_arrival, encoder_arrival)
        out = {"sincos": _empty_rows(len(t)), "encoder": _empty_rows(len(ft))}
        for kind, i in order:
            if kind == 0:
                r = sc_rows
                e = None if not np.isfinite(r["t"][i]) else \
                    Estimate(float(r["t"][i]), float(r["speed"][i]), float(r["accel"][i]), float(r["radius"][i]))
                res = est._on_sincos(e)
                _store(out["sincos"], i, res)
            else:
                r = en_rows
                e = None if not np.isfinite(r["t"][i]) else \
                    Estimate(float(r["t"][i]), float(r["speed"][i]), float(r["accel"][i]), source="encoder",
                             stale=bool(r["stale"][i]))
                res = est._on_encoder(e, float(ft[i]))
                _store(out["encoder"], i, res)
        return out


def run_fused(est: FusedSinCosEncoder, t, sin, cos, edge_count=(), last_edge_time=(), frame_time=(),
              sincos_arrival=None, encoder_arrival=None) -> dict[str, dict[str, np.ndarray]]:
    """Streaming counterpart of ``FusedSinCosEncoder.batch``: the same event order, one call per event."""
    t = np.asarray(t, float)
    ft = np.asarray(frame_time, float)
    s, c = np.asarray(sin, float), np.asarray(cos, float)
    ec, le = np.asarray(edge_count), np.asarray(last_edge_time, float)
    out = {"sincos": _empty_rows(len(t)), "encoder": _empty_rows(len(ft))}
    for kind, i in _event_order(t, ft, sincos_arrival, encoder_arrival):
        if kind == 0:
            _store(out["sincos"], i, est.update_sincos(float(t[i]), float(s[i]), float(c[i])))
        else:
            _store(out["encoder"], i, est.update_encoder(int(ec[i]), float(le[i]), float(ft[i])))
    return out


def _accepted(cls, params):
    import inspect
    ok = inspect.signature(cls.__init__).parameters
    return {k: v for k, v in params.items() if k in ok}


def _event_order(t, ft, sincos_arrival, encoder_arrival):
    a0 = np.asarray(t if sincos_arrival is None else sincos_arrival, float)
    a1 = np.asarray(ft if encoder_arrival is None else encoder_arrival, float)
    if len(a0) != len(t) or len(a1) != len(ft):
        raise ValueError("arrival arrays must have one entry per sample / frame")
    keys = np.concatenate([a0, a1])
    kinds = np.concatenate([np.zeros(len(a0), int), np.ones(len(a1), int)])
    idx = np.concatenate([np.arange(len(a0)), np.arange(len(a1))])
    o = np.argsort(keys, kind="stable")   # ties: Sin-Cos sample first (listed first)
    return list(zip(kinds[o].tolist(), idx[o].tolist()))


def _empty_rows(n):
    out = {k: np.full(n, np.nan) for k in ("t", "speed", "accel", "radius")}
    out["stale"] = np.zeros(n, dtype=bool)
    out["source"] = np.full(n, "", dtype=object)
    return out


def _store(rows, i, e: Estimate | None) -> None:
    if e is None:
        return
    rows["t"][i], rows["speed"][i], rows["accel"][i], rows["radius"][i] = e.t, e.speed, e.accel, e.radius
    rows["stale"][i] = e.stale
    rows["source"][i] = e.source
