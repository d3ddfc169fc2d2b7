"""Wheel lock detection: a pure state machine, stepped with each new speed estimate.

A wheel is *locked* when it (nearly) stops turning while the vehicle still moves.

Thresholds (defaults, all configurable per wheel):

lock_speed = 0.3 m/s
    peripheral wheel speed R|omega| below which the wheel counts as stopped.
    At R = 0.30 m that is 1 rad/s: about 3x the Savitzky-Golay estimator's
    noise (0.1-0.3 rad/s RMS), so noise alone does not cross it, yet a wheel
    decelerating at 500 rad/s^2 crosses it only 2 ms before true lock.
release_speed = 0.6 m/s
    hysteresis: the lock ends only when the wheel spins up past twice the lock
    threshold, so a locked wheel's noise cannot toggle the flag.
moving_speed = 2.0 m/s
    the vehicle must be faster than this (reference speed) for a stopped wheel
    to be a *lock*; below it a stopped wheel is a stopped vehicle and slip is
    meaningless (its denominator goes to zero). The lock also ends when the
    reference falls below moving_speed - 0.5 m/s.
slip_min_speed = 1.0 m/s
    below this reference speed Slip is sent as "not available".
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class LockThresholds:
    lock_speed: float = 0.3
    release_speed: float = 0.6
    moving_speed: float = 2.0
    slip_min_speed: float = 1.0

    def __post_init__(self):
        if not 0 < self.lock_speed < self.release_speed:
            raise ValueError(f"need 0 < lock-speed < release-speed, got {self.lock_speed} and {self.release_speed}")
        if self.moving_speed <= 0.5:
            raise ValueError(f"moving-speed must be > 0.5 m/s, got {self.moving_speed}")


class LockDetector:
    def __init__(self, thresholds: LockThresholds | None = None):
        self.th = thresholds or LockThresholds()
        self.locked = False
        self.since: float | None = None
        self.slip: float = float("nan")

    def update(self, t: float, wheel_linear_speed: float, reference_speed: float | None) -> bool:
        """Step with the wheel's signed peripheral speed (m/s) and the vehicle reference (m/s or None).

        Returns True when ``locked`` changed."""
        v = reference_speed
        w = abs(wheel_linear_speed) if math.isfinite(wheel_linear_speed) else float("nan")
        if v is not None and math.isfinite(v) and v > self.th.slip_min_speed and math.isfinite(wheel_linear_speed):
            self.slip = 100.0 * (wheel_linear_speed - v) / v
        else:
            self.slip = float("nan")
        was = self.locked
        if not math.isfinite(w) or v is None or not math.isfinite(v):
            pass  # nothing new to decide on: hold the state
        elif not self.locked:
            if w < self.th.lock_speed and v > self.th.moving_speed:
                self.locked, self.since = True, t
        elif w > self.th.release_speed or v < self.th.moving_speed - 0.5:
            self.locked, self.since = False, None
        return self.locked != was

    def locked_time_ms(self, t: float) -> float:
        return 0.0 if not self.locked or self.since is None else 1000.0 * max(0.0, t - self.since)
