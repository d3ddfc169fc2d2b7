"""The gateway over a whole log at once: ``GatewayCore`` + ``replay_frames`` semantics, vectorised.

Reference: ``gateway.replay.replay_frames`` feeding ``GatewayCore`` frame by
frame. This module computes the same output frames (ids, order, time stamps,
payloads) from a ``FrameTable`` with numpy, for logs in which the streaming
path raises no fault and rejects nothing - the common case of a healthy
recording. Whenever that cannot be guaranteed, ``run_fast`` raises
``NotEligible(reason)`` *before producing anything* and the caller runs the
streaming path instead (whole log). Conditions checked (each names itself in
the reason):

* input: no rejected frame of any kind (error/remote/FD/wrong DLC/extended
  alias/unknown id/unconfigured wheel or sensor/odd counter/duplicate/reordered),
  finite time stamps in non-decreasing order, no quiet gap that would let the
  daemon's timer emit (``GRACE``);
* Sin-Cos: no sample-counter gap, Status bits 0/1 clear, no sample at an ADC
  rail, estimate radius inside 3.0-5.6 V, no divergence (each with a margin,
  so last-bit differences of vectorised arithmetic cannot flip a decision);
* tone wheel: no ENC gap, no implausible frame, no divergence;
* no stale input (incl. the 1 s start-up allowance), no possible sensor
  disagreement (conservative bound of the 50 ms / 4-update persistence rule);
* configuration: no calibration, primary estimator not the fused one, each
  estimator has an adapter (``estimators.py``) and passes its run-time spot check;
* lock and slip decisions not within a hair of a threshold;
* a silence that would start a new epoch in the decoder (``codec.SILENCE_RESYNC``);
* the self-check: the first ``SELF_CHECK_S`` seconds of the log also run through
  ``GatewayCore`` itself and must give exactly the fast outputs (catches a change
  of the streaming path that is not mirrored here), and probes of the pure scalar
  helpers mirrored (``to_microseconds``, ``frame_bits``).

With those, every fault latch of every wheel stays empty, and each output is a
pure function of the latest estimates, arrival times and counters - which is
what is computed here. Mirrors of ``GatewayCore`` / ``WheelPipeline`` /
``InputDecoder`` / ``OutputEncoder`` logic are marked ``# mirror:`` with the
function they follow; ``tests/test_offline_equivalence.py`` compares the two
paths frame by frame on simulated logs.
"""
from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from .. import codec as C
from .. import core as core_mod
from .. import faults as F
from .. import pipeline as P
from ..codec import (INPUT_ID_BASE, INPUT_ID_MASK, QUALITY_DEGRADED, QUALITY_INITIALISING, QUALITY_INVALID,
                     QUALITY_VALID, SINCOS_RATE, WHEELS)
from ..core import GatewayCore
from . import diag as diag_mod
from .bitcodec import MessageCodec, Unsupported as CodecUnsupported
from .estimators import SpotCheckFailed, Unsupported, adapter_for
from .frames import FrameTable

log = logging.getLogger("gateway")

MARGIN = 1e-9          # relative/absolute margin around thresholds compared on estimated values
SELF_CHECK_S = 0.5     # s of every log also run through the streaming path and compared
LAG_MARGIN = 1e-9      # s, around DISAGREE_MAX_LAG


class NotEligible(Exception):
    """The fast path cannot guarantee the streaming path's outputs for this log (the reason says why)."""


@dataclass
class FastResult:
    ts: np.ndarray
    arb_id: np.ndarray
    data: np.ndarray
    dlen: np.ndarray
    counters: dict
    info: dict = field(default_factory=dict)


@dataclass
class _Stream:
    """One sensor stream of one wheel, per accepted frame, with the pipeline's estimate *after* that frame."""

    gi: np.ndarray          # global frame index
    t: np.ndarray           # arrival, bus clock (1 us)
    have: np.ndarray        # pipeline's sc_est / enc_est is not None
    speed: np.ndarray
    accel: np.ndarray
    t_est: np.ndarray       # Estimate.t (sensor clock)
    stale: np.ndarray
    offset: np.ndarray      # clock offset ECU -> bus after this frame (approximate: margins are used)


