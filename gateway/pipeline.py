"""One wheel's processing: inputs -> estimator(s) -> health -> best estimate -> lock detector.

Pure: no bus, no clock. ``GatewayCore`` feeds it typed frames (from
``gateway.codec``) and asks it for the output at each output tick.

Time bases: estimators work on the ECU's own clock (Sin-Cos sample index /
1 kHz, the tone-wheel ECU's 1 MHz counter). Each stream's offset to the bus
clock is tracked as the lower envelope of (arrival - ECU time), the usual
one-way clock estimate: transport delay only ever adds, so the minimum is the
best bound; it may rise by 100 ppm of elapsed time to follow ECU clock drift.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .codec import QUALITY_DEGRADED, QUALITY_INITIALISING, QUALITY_INVALID, QUALITY_VALID, SINCOS_RATE
from .config import WheelSpec
from .estimators import DEFAULT_ENCODER, DEFAULT_SINCOS, Estimate, make_estimator, sensor_of
from .faults import (DISAGREE_ABS, DISAGREE_MAX_LAG, DISAGREE_REL, DISAGREE_TIME, INVALIDATING, LOS_RADIUS,
                     MAX_PLAUSIBLE_ACCEL, MAX_PLAUSIBLE_SPEED, RADIUS_BAND, Fault, FaultLatch)
from .lock import LockDetector
from .sincos_model import fit_sincos_ellipse

ADC_RAIL = 5.115          # V: within one LSB of the 12-bit rails (+5.1175 / -5.12)
DRIFT_ALLOWANCE = 100e-6  # s/s the clock offset may rise (ECU crystal tolerance)
DIAG_WINDOW = 100         # samples (100 ms) for the online sensor model


class _ClockOffset:
    __slots__ = ("offset", "t")

    def __init__(self):
        self.offset = None
        self.t = None

    def update(self, arrival: float, ecu_time: float) -> None:
        off = arrival - ecu_time
        if self.offset is None:
            self.offset = off
        else:
            self.offset = min(self.offset + DRIFT_ALLOWANCE * max(0.0, arrival - self.t), off)
        self.t = arrival

    def to_bus(self, ecu_time: float) -> float:
        return ecu_time + (self.offset or 0.0)


@dataclass(slots=True)
class WheelOutput:
    speed: float        # rad/s, NaN when not available
    accel: float        # rad/s^2
    quality: int
    source: str         # "sincos", "encoder" or "none"
    t_estimate: float   # bus time the value describes (NaN when none)
    held: bool = False  # an old value repeated (MT with no new edge): shown, flagged, never decided on


class WheelPipeline:
    def __init__(self, spec: WheelSpec, start_time: float | None = None, calibration=None):
        self.spec = spec
        self.position = spec.position
        self.calibration = calibration   # object with .apply(sin0, cos0, sin1, cos1) or None
        kind = sensor_of(spec.primary)
        self.primary = kind
        if kind == "both":
            self.fused = make_estimator(spec.primary, sample_rate=SINCOS_RATE, periods=spec.periods, ppr=spec.ppr)
        else:
            self.fused = None
        self.sincos = make_estimator(spec.primary if kind == "sincos" else DEFAULT_SINCOS,
                                     sample_rate=SINCOS_RATE, periods=spec.periods) if spec.has_sincos else None
        self.encoder = make_estimator(spec.primary if kind == "encoder" else DEFAULT_ENCODER,
                                      ppr=spec.ppr) if spec.has_encoder else None
        if self.encoder is not None and hasattr(calibration, "wrap_encoder"):
            self.encoder = calibration.wrap_encoder(self.encoder)   # e.g. per-tooth angle corrections
        if self.sincos is not None and hasattr(calibration, "wrap_sincos"):
            self.sincos = calibration.wrap_sincos(self.sincos)      # e.g. the ECU's sample-clock rate
        self.lock = LockDetector(spec.lock_thresholds)
        self.faults = FaultLatch()
        self._order = {"sincos": ("sincos", "encoder"), "encoder": ("encoder", "sincos"),
                       "both": ("fused", "sincos", "encoder")}[kind]
        self.sc_clock, self.enc_clock = _ClockOffset(), _ClockOffset()
        self.sc_est: Estimate | None = None
        self.enc_est: Estimate | None = None
        self.fused_est: Estimate | None = None
        self.sc_arrival = self.enc_arrival = None
        self.start_time = start_time
        # sin and cos apart: two arrays from float deques cost 11 us, one from a deque of pairs 41 us
        self._diag_sin: deque[float] = deque(maxlen=DIAG_WINDOW)
        self._diag_cos: deque[float] = deque(maxlen=DIAG_WINDOW)
        self._disagree_since = None
        self._disagree_n, self._disagree_last = 0, None
        # calibrated relative latency of the two sensors (analysis: sensor_relative_delay): cross-check only
        self._sensor_lag = float(getattr(calibration, "sensor_lag_s", 0.0) or 0.0)
        self._prev_enc = None
        self.counters = {"sincos_frames": 0, "encoder_frames": 0, "estimates": 0, "restarts": 0,
                         "bridged_gaps": 0, "implausible_encoder_frames": 0}

    # ------------------------------------------------------------ inputs
    def on_sincos(self, f) -> None:
        t = f.t
        if self.sc_arrival is None and self.start_time is None:
            self.start_time = t
        self.counters["sincos_frames"] += 1
        if f.resync:
            self.sc_clock = _ClockOffset()   # a restarted ECU has a new time base
        if f.gap or f.resync:
            # Missing samples break the equal spacing the polynomial fit needs: restart, say so.
            self.faults.raise_(Fault.COUNTER_GAP, t)
            self.counters["restarts"] += 1
            self.sincos.reset()
            self.sc_est = None
            if self.fused is not None:
                self.fused.reset_sincos()
            self._diag_sin.clear()
            self._diag_cos.clear()
        s0, c0, s1, c1 = f.sin0, f.cos0, f.sin1, f.cos1
        if f.status & 0x01 or max(abs(s0), abs(c0), abs(s1), abs(c1)) >= ADC_RAIL:
            self.faults.raise_(Fault.CLIPPING, t)
        if f.status & 0x02:
            self.faults.raise_(Fault.SUPPLY_FAULT, t)
        if self.calibration is not None:
            s0, c0, s1, c1 = self.calibration.apply(s0, c0, s1, c1)
        t0 = f.index / SINCOS_RATE
        self.sc_clock.update(t, t0 + 1.0 / SINCOS_RATE)
        # both samples in, one estimate out: nothing downstream looks at the first sample's estimate
        self.sincos.push(t0, s0, c0)
        self.sincos.push(t0 + 1.0 / SINCOS_RATE, s1, c1)
        e = self.sincos.estimate()
        if e is not None:
            self.sc_est = e
            self.counters["estimates"] += 1
        if self.fused is not None:
            self.fused.update_sincos(t0, s0, c0)
            fe = self.fused.update_sincos(t0 + 1.0 / SINCOS_RATE, s1, c1)
            if fe is not None:
                self.fused_est = fe
        self._diag_sin.extend((s0, s1))
        self._diag_cos.extend((c0, c1))
        self.sc_arrival = t
        e = self.sc_est
        if e is not None:
            if e.radius < LOS_RADIUS:
                self.faults.raise_(Fault.LOSS_OF_SIGNAL, t)
            elif not RADIUS_BAND[0] <= e.radius <= RADIUS_BAND[1]:
                self.faults.raise_(Fault.DEGRADED_SIGNAL, t)
            if self._check_divergence(e, t):
                # recovery rule: a diverged estimator restarts from fresh samples (its state is not trusted)
                self.sincos.reset()
                self.sc_est = None
                self.counters["restarts"] += 1
        self._check_agreement(t)

    def on_encoder(self, f) -> None:
        t = f.t
        if self.enc_arrival is None and self.start_time is None:
            self.start_time = t
        self.counters["encoder_frames"] += 1
        if f.resync:
            # a restarted ECU: new time base, and its edge count says nothing about the old one
            self.enc_clock = _ClockOffset()
            self.encoder.reset()
            self.enc_est = None
            self._prev_enc = None
            self.faults.raise_(Fault.COUNTER_GAP, t)
            self.counters["restarts"] += 1
        prev = self._prev_enc
        if prev is not None:
            edges = f.edge_count - prev.edge_count
            span = f.frame_time - prev.frame_time
            max_edges = MAX_PLAUSIBLE_SPEED * self.spec.ppr / (2 * math.pi) * span + 2
            if edges > max_edges or f.last_edge_time < prev.last_edge_time or f.last_edge_time > f.frame_time:
                # Faster than any wheel turns, or edge time running backwards: do not believe it.
                self.faults.raise_(Fault.IMPLAUSIBLE_ENCODER, t)
                self.counters["implausible_encoder_frames"] += 1
                self.encoder.reset()
                self.enc_est = None
                self._prev_enc = f
                self.enc_arrival = t
                return
        if f.gap:
            # MT and TSA work on edge counts and times, so a lost ENC frame only widens one window: bridged.
            self.faults.raise_(Fault.COUNTER_GAP, t)
            self.counters["bridged_gaps"] += 1
        self._prev_enc = f
        self.enc_clock.update(t, f.frame_time)
        e = self.encoder.update(f.edge_count, f.last_edge_time, f.frame_time)
        if self.fused is not None:
            fe = self.fused.update_encoder(f.edge_count, f.last_edge_time, f.frame_time)
            if fe is not None:
                self.fused_est = fe
        if e is not None:
            self.enc_est = e
            if not e.stale:
                self.counters["estimates"] += 1
                self._check_divergence(e, t)
        self.enc_arrival = t
        self._check_agreement(t)

    def _check_divergence(self, e: Estimate, t: float) -> bool:
        if not math.isfinite(e.speed) or abs(e.speed) > MAX_PLAUSIBLE_SPEED or \
                (math.isfinite(e.accel) and abs(e.accel) > MAX_PLAUSIBLE_ACCEL):
            self.faults.raise_(Fault.ESTIMATOR_DIVERGENCE, t)
            return True
        return False

    def _check_agreement(self, t: float) -> None:
        sc, en = self.sc_est, self.enc_est
        if sc is None or en is None or not math.isfinite(sc.speed) or not math.isfinite(en.speed):
            self._disagree_since = None
            return
        if en.stale:
            return  # between encoder updates nothing new to compare: keep the verdict running
        # Compare at the encoder estimate's instant (bus clock), extrapolating the Sin-Cos value.
        t_sc = self.sc_clock.to_bus(sc.t) - self._sensor_lag   # the instant the Sin-Cos value describes
        t_en = self.enc_clock.to_bus(en.t)
        if abs(t_en - t_sc) > DISAGREE_MAX_LAG:
            # the encoder value averages over a long window (slow wheel): not comparable to an instant
            return
        a = sc.accel if math.isfinite(sc.accel) else 0.0
        predicted = abs(sc.speed + a * (t_en - t_sc))
        if abs(predicted - en.speed) > max(DISAGREE_ABS, DISAGREE_REL * max(predicted, en.speed)):
            if self._disagree_since is None:
                self._disagree_since, self._disagree_n = t, 0
            self._disagree_n += en.t != self._disagree_last
            self._disagree_last = en.t
            # persistent over time *and* over several independent encoder updates, not one noisy pair
            if t - self._disagree_since >= DISAGREE_TIME and self._disagree_n >= 4:
                self.faults.raise_(Fault.SENSOR_DISAGREEMENT, t)
        else:
            self._disagree_since = None

    # ------------------------------------------------------------ outputs
    def output(self, now: float) -> WheelOutput:
        """The value to send at bus time ``now`` and its Quality."""
        timeout = self.spec.stale_timeout
        sc_arr, en_arr = self.sc_arrival, self.enc_arrival
        sc_fresh = sc_arr is not None and now - sc_arr <= timeout
        en_fresh = en_arr is not None and now - en_arr <= timeout
        if (self.sincos is not None and not sc_fresh) or (self.encoder is not None and not en_fresh):
            started = self.start_time if self.start_time is not None else now
            if (self.sincos is not None and not sc_fresh and (sc_arr is not None or now - started > 1.0)) or \
                    (self.encoder is not None and not en_fresh and (en_arr is not None or now - started > 1.0)):
                self.faults.raise_(Fault.STALE_INPUT, now)
        active = self.faults.active(now)
        sincos_bad = bool(active) and (Fault.LOSS_OF_SIGNAL in active or Fault.ESTIMATOR_DIVERGENCE in active)
        for rank, name in enumerate(self._order):
            if name == "sincos":
                e, fresh, clock = self.sc_est, sc_fresh, self.sc_clock
            elif name == "encoder":
                e, fresh, clock = self.enc_est, en_fresh, self.enc_clock
            else:  # fused: fresh by the stream its value came from
                e = self.fused_est
                if e is None:
                    continue
                on_sincos = e.source == "sincos"
                fresh, clock = (sc_fresh, self.sc_clock) if on_sincos else (en_fresh, self.enc_clock)
            if e is None or not fresh or not math.isfinite(e.speed):
                continue
            if sincos_bad and e.source == "sincos":
                continue  # the Sin-Cos signal is not believable: fall back to the other sensor
            q = QUALITY_VALID if rank == 0 and not active and not e.stale else QUALITY_DEGRADED
            return WheelOutput(e.speed, e.accel, q, e.source, clock.to_bus(e.t), e.stale)
        warming = (self.sincos is not None and sc_fresh and self.sc_est is None) or \
                  (self.encoder is not None and en_fresh and self.enc_est is None)
        started = self.start_time if self.start_time is not None else now
        if sincos_bad or Fault.STALE_INPUT in active:
            q = QUALITY_INVALID
        elif warming or now - started <= 1.0:
            q = QUALITY_INITIALISING   # first samples, or re-filling the window after a restart
        else:
            q = QUALITY_INVALID
        return WheelOutput(float("nan"), float("nan"), q, "none", float("nan"))

    def update_lock(self, now: float, reference_speed: float | None) -> bool:
        """Step the lock detector with the current best estimate; True when Locked changed."""
        o = self.output(now)
        if o.quality in (QUALITY_VALID, QUALITY_DEGRADED) and not o.held:
            lin = self.spec.radius * o.speed
        else:
            lin = float("nan")
        return self.lock.update(now, lin, reference_speed)

    def linear_speed(self, now: float) -> float | None:
        o = self.output(now)
        if o.quality in (QUALITY_VALID, QUALITY_DEGRADED) and math.isfinite(o.speed):
            return self.spec.radius * abs(o.speed)
        return None

    def sensor_model(self) -> dict[str, float]:
        n = len(self._diag_sin)
        if not n:
            return {}
        return fit_sincos_ellipse(np.fromiter(self._diag_sin, float, n), np.fromiter(self._diag_cos, float, n))

    def fault_class(self, now: float) -> int:
        active = self.faults.active(now)
        if not active:
            return 0
        return 2 if any(f in INVALIDATING for f in active) else 1
