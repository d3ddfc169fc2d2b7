"""Wheel motion scenarios: true angle, speed and acceleration of each wheel and the vehicle speed.

Each scenario is integrated on a fine time grid (10 kHz) so that sensor models
can sample the angle at any instant by interpolation. The braking scenarios
follow Alcazar Vargas et al. (2021), section 3.1: ``linear`` omega = 100 - 100 t,
``parabolic`` omega = 100 - 100 t^2, and the ABS manoeuvre (30 m/s, R = 0.30 m,
10 m/s^2, angular deceleration up to 500 and acceleration up to 1500 rad/s^2,
slip between 20 and 80 %, vehicle stopped after 3 s of braking).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

WHEELS = ("FL", "FR", "RL", "RR")
FINE_RATE = 10_000.0


@dataclass
class WheelMotion:
    """True motion of one wheel on the fine grid."""

    t: np.ndarray
    omega: np.ndarray
    alpha: np.ndarray
    theta: np.ndarray = field(init=False)

    def __post_init__(self):
        dt = np.diff(self.t)
        self.theta = np.concatenate(([0.0], np.cumsum(0.5 * (self.omega[1:] + self.omega[:-1]) * dt)))

    def at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """theta, omega, alpha at arbitrary times (cubic-accurate angle: Hermite with the known speed)."""
        t = np.asarray(t, float)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        h = self.t[i + 1] - self.t[i]
        s = (t - self.t[i]) / h
        w0, w1 = self.omega[i], self.omega[i + 1]
        # Integral of the linearly interpolated speed: exact for piecewise-constant acceleration.
        theta = self.theta[i] + h * (w0 * s + 0.5 * (w1 - w0) * s * s)
        omega = w0 + (w1 - w0) * s
        alpha = self.alpha[i] + (self.alpha[i + 1] - self.alpha[i]) * s
        return theta, omega, alpha


@dataclass
class Scenario:
    name: str
    duration: float
    wheels: dict[str, WheelMotion]
    vehicle_speed: np.ndarray  # m/s on the same fine grid
    t: np.ndarray
    lock_time: dict[str, float]  # wheel -> first instant of true lock (omega reaches 0 while vehicle moves)

    def vehicle_speed_at(self, t):
        return np.interp(t, self.t, self.vehicle_speed)


def _grid(duration: float) -> np.ndarray:
    n = int(round(duration * FINE_RATE)) + 1
    return np.arange(n) / FINE_RATE


def _motion(t, omega) -> WheelMotion:
    alpha = np.gradient(omega, t)
    return WheelMotion(t, omega, alpha)


def _abs_wheel(t, v, radius, lock_at=None, phase=0.0):
    """Rate-limited slip cycling between 20 and 80 %, the paper's ABS manoeuvre."""
    omega = np.empty_like(t)
    dt = t[1] - t[0]
    w = v[0] / radius
    direction = -1.0  # start by decelerating into slip
    for i, (ti, vi) in enumerate(zip(t, v)):
        wv = vi / radius
        if ti < 1.0 + phase:
            w = wv
        elif lock_at is not None and ti >= lock_at:
            w = max(0.0, w - 500.0 * dt)
        else:
            slip = 1.0 - w / wv if wv > 0.5 else 0.0
            if direction < 0 and slip >= 0.8:
                direction = 1.0
            elif direction > 0 and slip <= 0.2:
                direction = -1.0
            w += (-500.0 if direction < 0 else 1500.0) * dt
            w = min(max(w, 0.0), wv)
            if wv <= 0.0:
                w = 0.0
        omega[i] = w
    return omega


