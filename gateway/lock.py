"""Wheel lock detection: the thresholds and their reasoning (the detector is ``gateway.engine.wheel.update_lock``,
stepped with each new speed estimate).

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