def _latest_sorted(gi: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Index into a stream of its newest frame with global index <= q (-1: none yet)."""
    return np.searchsorted(gi, q, side="right") - 1


def _ffill_index(valid: np.ndarray) -> np.ndarray:
    idx = np.where(valid, np.arange(len(valid)), -1)
    return np.maximum.accumulate(idx) if len(idx) else idx


def _ticks(t0: float, rate: float, t_last: float, phase: float = 0.0) -> np.ndarray:
    """mirror: GatewayCore._begin / _due: tick k at tick_time(k, rate, phase) from first_tick(t0, rate, phase)."""
    k0 = core_mod.first_tick(t0, rate, phase)
    if core_mod.tick_time(k0, rate, phase) > t_last:
        return np.zeros(0)
    n = int((t_last - core_mod.tick_time(k0, rate, phase)) * rate) + 3
    T = np.arange(k0, k0 + n + 1, dtype=np.int64) / rate + phase    # the same IEEE operations per tick
    return T[T <= t_last]


def to_microseconds_array(ts: np.ndarray) -> np.ndarray:
    """Mirror of ``core.to_microseconds`` over an array: the fast product where it is exact, else ``round``."""
    ts = np.asarray(ts, dtype=float)
    x = ts * 1e6
    n = np.floor(x + 0.5)
    out = n / 1e6
    near_half = ~((np.abs(x - n) < 0.25) & (np.abs(ts) < 4e9))
    for i in np.flatnonzero(near_half):   # rare in a log (its decimals are exact); ~half of ns stamps
        out[i] = round(float(ts[i]), 6)
    return out


def _probe(name, real, mine, samples) -> None:
    """Runtime guard: a pure scalar function of the streaming path against its vectorised mirror."""
    a = np.asarray([real(x) for x in samples], dtype=float)
    b = np.asarray(mine(np.asarray(samples, dtype=float)), dtype=float)
    if not np.array_equal(a, b):
        raise NotEligible(f"{name} no longer matches its fast-path mirror")


class FastGateway:
    def __init__(self, config, db=None, calibration=None):
        if calibration or config.calibration:
            raise NotEligible("calibration is applied (not supported by the fast path)")
        self.config = config
        self.core = GatewayCore(config, db=db)       # the streaming path's own objects: estimators, codecs, counters
        self.db = self.core.db
        self.pipes = self.core.wheels
        self.adapters = {}
        for pos, pipe in self.pipes.items():
            if pipe.primary not in ("sincos", "encoder") or pipe.fused is not None:
                raise NotEligible(f"{pos}: primary estimator {pipe.spec.primary!r} is fused (not supported)")
            if pipe.calibration is not None:
                raise NotEligible(f"{pos}: calibration")
            try:
                if pipe.sincos is not None:
                    self.adapters[(pos, "sincos")] = adapter_for(pipe.sincos)
                if pipe.encoder is not None:
                    self.adapters[(pos, "encoder")] = adapter_for(pipe.encoder)
            except Unsupported as exc:
                raise NotEligible(f"{pos}: {exc}") from None
        try:
            self.codec = {m.name: MessageCodec(m) for m in self.db.messages}
        except CodecUnsupported as exc:
            raise NotEligible(str(exc)) from None
        self.info: dict = {"stages": {}, "stages_cpu": {}, "notes": []}
        self._timer = (time.perf_counter(), time.process_time())

    def _stage(self, name):
        now = (time.perf_counter(), time.process_time())
        for key, j in (("stages", 0), ("stages_cpu", 1)):
            self.info[key][name] = self.info[key].get(name, 0.0) + now[j] - self._timer[j]
        self._timer = now

    # ================================================================ main
    def run(self, tab: FrameTable) -> FastResult:
        self._cum = {}
        try:
            return self._run(tab)
        finally:
            self._cum = {}

    def _latest(self, gi: np.ndarray, q) -> np.ndarray:
        """Index into a stream (global indices ``gi``) of its newest frame with global index <= q (-1: none):
        a cumulative count over the whole log, built once per stream, then one gather per query."""
        q = np.asarray(q)
        hit = self._cum.get(id(gi))
        if hit is None or hit[0] is not gi:
            if len(q) < 64 or not len(gi):
                return _latest_sorted(gi, q)
            mark = np.zeros(self.n, np.int32)
            mark[gi] = 1
            hit = self._cum[id(gi)] = (gi, np.cumsum(mark, dtype=np.int32))
        return hit[1][q] - 1

    def _run(self, tab: FrameTable) -> FastResult:
        self._timer = (time.perf_counter(), time.process_time())
        n = len(tab)
        if n == 0:
            raise NotEligible("empty log")
        self._check_mirrors()
        ts = tab.ts
        if not np.all(np.isfinite(ts)):
            raise NotEligible("non-finite time stamp")
        tus = to_microseconds_array(ts)                # mirror: core.to_microseconds
        if np.any(np.diff(tus) < 0):
            raise NotEligible("time stamps not in order")
        self.tus = tus
        self.n = n
        self._classify(tab)
        self._decode(tab)
        self._stage("decoding")
        self._estimate()
        self._stage("estimating")
        res = self._outputs()
        self._stage("outputs")
        self._self_check(tab, res)
        self._stage("self_check")
        return res

    def _self_check(self, tab: FrameTable, res: FastResult) -> None:
        """The streaming path itself (a fresh ``GatewayCore`` and ``replay_frames``) on the first
        ``SELF_CHECK_S`` seconds of the log, against the fast outputs of those frames: any difference
        (a change in the streaming path not mirrored here) -> NotEligible -> the streaming path runs."""
        from ..replay import replay_frames
        k = int(np.searchsorted(self.tus, self.tus[0] + SELF_CHECK_S, side="left"))
        if k == 0:
            return
        core = GatewayCore(self.config, db=self.db)
        ref: list = []
        replay_frames(core, tab.take(slice(0, k)).to_messages(), ref.append)
        # fast outputs produced by frames 0 .. k-1 are those stamped before the k-th frame's time
        m = int(np.searchsorted(res.ts, self.tus[k - 1], side="right")) if k < self.n else len(res.ts)
        got = [(float(res.ts[i]), int(res.arb_id[i]), bytes(res.data[i, :res.dlen[i]])) for i in range(m)]
        want = [(x.timestamp, x.arbitration_id, bytes(x.data)) for x in ref]
        if got != want:
            raise NotEligible(f"self-check: the streaming path gives different outputs on the first {SELF_CHECK_S} s "
                              f"(the fast path no longer mirrors it)")
        self.info["self_check"] = {"seconds": SELF_CHECK_S, "frames": k, "outputs_compared": len(got)}

    def _check_mirrors(self) -> None:
        rng = np.random.default_rng(0)
        xs = np.concatenate([rng.uniform(0, 1e4, 200), rng.uniform(0, 2e9, 200), np.arange(0, 2e-5, 1e-7),
                             1.8e9 + rng.integers(0, 10**9, 200) * 1e-9])   # SocketCAN's ns stamps
        _probe("core.to_microseconds", core_mod.to_microseconds, to_microseconds_array, xs)
        _probe("core.frame_bits", core_mod.frame_bits, lambda d: 8 * d + 44 + (34 + 8 * d - 1) // 4 + 3,
               list(range(9)))
        ks = rng.integers(0, 2 * 10**11, 200)
        for rate in {100.0, 10.0, 1.0, *(float(p.spec.output_rate) for p in self.pipes.values())}:
            for ph in {0.0, *core_mod.DIAG_PHASE.values()}:
                _probe("core.tick_time", lambda k, r=rate, f=ph: core_mod.tick_time(int(k), r, f),
                       lambda v, r=rate, f=ph: v.astype(np.int64) / r + f, ks)

    # ================================================================ inputs
    def _classify(self, tab: FrameTable) -> None:
        """mirror: InputDecoder.decode (reasons) and GatewayCore.on_message dispatch."""
        aid = tab.arb_id
        in_range = (aid & INPUT_ID_MASK) == INPUT_ID_BASE
        reasons = Counter()
        err = tab.is_error
        reasons["error_frame"] += int(err.sum())
        ext = ~err & tab.is_ext
        reasons["extended_id"] += int((ext & ((aid & 0x7FF) == aid) & in_range).sum())
        std = ~err & ~tab.is_ext & in_range
        reasons["remote_frame"] += int((std & tab.is_remote).sum())
        std &= ~tab.is_remote
        reasons["fd_frame"] += int((std & tab.is_fd).sum())
        std &= ~tab.is_fd
        bad_dlc = std & ((tab.dlc != 8) | (tab.dlen != 8))
        reasons["wrong_dlc"] += int(bad_dlc.sum())
        std &= ~bad_dlc
        kind = np.zeros(self.n, np.int8)          # 0 ignored, 1 sincos, 2 enc, 3 ref
        wheel = np.full(self.n, -1, np.int8)
        self.ids = {}
        for wi, w in enumerate(WHEELS):
            for k, name in ((1, f"SINCOS_{w}"), (2, f"ENC_{w}")):
                fid = self.db.get_message_by_name(name).frame_id
                m = std & (aid == fid)
                kind[m], wheel[m] = k, wi
                self.ids[name] = fid
        ref_id = self.db.get_message_by_name("VEHICLE_REF").frame_id
        kind[std & (aid == ref_id)] = 3
        reasons["unknown_input_id"] += int((std & (kind == 0)).sum())
        for wi, w in enumerate(WHEELS):
            pipe = self.pipes.get(w)
            for k, sensor in ((1, "sincos"), (2, "encoder")):
                m = (kind == k) & (wheel == wi)
                if not m.any():
                    continue
                if pipe is None:
                    reasons["unconfigured_wheel"] += int(m.sum())
                elif not (pipe.spec.has_sincos if sensor == "sincos" else pipe.spec.has_encoder):
                    reasons["unconfigured_sensor"] += int(m.sum())
        reasons = {k: v for k, v in reasons.items() if v}
        if reasons:
            raise NotEligible("rejected input frames: " + ", ".join(f"{k} x{v}" for k, v in sorted(reasons.items())))
        self.kind, self.wheel = kind, wheel
        self.accepted = int((kind != 0).sum())
        self.ignored = self.n - self.accepted
        self.dlc = tab.dlc
        self.data = tab.data

    def _decode(self, tab: FrameTable) -> None:
        self.sc_raw, self.en_raw = {}, {}
        self.flagged = Counter()
        self.lost_cum = np.zeros(self.n, np.int64)   # decoder.lost_frames after each frame (from REF counters)
        tus = self.tus
        for wi, w in enumerate(WHEELS):
            if w not in self.pipes:
                continue
            gi = np.flatnonzero((self.kind == 1) & (self.wheel == wi))
            if len(gi):
                self.sc_raw[w] = self._decode_sincos(w, gi)
            gi = np.flatnonzero((self.kind == 2) & (self.wheel == wi))
            if len(gi):
                self.en_raw[w] = self._decode_enc(w, gi)
        gi = np.flatnonzero(self.kind == 3)
        self.ref = None
        if len(gi):
            c = self.codec["VEHICLE_REF"]
            raw = c.decode_raw(self.data[gi], ["RefSpeed", "Counter"])
            sig = c.signals["RefSpeed"]
            speed = sig.scaled(raw["RefSpeed"]).astype(float)
            counter = np.trunc(c.signals["Counter"].scaled(raw["Counter"])).astype(np.int64)
            step = np.mod(np.diff(counter), 16)                   # mirror: InputDecoder._decode_ref
            if np.any(step == 0):
                raise NotEligible("rejected input frames: duplicate VEHICLE_REF")
            lost = np.where(step < 8, step - 1, 0)
            if lost.any():
                self.lost_cum[gi[1:]] = lost
                self.lost_cum = np.cumsum(self.lost_cum)
            na = np.rint(speed / sig.scale) == 0xFFFF
            self.ref = dict(gi=gi, t=tus[gi], speed=speed, avail=~na)

    def _decode_sincos(self, w, gi):
        """mirror: InputDecoder._decode_sincos (+ the clean-input conditions of WheelPipeline.on_sincos)."""
        c = self.codec[f"SINCOS_{w}"]
        raw = c.decode_raw(self.data[gi])
        t = self.tus[gi]
        ctr = raw["Counter"]
        if np.any(ctr & 1):
            raise NotEligible(f"rejected input frames: odd_counter (SINCOS_{w})")
        # unwrapping: verify the hypothesis "no gap" (index advances by 2) against the decoder's own rule
        idx = ctr[0] + 2 * np.arange(len(gi), dtype=np.int64)
        if len(gi) > 1:
            prev, dt = idx[:-1], np.maximum(0.0, np.diff(t))
            if np.any(np.diff(t) > C.SILENCE_RESYNC):
                raise NotEligible(f"SINCOS_{w}: silence longer than {C.SILENCE_RESYNC} s (a new epoch)")
            expected = prev.astype(float) + dt * SINCOS_RATE
            got = ctr[1:] + 256 * np.rint((expected - ctr[1:]) / 256).astype(np.int64)
            if not np.array_equal(got, idx[1:]):
                k = int(np.flatnonzero(got != idx[1:])[0])
                what = "duplicate/reordered frame" if got[k] <= prev[k] else "sample-counter gap"
                raise NotEligible(f"SINCOS_{w}: {what} at t={t[k + 1]:.6f}")
        status = raw["Status"]
        if np.any(status & 0x03):
            raise NotEligible(f"SINCOS_{w}: Status bits (over-range / supply fault)")
        reserved = int(np.count_nonzero(status & ~0x03))
        if reserved:
            self.flagged["status_reserved_bits"] += reserved
        k = c.signals["Sin0"].scale                         # mirror: raw * the DBC factor
        s0, c0, s1, c1 = (raw[n] * k for n in ("Sin0", "Cos0", "Sin1", "Cos1"))
        peak = np.maximum.reduce([np.abs(s0), np.abs(c0), np.abs(s1), np.abs(c1)])
        if np.any(peak >= P.ADC_RAIL):
            raise NotEligible(f"SINCOS_{w}: sample at an ADC rail (CLIPPING)")
        return dict(gi=gi, t=t, index=idx, s0=s0, c0=c0, s1=s1, c1=c1)

    def _decode_enc(self, w, gi):
        """mirror: InputDecoder._decode_enc (+ implausibility of WheelPipeline.on_encoder)."""
        c = self.codec[f"ENC_{w}"]
        raw = c.decode_raw(self.data[gi])
        val = lambda name: np.trunc(c.signals[name].scaled(raw[name])).astype(np.int64)   # int(decoded)
        fr, lr, cr = val("FrameTime"), val("LastEdgeTime"), val("EdgeCount")
        t = self.tus[gi]
        M24 = 1 << 24
        fus = fr[0] + np.concatenate(([0], np.cumsum(np.mod(np.diff(fr), M24))))
        if len(gi) > 1:
            if np.any(np.diff(t) > C.SILENCE_RESYNC):
                raise NotEligible(f"ENC_{w}: silence longer than {C.SILENCE_RESYNC} s (a new epoch)")
            expected = fus[:-1].astype(float) + np.maximum(0.0, np.diff(t)) * 1e6
            got = fr[1:] + M24 * np.rint((expected - fr[1:]) / M24).astype(np.int64)
            if not np.array_equal(got, fus[1:]) or np.any(np.diff(fus) <= 0):
                raise NotEligible(f"ENC_{w}: duplicate/reordered frame or time stamp jump")
            gap = np.maximum(0, np.rint(np.diff(fus) / 5000.0).astype(np.int64) - 1)
            if gap.any():
                raise NotEligible(f"ENC_{w}: frame gap (COUNTER_GAP)")
        count = cr[0] + np.concatenate(([0], np.cumsum(np.mod(np.diff(cr), 65536))))
        last_us = fus - np.mod(fr - lr, M24)
        le, ft = last_us * 1e-6, fus * 1e-6
        if len(gi) > 1:   # mirror: WheelPipeline.on_encoder plausibility against the previous frame
            ppr = self.pipes[w].spec.ppr
            edges = np.diff(count)
            span = np.diff(ft)
            max_edges = F.MAX_PLAUSIBLE_SPEED * ppr / (2 * math.pi) * span + 2
            if np.any(edges > max_edges) or np.any(le[1:] < le[:-1]):
                raise NotEligible(f"ENC_{w}: implausible encoder frame")
        if np.any(le[1:] > ft[1:]):
            raise NotEligible(f"ENC_{w}: implausible encoder frame (edge after frame time)")
        return dict(gi=gi, t=t, count=count, le=le, ft=ft)

    # ================================================================ estimators and health
    def _estimate(self) -> None:
        self.sc, self.en = {}, {}
        self.estimates = Counter()
        self.info["estimators"] = {}
        for w, d in self.sc_raw.items():
            ad = self.adapters[(w, "sincos")]
            t0 = d["index"] / SINCOS_RATE
            t1 = t0 + 1.0 / SINCOS_RATE
            m = len(t0)
            ts = np.empty(2 * m)
            ts[0::2], ts[1::2] = t0, t1
            S = np.empty(2 * m)
            S[0::2], S[1::2] = d["s0"], d["s1"]
            C = np.empty(2 * m)
            C[0::2], C[1::2] = d["c0"], d["c1"]
            at = 2 * np.arange(m) + 1                         # estimate() after both samples of each frame
            e = ad.run(ts, S, C, at)
            try:
                ad.spot_check(ts, S, C, at, e)
            except SpotCheckFailed as exc:
                raise NotEligible(f"{w}: {exc}") from None
            self.info["estimators"][f"{w}.sincos"] = ad.name
            self.info["notes"] += [f"{w}: {x}" for x in ad.notes]
            valid = np.isfinite(e["t"])
            self.estimates[w] += int(valid.sum())
            j = _ffill_index(valid)
            have = j >= 0
            jj = np.maximum(j, 0)
            speed, accel, radius, tE = e["speed"][jj], e["accel"][jj], e["radius"][jj], e["t"][jj]
            # mirror: WheelPipeline.on_sincos health checks on sc_est after every frame
            hs, ha, hr = speed[have], accel[have], radius[have]
            lo, hi = F.RADIUS_BAND
            if np.any(hr < F.LOS_RADIUS + MARGIN):
                raise NotEligible(f"{w}: Sin-Cos radius below {F.LOS_RADIUS} V (LOSS_OF_SIGNAL)")
            if np.any(hr < lo + MARGIN) or np.any(hr > hi - MARGIN):
                raise NotEligible(f"{w}: Sin-Cos radius outside {lo}-{hi} V (DEGRADED_SIGNAL)")
            if not np.all(np.isfinite(hs)) or np.any(np.abs(hs) > F.MAX_PLAUSIBLE_SPEED * (1 - MARGIN)) or \
                    np.any(np.isfinite(ha) & (np.abs(ha) > F.MAX_PLAUSIBLE_ACCEL * (1 - MARGIN))):
                raise NotEligible(f"{w}: Sin-Cos estimate diverged (ESTIMATOR_DIVERGENCE)")
            off = d["t"] - t1                                    # mirror: _ClockOffset.update(t, t0 + dt)
            D = P.DRIFT_ALLOWANCE
            offset = np.minimum.accumulate(off - D * d["t"]) + D * d["t"]
            stale = np.where(have, e["stale"][jj], False)
            self.sc[w] = _Stream(d["gi"], d["t"], have, speed, accel, tE, stale, offset)
            self.sc[w].samples = (S, C)
        for w, d in self.en_raw.items():
            ad = self.adapters[(w, "encoder")]
            rows = ad.run(d["count"], d["le"], d["ft"])
            try:
                ad.spot_check(d["count"], d["le"], d["ft"], rows)
            except SpotCheckFailed as exc:
                raise NotEligible(f"{w}: {exc}") from None
            self.info["estimators"][f"{w}.encoder"] = ad.name
            valid = np.isfinite(rows["t"])
            fresh = valid & ~rows["stale"]
            self.estimates[w] += int(fresh.sum())
            s, a = rows["speed"][fresh], rows["accel"][fresh]
            if not np.all(np.isfinite(s)) or np.any(np.abs(s) > F.MAX_PLAUSIBLE_SPEED * (1 - MARGIN)) or \
                    np.any(np.isfinite(a) & (np.abs(a) > F.MAX_PLAUSIBLE_ACCEL * (1 - MARGIN))):
                raise NotEligible(f"{w}: encoder estimate diverged (ESTIMATOR_DIVERGENCE)")
            j = _ffill_index(valid)
            have = j >= 0
            jj = np.maximum(j, 0)
            off = d["t"] - d["ft"]
            D = P.DRIFT_ALLOWANCE
            offset = np.minimum.accumulate(off - D * d["t"]) + D * d["t"]
            self.en[w] = _Stream(d["gi"], d["t"], have, rows["speed"][jj], rows["accel"][jj], rows["t"][jj],
                                 np.where(have, rows["stale"][jj], False), offset)
        for w in self.pipes:
            if w in self.sc and w in self.en:
                self._check_agreement(w)

    def _check_agreement(self, w) -> None:
        """mirror (conservative): WheelPipeline._check_agreement. A comparison that disagrees - or might, within
        the margins - counts as disagreeing; if even then no run of disagreeing comparisons lasts DISAGREE_TIME
        with 4 encoder updates, SENSOR_DISAGREEMENT is never raised."""
        sc, en = self.sc[w], self.en[w]
        q = np.sort(np.concatenate([sc.gi, en.gi]))
        t = self.tus[q]
        ks, ke = self._latest(sc.gi, q), self._latest(en.gi, q)
        hs = (ks >= 0) & sc.have[np.maximum(ks, 0)]
        he = (ke >= 0) & en.have[np.maximum(ke, 0)]
        ks, ke = np.maximum(ks, 0), np.maximum(ke, 0)
        s_sp, s_ac, s_t = sc.speed[ks], sc.accel[ks], sc.t_est[ks] + sc.offset[ks]
        e_sp, e_st, e_t = en.speed[ke], en.stale[ke], en.t_est[ke] + en.offset[ke]
        both = hs & he & np.isfinite(s_sp) & np.isfinite(e_sp)
        reset = ~both                                   # _disagree_since = None
        comparable = both & ~e_st & (np.abs(e_t - s_t) <= F.DISAGREE_MAX_LAG + LAG_MARGIN)
        a = np.where(np.isfinite(s_ac), s_ac, 0.0)
        pred = np.abs(s_sp + a * (e_t - s_t))
        tol = np.maximum(F.DISAGREE_ABS, F.DISAGREE_REL * np.maximum(pred, e_sp))
        disagree = comparable & (np.abs(pred - e_sp) > tol - 1e-6 * np.maximum(1.0, tol))
        agree = comparable & ~disagree & (np.abs(e_t - s_t) <= F.DISAGREE_MAX_LAG - LAG_MARGIN)
        if not disagree.any():
            return
        # runs of disagreement, broken by a (certain) agreement or a reset
        brk = agree | reset
        run_id = np.cumsum(brk)
        for r in np.unique(run_id[disagree]):
            sel = np.flatnonzero((run_id == r) & disagree)
            since = t[sel[0]]
            n_upd = len(np.unique(en.t_est[ke[sel]]))
            last = np.flatnonzero(run_id == r)[-1]
            if n_upd >= 4 and t[last] - since >= F.DISAGREE_TIME - 1e-9:
                raise NotEligible(f"{w}: possible SENSOR_DISAGREEMENT at t={since:.3f}")

    # ================================================================ pipeline state and outputs
    def _output(self, w, q, now):
        """mirror: WheelPipeline.output(now) with no active fault, state after global frame q.

        Returns speed, accel, quality, held; raises NotEligible where output() would raise STALE_INPUT."""
        pipe = self.pipes[w]
        spec = pipe.spec
        m = len(q)
        started = self.tus[0]
        st = spec.stale_timeout
        cand = {}
        for name, stream, configured in (("sincos", self.sc.get(w), spec.has_sincos),
                                         ("encoder", self.en.get(w), spec.has_encoder)):
            if not configured:
                cand[name] = None
                continue
            if stream is None:
                k = np.full(m, -1)
            else:
                k = self._latest(stream.gi, q)
            kk = np.maximum(k, 0)
            arrival = stream.t[kk] if stream is not None else np.zeros(m)
            fresh = (k >= 0) & (now - arrival <= st)
            # mirror: output() raises STALE_INPUT for a configured sensor that is not fresh, unless it never sent
            # anything and the start is less than 1 s ago
            if np.any(~fresh & ((k >= 0) | (now - started > 1.0))):
                i = int(np.flatnonzero(~fresh & ((k >= 0) | (now - started > 1.0)))[0])
                raise NotEligible(f"{w}: {name} input stale at t={now[i]:.6f} (STALE_INPUT)")
            have = fresh & stream.have[kk] if stream is not None else np.zeros(m, bool)
            cand[name] = (k, kk, fresh, have, stream)
        order = ("sincos", "encoder") if pipe.primary == "sincos" else ("encoder", "sincos")
        speed = np.full(m, np.nan)
        accel = np.full(m, np.nan)
        quality = np.full(m, -1, np.int64)
        held = np.zeros(m, bool)
        for rank, name in enumerate(order):
            c = cand[name]
            if c is None:
                continue
            k, kk, fresh, have, s = c
            if s is None:
                continue
            ok = have & np.isfinite(s.speed[kk]) & (quality < 0)
            stl = s.stale[kk]
            q_here = np.where((rank == 0) & ~stl, QUALITY_VALID, QUALITY_DEGRADED)
            speed = np.where(ok, s.speed[kk], speed)
            accel = np.where(ok, s.accel[kk], accel)
            held = np.where(ok, stl, held)
            quality = np.where(ok, q_here, quality)
        none = quality < 0
        if none.any():
            warming = np.zeros(m, bool)
            for name in ("sincos", "encoder"):
                c = cand[name]
                if c is not None:
                    k, kk, fresh, have, s = c
                    est_none = ~(s.have[kk] if s is not None else np.zeros(m, bool))
                    warming |= fresh & est_none
            q0 = np.where(warming | (now - started <= 1.0), QUALITY_INITIALISING, QUALITY_INVALID)
            quality = np.where(none, q0, quality)
        return speed, accel, quality, held

    def _lock(self, w):
        """mirror: GatewayCore._lock_event -> WheelPipeline.update_lock -> LockDetector.update, at each accepted
        Sin-Cos or ENC frame of the wheel, with GatewayCore.reference_speed."""
        pipe = self.pipes[w]
        th = pipe.lock.th
        parts = [s.gi for s in (self.sc.get(w), self.en.get(w)) if s is not None]
        q = np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
        now = self.tus[q]
        speed, _, quality, held = self._output(w, q, now)
        lin = np.where(np.isin(quality, (QUALITY_VALID, QUALITY_DEGRADED)) & ~held, pipe.spec.radius * speed, np.nan)
        # reference: VEHICLE_REF when fresh, else the fastest other wheel
        m = len(q)
        v = np.full(m, np.nan)
        exact_v = np.zeros(m, bool)
        fresh_ref = np.zeros(m, bool)
        if self.ref is not None:
            kr = self._latest(self.ref["gi"], q)
            kk = np.maximum(kr, 0)
            fresh_ref = (kr >= 0) & (now - self.ref["t"][kk] <= core_mod.REF_TIMEOUT) & self.ref["avail"][kk]
            v = np.where(fresh_ref, self.ref["speed"][kk], v)
            exact_v = fresh_ref.copy()
        need = np.flatnonzero(~fresh_ref)
        if len(need):
            best = np.full(len(need), -np.inf)
            for x in self.pipes:
                if x == w:
                    continue
                sx, _, qx, _ = self._output(x, q[need], now[need])
                okx = np.isin(qx, (QUALITY_VALID, QUALITY_DEGRADED)) & np.isfinite(sx)
                lx = np.where(okx, self.pipes[x].spec.radius * np.abs(sx), -np.inf)
                best = np.maximum(best, lx)
            v[need] = np.where(np.isfinite(best), best, np.nan)
        # mirror: LockDetector.update
        fin_l = np.isfinite(lin)
        vv = np.isfinite(v)
        wl = np.abs(lin)
        with np.errstate(invalid="ignore", divide="ignore"):
            slip = np.where(vv & (v > th.slip_min_speed) & fin_l, 100.0 * (lin - v) / v, np.nan)
        decide = fin_l & vv
        S = decide & (wl < th.lock_speed) & (v > th.moving_speed)
        R = decide & ((wl > th.release_speed) | (v < th.moving_speed - 0.5))
        # decisions on estimated values must not sit on a threshold (last-bit differences could flip them)
        near = decide & ((np.abs(wl - th.lock_speed) < MARGIN) | (np.abs(wl - th.release_speed) < MARGIN))
        est_v = vv & ~exact_v
        near |= est_v & ((np.abs(v - th.moving_speed) < MARGIN) | (np.abs(v - (th.moving_speed - 0.5)) < MARGIN) |
                         (np.abs(v - th.slip_min_speed) < MARGIN))
        if near.any():
            i = int(np.flatnonzero(near)[0])
            raise NotEligible(f"{w}: lock decision too close to a threshold at t={now[i]:.6f}")
        ev = np.where(S, 1, np.where(R, 0, -1))
        last = _ffill_index(ev >= 0)
        locked = np.where(last >= 0, ev[np.maximum(last, 0)] == 1, False)
        prev = np.concatenate(([False], locked[:-1]))
        change = locked != prev
        since_idx = _ffill_index(change & locked)
        since = np.where(locked, now[np.maximum(since_idx, 0)], np.nan)
        return dict(q=q, t=now, locked=locked, slip=slip, since=since, change=change)

    # ------------------------------------------------------------ outputs
    def _outputs(self) -> FastResult:
        tus, n = self.tus, self.n
        t0, t_last = tus[0], tus[-1]
        cfg_wheels = list(self.pipes)
        rank = {w: i for i, w in enumerate(sorted(cfg_wheels))}       # mirror: sort key str(pos)
        # --------------------------------------------------------- lock state per wheel
        locks = {w: self._lock(w) for w in cfg_wheels}
        self._stage("estimating")
        codec = self.codec
        sent = Counter()
        saturated = 0
        frames = []          # blocks: (trigger, sub, T, kind, rank, frame id, (codec, raws, stamps), name)

        def add(trig, sub, T, kind, rk, arb, data, name):
            frames.append((np.asarray(trig, np.int64), np.broadcast_to(np.int64(sub), (len(trig),)),
                           np.asarray(T, float), np.broadcast_to(np.int64(kind), (len(trig),)),
                           np.broadcast_to(np.int64(rk), (len(trig),)), arb, data, name))

        def trigger(T, what):
            i = np.searchsorted(tus, T, side="left")
            ok = i < n
            T, i = T[ok], i[ok]
            # mirror: on_time before each frame emits ticks older than GRACE by the timer
            if np.any(T <= tus[i] - core_mod.GRACE):
                raise NotEligible(f"quiet gap of more than {core_mod.GRACE * 1e3:.0f} ms ({what} by the timer)")
            return T, i

        lock_frames = {}     # per wheel: list of (trigger, sub, T, kind=1, locked, slip, ltime) pieces
        # --------------------------------------------------------- speed and accel
        for w in cfg_wheels:
            pipe = self.pipes[w]
            T, i = trigger(_ticks(t0, pipe.spec.output_rate, t_last), "WHEEL_SPEED")
            speed, accel, quality, held = self._output(w, i, T)
            ms, ma = codec[f"WHEEL_SPEED_{w}"], codec[f"WHEEL_ACCEL_{w}"]
            raws_s, raws_a, nsat = self._encode_speed(ms, ma, speed, accel, quality, pipe.spec.radius)
            saturated += nsat
            k = np.arange(len(T))
            raws_s["Counter"] = k & 0x0F
            raws_a["Counter"] = k & 0x0F
            stamp = tus[i]
            add(i, 1, T, 0, rank[w], ms.frame_id, (ms, raws_s, stamp), "WHEEL_SPEED")
            add(i, 1, T, 0, rank[w], ma.frame_id, (ma, raws_a, stamp), "WHEEL_ACCEL")
            # lock: periodic ticks
            L, il = trigger(_ticks(t0, core_mod.LOCK_RATE, t_last), "WHEEL_LOCK")
            lk = locks[w]
            j = self._latest(lk["q"], il)
            jj = np.maximum(j, 0)
            has = j >= 0
            locked = has & lk["locked"][jj]
            slip = np.where(has, lk["slip"][jj], np.nan)
            since = np.where(locked, lk["since"][jj], np.nan)
            ltime = np.where(locked, 1000.0 * np.maximum(0.0, L - since), 0.0)
            lock_frames[w] = [(il, 1, L, locked, slip, ltime, tus[il])]
            # lock: events, at the frame that changed the state (before that frame's periodic outputs)
            ch = np.flatnonzero(lk["change"])
            if len(ch):
                te = lk["t"][ch]
                lock_frames[w].append((lk["q"][ch], 0, te, lk["locked"][ch], lk["slip"][ch], np.zeros(len(ch)), te))
                for c_ in ch:
                    log.info("%s %s at t=%.3f", w, "LOCKED" if lk["locked"][c_] else "lock released", lk["t"][c_])
        for w in cfg_wheels:
            ml = codec[f"WHEEL_LOCK_{w}"]
            for (trig, sub, T, locked, slip, ltime, stamp) in lock_frames[w]:
                raws, nsat = self._encode_lock(ml, locked, slip, ltime)
                saturated += nsat
                add(trig, sub, T, 1, rank[w], ml.frame_id, (ml, raws, stamp), "WHEEL_LOCK")
        # --------------------------------------------------------- diagnostics
        n_exact = 0
        for w in cfg_wheels:
            # mirror: each wheel on its own DIAG grid (core.DIAG_PHASE)
            Td, idg = trigger(_ticks(t0, core_mod.DIAG_RATE, t_last, core_mod.DIAG_PHASE[w]), "WHEEL_DIAG")
            md = codec[f"WHEEL_DIAG_{w}"]
            model, nx = self._diag_models(w, idg)
            n_exact += nx
            raws, nsat = self._encode_diag(md, model)
            saturated += nsat
            add(idg, 1, Td, 2, rank[w], md.frame_id, (md, raws, tus[idg]), "WHEEL_DIAG")
        self.info["diag_windows_exact"] = n_exact
        # --------------------------------------------------------- status
        Ts, ist = trigger(_ticks(t0, core_mod.STATUS_RATE, t_last), "GATEWAY_STATUS")
        mst = codec["GATEWAY_STATUS"]
        raws = self._encode_status(mst, Ts, ist)
        add(ist, 1, Ts, 3, 0, mst.frame_id, (mst, raws, tus[ist]), "GATEWAY_STATUS")
        self._stage("outputs")
        # --------------------------------------------------------- order and payloads
        trig = np.concatenate([f[0] for f in frames])
        sub = np.concatenate([f[1] for f in frames])
        TT = np.concatenate([f[2] for f in frames])
        kind = np.concatenate([f[3] for f in frames])
        rk = np.concatenate([f[4] for f in frames])
        # within one _due call: (T, kind, pos); lock events of the frame first; speed before accel per wheel
        within = np.concatenate([np.full(len(f[0]), j) for j, f in enumerate(frames)])
        sub_kind = np.where(kind == 0, within, 0)    # WHEEL_SPEED block was added before WHEEL_ACCEL
        # one int64 key (mixed radix) instead of a 6-key lexsort: T by its rank among the distinct tick times
        _, Trank = np.unique(TT, return_inverse=True)
        radix = [int(trig.max()) + 1, 2, int(Trank.max()) + 1, 4, int(rk.max()) + 1, int(sub_kind.max()) + 1]
        if math.prod(radix) < 2 ** 62:
            key = trig.astype(np.int64)
            for v, r in zip((sub, Trank, kind, rk, sub_kind), radix[1:]):
                key = key * r + v
            order = np.argsort(key, kind="stable")
        else:
            order = np.lexsort((sub_kind, rk, kind, TT, sub, trig))
        total = len(order)
        data = np.zeros((total, 8), np.uint8)
        dlen = np.zeros(total, np.int64)
        arb = np.zeros(total, np.int64)
        stamps = np.zeros(total)
        off = 0
        names = []
        for (tr, _, _, _, _, fid, (mc, raws, stamp), name) in frames:
            m = len(tr)
            block = mc.encode_raw(raws, m)
            data[off:off + m, :mc.length] = block
            dlen[off:off + m] = mc.length
            arb[off:off + m] = fid
            stamps[off:off + m] = stamp
            names.append((name, off, m))
            off += m
        ts_out, arb, data, dlen = stamps[order], arb[order], data[order], dlen[order]
        # counters, in the insertion order the streaming path produces
        kind_of = np.zeros(total, np.int64)
        labels = []
        for j, (name, o, m) in enumerate(names):
            if name not in labels:
                labels.append(name)
            kind_of[o:o + m] = labels.index(name)
        ko = kind_of[order]
        first_pos = {labels[k]: int(np.argmax(ko == k)) for k in range(len(labels)) if np.any(ko == k)}
        for name in sorted(first_pos, key=first_pos.get):
            sent[name] = int(np.count_nonzero(ko == labels.index(name)))
        # lock rolling counters follow the output order per wheel
        for w in cfg_wheels:
            fid = codec[f"WHEEL_LOCK_{w}"].frame_id
            sel = np.flatnonzero(arb == fid)
            if len(sel):
                ctr = codec[f"WHEEL_LOCK_{w}"].signals["Counter"]
                data[sel, :] &= ~self._field_mask(codec[f"WHEEL_LOCK_{w}"], "Counter")
                data[sel, :] |= codec[f"WHEEL_LOCK_{w}"].encode_raw({"Counter": np.arange(len(sel)) & 0x0F},
                                                                    len(sel))
        counters = self._counters(sent, saturated)
        return FastResult(ts_out, arb, data, dlen, counters, self.info)

    @staticmethod
    def _field_mask(mc, name):
        full = {name: np.full(1, -1, np.int64)}
        return mc.encode_raw(full, 1)[0]

    # ------------------------------------------------------------ encoders (mirror: OutputEncoder)
    @staticmethod
    def _value(sig, value):
        """mirror: OutputEncoder._value -> (raw, bad, saturated count); NaN -> NotAvailable (or minimum)."""
        v = np.asarray(value, float)
        na = ~np.isfinite(v)
        lo, hi = sig.minimum, sig.maximum
        low, high = ~na & (v < lo), ~na & (v > hi)
        x = np.where(low, lo, np.where(high, hi, v))
        if "NotAvailable" in sig.choices:
            raw = np.where(na, sig.choices["NotAvailable"], sig.to_raw(np.where(na, 0.0, x)))
            is_na = na
        else:
            raw = sig.to_raw(np.where(na, sig.minimum, x))
            is_na = np.zeros(len(v), bool)
        return raw, na | low | high, is_na, int(low.sum() + high.sum()), x

    def _encode_speed(self, ms, ma, speed, accel, quality, radius):
        sv, bad1, na1, n1, _ = self._value(ms.signals["Speed"], speed)
        with np.errstate(invalid="ignore"):
            lin = np.where(np.isfinite(speed), radius * np.abs(speed), np.nan)
        lv, bad2, _, n2, _ = self._value(ms.signals["LinearSpeed"], lin)
        q = np.where((bad1 | bad2) & (quality == QUALITY_VALID), np.maximum(quality, QUALITY_DEGRADED), quality)
        q = np.where(na1 & (q < QUALITY_INVALID) & (q != QUALITY_INITIALISING), QUALITY_INVALID, q)
        av, bad3, na3, n3, _ = self._value(ma.signals["Accel"], accel)
        qa = np.where(bad3 & (q == QUALITY_VALID), QUALITY_DEGRADED, q)
        qa = np.where(na3 & (qa < QUALITY_INVALID), QUALITY_INVALID, qa)
        return {"Speed": sv, "LinearSpeed": lv, "Quality": q}, {"Accel": av, "Quality": qa}, n1 + n2 + n3

    def _encode_lock(self, ml, locked, slip, ltime):
        sig = ml.signals["Slip"]
        v = np.asarray(slip, float)
        na = ~np.isfinite(v)
        low, high = ~na & (v < sig.minimum), ~na & (v > sig.maximum)
        x = np.where(low, sig.minimum, np.where(high, sig.maximum, v))
        s = np.rint(np.where(na, 0.0, x))                       # round(s) before encoding
        raw = np.where(na, sig.choices["NotAvailable"], ml.signals["Slip"].to_raw(s))
        lt = np.minimum(65535, np.maximum(0, np.trunc(ltime))).astype(np.int64)
        return {"Locked": np.asarray(locked, np.int64), "Slip": raw, "LockedTime": lt}, int(low.sum() + high.sum())

    def _encode_diag(self, md, model):
        raws = {"FaultCode": np.zeros(len(next(iter(model.values()))), np.int64)}
        nsat = 0
        for name in diag_mod.KEYS:
            raw, _, _, ns, _ = self._value(md.signals[name], model[name])
            raws[name] = raw
            nsat += ns
        return raws, nsat

    def _encode_status(self, mst, T, i):
        # mirror: GatewayCore._status_frame + OutputEncoder.status
        prev = np.concatenate(([-1], i[:-1]))
        received = i - prev
        bits = np.cumsum(8 * np.minimum(self.dlc, 8) + 44 + (34 + 8 * np.minimum(self.dlc, 8) - 1) // 4 + 3)
        bits_prev = np.concatenate(([0], bits[i[:-1]]))
        pbits = bits[i] - bits_prev
        lost = self.lost_cum[i]
        lost_p = lost - np.concatenate(([0], lost[:-1]))
        load = 100.0 * pbits / core_mod.STATUS_PERIOD / 1e6
        busload = np.minimum(127.5, np.maximum(0.0, np.rint(load * 2) / 2))
        raws = {"Uptime": np.minimum(65535, np.trunc(T - self.tus[0]).astype(np.int64)),
                "FramesReceived": np.minimum(65535, received), "FramesRejected": np.zeros(len(T), np.int64),
                "FramesLost": np.minimum(255, lost_p), "BusLoad": mst.signals["BusLoad"].to_raw(busload)}
        for w in WHEELS:
            raws[f"Fault{w}"] = np.full(len(T), 0 if w in self.pipes else 3, np.int64)
        return raws

    def _diag_models(self, w, trig):
        """mirror: WheelPipeline.sensor_model() at each DIAG trigger frame: the last DIAG_WINDOW samples."""
        m = len(trig)
        out = {k: np.full(m, np.nan) for k in diag_mod.KEYS}
        sc = self.sc.get(w)
        if sc is None:
            return out, 0
        S, C = sc.samples
        k = self._latest(sc.gi, trig)
        end = 2 * (k + 1)                       # samples appended so far
        W = P.DIAG_WINDOW
        full = end >= W
        idx = np.flatnonzero(full)
        codecs = self.codec[f"WHEEL_DIAG_{w}"].signals
        n_exact = 0
        if len(idx):
            cols = end[idx, None] - W + np.arange(W)
            res, n_exact = diag_mod.fit_windows(S[cols], C[cols], codecs)
            for key in diag_mod.KEYS:
                out[key][idx] = res[key]
        from ..sincos_model import fit_sincos_ellipse
        for j in np.flatnonzero(~full & (end > 0)):
            e = end[j]
            r = fit_sincos_ellipse(S[:e], C[:e])
            for key in diag_mod.KEYS:
                out[key][j] = r.get(key, math.nan)
            n_exact += 1
        return out, n_exact

    # ------------------------------------------------------------ counters
    def _counters(self, sent, saturated) -> dict:
        """GatewayCore.counters() of a core in the state the streaming path leaves it in."""
        c = self.core
        c.stats.received = self.n
        c.stats.accepted = self.accepted
        c.stats.ignored = self.ignored
        c.stats.sent = Counter(sent)
        c.decoder.flagged = Counter(self.flagged)
        c.decoder.lost_frames = int(self.lost_cum[-1]) if self.n else 0
        c.encoder.saturated = Counter({("all", "all"): saturated}) if saturated else Counter()
        for w, pipe in self.pipes.items():
            pipe.counters["sincos_frames"] = len(self.sc[w].gi) if w in self.sc else 0
            pipe.counters["encoder_frames"] = len(self.en[w].gi) if w in self.en else 0
            pipe.counters["estimates"] = self.estimates[w]
        return c.counters()


def run_fast(table: FrameTable, config, db=None, calibration=None) -> FastResult:
    """Outputs and counters of the streaming replay of ``table``, or ``NotEligible``."""
    t0, c0 = time.perf_counter(), time.process_time()
    g = FastGateway(config, db=db, calibration=calibration)
    setup = (time.perf_counter() - t0, time.process_time() - c0)
    res = g.run(table)
    res.info["stages"] = {"setup": setup[0], **res.info["stages"]}
    res.info["stages_cpu"] = {"setup": setup[1], **res.info["stages_cpu"]}
    return res
