"""A simulated fleet archive for tests and the benchmark: ``ROOT/VEHICLE/YYYY-MM-DD/HHMMSS.log``.

Short constant-speed logs of the simulated ECUs (``gateway.sim``); optionally one Sin-Cos sensor whose offset
grows day by day, one tone wheel that loses a tooth from a given day on, tone wheels that differ by day (a new
wheel, a re-mount), and one corrupt file.
"""
from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import build_config
from ..sim import generate_frames, make_scenario, write_log
from ..sim.ecu import sensors_for
from ..sim.sensors import ToneWheel


@dataclass
class MissingTooth(ToneWheel):
    """A tone wheel with tooth 0 broken off: one edge fewer per revolution, one double-length gap."""

    def edge_angles(self, theta_min, theta_max):
        e = super().edge_angles(theta_min, theta_max)
        k = np.rint(e / (2 * np.pi / self.ppr)).astype(int)
        return e[np.mod(k, self.ppr) != 0]


@dataclass
class FleetTruth:
    logs: list                    # every good log path
    corrupt: list                 # paths of corrupt files
    drift: tuple | None           # (vehicle, wheel, offsets per day)
    tooth: tuple | None           # (vehicle, wheel, first day without the tooth)
    days: list


def make_fleet(root, vehicles=("V01", "V02", "V03"), days=5, logs_per_day=2, duration=1.5,
               start=dt.date(2026, 11, 2), drift=("V01", "FL", 0.02, 0.01), tooth=("V02", "FR", 3),
               corrupt=("V03", 1), suffix=".log", seed=0, scenario="constant", tonewheels=None) -> FleetTruth:
    """``drift``: (vehicle, wheel, offset_sin on day 0, growth per day) in V; ``tooth``: (vehicle, wheel, index
    of the first day without it); ``corrupt``: (vehicle, day index) gets a file of garbage after a valid start;
    ``tonewheels``: {(vehicle, wheel): function of the day index returning that day's ``ToneWheel``}."""
    root = Path(root)
    cfg = build_config(None, ())
    rng = np.random.default_rng(seed)
    logs, bad = [], []
    day_names = [(start + dt.timedelta(days=d)).isoformat() for d in range(days)]
    offsets = [drift[2] + drift[3] * d for d in range(days)] if drift else None
    n = 0
    for v in vehicles:
        for d, day in enumerate(day_names):
            for j in range(logs_per_day):
                effects = {}
                if drift and v == drift[0]:
                    effects[f"{drift[1]}.sincos.offset_sin"] = offsets[d]
                sensors = sensors_for(cfg, effects)
                for (tv, tw), wheel_on in (tonewheels or {}).items():
                    if tv == v:
                        sensors[tw].encoder = wheel_on(d)
                if tooth and v == tooth[0] and d >= tooth[2]:
                    sensors[tooth[1]].encoder = MissingTooth(ppr=sensors[tooth[1]].encoder.ppr)
                t0 = dt.datetime.fromisoformat(day).replace(hour=8 + 3 * j, tzinfo=dt.timezone.utc)
                sc = make_scenario(scenario, duration, speed=float(rng.uniform(50.0, 80.0)))
                frames = generate_frames(sc, sensors, seed=seed * 100_000 + n, t0=t0.timestamp())
                p = root / v / day / f"{t0:%H%M%S}{suffix}"
                p.parent.mkdir(parents=True, exist_ok=True)
                write_log(p, frames)
                logs.append(str(p.resolve()))
                n += 1
    if corrupt:
        v, d = corrupt
        p = root / v / day_names[d] / f"235959{suffix}"
        good = Path(logs[0]).read_bytes()
        p.write_bytes(good[: len(good) // 3] + bytes(rng.integers(0, 256, 4096, dtype=np.uint8)))
        bad.append(str(p.resolve()))
    return FleetTruth(logs, bad, (drift[0], drift[1], offsets) if drift else None, tooth, day_names)
