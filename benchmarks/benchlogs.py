"""Simulated logs for the performance benchmarks (shared by benchmarks/offline.py, realtime.py and the tests).

``drive_scenario(duration)``: four wheels, both sensors, VEHICLE_REF - a healthy
drive with the speed varying smoothly between about 25 and 95 rad/s (8-28 m/s
on 0.30 m wheels), each wheel slightly different (cornering), no lock, no fault:
the common case of a recording. Built from the simulator's own ``WheelMotion``
and ``Scenario`` classes, so frames come from ``generate_frames`` exactly as for
the named scenarios (whose fine-grid integration in Python would make
30-minute logs slow to build).

``cached_log(minutes, seed)`` writes the candump log once into the cache
directory (``$GATEWAY_BENCH_CACHE`` or ``~/.cache/can-gateway-bench``) and reuses it.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from gateway.config import GatewayConfig
from gateway.sim import generate_frames, write_log
from gateway.sim.ecu import sensors_for
from gateway.sim.scenarios import FINE_RATE, WHEELS, Scenario, WheelMotion

VERSION = 1   # bump when the scenario changes (cache key)


def drive_scenario(duration: float, radius: float = 0.30) -> Scenario:
    n = int(round(duration * FINE_RATE)) + 1
    t = np.arange(n) / FINE_RATE
    base = 60.0 + 30.0 * np.sin(2 * np.pi * t / 47.0) + 5.0 * np.sin(2 * np.pi * t / 7.3)
    wheels = {}
    for i, w in enumerate(WHEELS):
        corner = 1.0 + 0.02 * np.sin(2 * np.pi * t / 31.0 + i)
        omega = base * corner
        wheels[w] = WheelMotion(t, omega, np.gradient(omega, t))
    v = base * radius
    return Scenario("drive", duration, wheels, v, t, {})


def cache_dir() -> Path:
    d = Path(os.environ.get("GATEWAY_BENCH_CACHE", Path.home() / ".cache" / "can-gateway-bench"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def frames_for(seconds: float, seed: int = 1):
    return generate_frames(drive_scenario(seconds), sensors_for(GatewayConfig()), seed=seed)


def cached_log(minutes: float, seed: int = 1, directory: Path | None = None, log=print) -> Path:
    d = directory or cache_dir()
    p = d / f"drive_{minutes:g}min_seed{seed}_v{VERSION}.log"
    if p.exists() and p.stat().st_size > 0:
        return p
    t0 = time.perf_counter()
    frames = frames_for(minutes * 60.0, seed)
    tmp = p.with_suffix(".tmp.log")
    write_log(tmp, frames)
    tmp.rename(p)
    if log:
        log(f"generated {p.name}: {len(frames)} frames in {time.perf_counter() - t0:.0f} s")
    return p