def make_scenario(name: str, duration: float | None = None, radius: float = 0.30,
                  speed: float | None = None) -> Scenario:
    """Build a named scenario. ``speed`` sets the constant speed (rad/s) where the scenario has one."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}")
    default_duration, builder = SCENARIOS[name]
    duration = float(duration if duration is not None else default_duration)
    if duration <= 0:
        raise ValueError(f"duration must be > 0 s, got {duration}")
    t = _grid(duration)
    omegas, v, lock = builder(t, radius, speed)
    wheels = {w: _motion(t, omegas[w]) for w in WHEELS}
    return Scenario(name, duration, wheels, v, t, lock)


def _same(omega):
    return {w: omega for w in WHEELS}


def _constant(t, r, speed):
    w = np.full_like(t, 60.0 if speed is None else float(speed))
    return _same(w), np.abs(w) * r, {}


def _linear(t, r, speed):
    w0 = 100.0 if speed is None else float(speed)
    w = np.maximum(w0 - 100.0 * t, 0.0)
    return _same(w), w * r, {}


def _parabolic(t, r, speed):
    w0 = 100.0 if speed is None else float(speed)
    w = np.maximum(w0 - 100.0 * t * t, 0.0)
    return _same(w), w * r, {}


def _vehicle_braking(t, v0=30.0, decel=10.0, t_brake=1.0):
    return np.maximum(v0 - decel * np.maximum(t - t_brake, 0.0), 0.0)


def _abs(t, r, speed):
    v = _vehicle_braking(t)
    lock_at = 3.2  # the manoeuvre ends in lock: the controller gives up at about 8 m/s
    omegas = {w: _abs_wheel(t, v, r, lock_at=lock_at + 0.05 * i, phase=0.02 * i)
              for i, w in enumerate(WHEELS)}
    return omegas, v, {w: _first_zero(t, omegas[w], v) for w in WHEELS}


def _lock(t, r, speed):
    """Front-left wheel locks under hard braking at 1.0 s while the others keep rolling."""
    v = _vehicle_braking(t, v0=30.0, decel=8.0, t_brake=0.5)
    rolling = v / r * 0.97
    locked = np.minimum(rolling, np.maximum(0.0, v[0] / r - 400.0 * np.maximum(t - 0.75, 0.0)))
    omegas = {"FL": locked, "FR": rolling, "RL": rolling, "RR": rolling}
    return omegas, v, {"FL": _first_zero(t, locked, v)}


def _crawl(t, r, speed):
    """Crawling between 0.1 and 1 rad/s (a slow sine, 10 s period)."""
    w = 0.55 - 0.45 * np.cos(2 * np.pi * t / 10.0)
    return _same(w), w * r, {}


def _reverse(t, r, speed):
    """Forward, stop, reverse and back: omega = 5 cos(2 pi t / 4) rad/s."""
    w = 5.0 * np.cos(2 * np.pi * t / 4.0)
    return _same(w), np.abs(w) * r, {}


def _highspeed(t, r, speed):
    w = np.full_like(t, 230.0 if speed is None else float(speed))
    return _same(w), w * r, {}


def _torsional(t, r, speed):
    """Constant speed (``speed``, default 60 rad/s) with a true 14 Hz torsional oscillation of 3 rad/s
    amplitude (driveline/tyre mode): real wheel motion that both sensors see and nothing may learn."""
    w = (60.0 if speed is None else float(speed)) + TORSIONAL_AMPLITUDE * np.sin(2 * np.pi * TORSIONAL_HZ * t)
    return _same(w), np.abs(w) * r, {}


TORSIONAL_HZ, TORSIONAL_AMPLITUDE = 14.0, 3.0


def _first_zero(t, omega, v):
    idx = np.nonzero((omega <= 0.0) & (v > 0.5))[0]
    return float(t[idx[0]]) if len(idx) else float("nan")


SCENARIOS = {
    "constant": (2.0, _constant),
    "linear": (1.0, _linear),
    "parabolic": (1.0, _parabolic),
    "abs": (4.5, _abs),
    "lock": (2.5, _lock),
    "crawl": (10.0, _crawl),
    "reverse": (8.0, _reverse),
    "highspeed": (2.0, _highspeed),
    "torsional": (4.0, _torsional),
}
