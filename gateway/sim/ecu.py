"""Simulated sensor ECUs: turn a scenario and sensor models into the ICD's CAN frames.

Frames are generated for a whole scenario at once (vectorised), then either
written to a log or sent on a live bus paced in real time (``send_frames``).
Each ECU has its own free-running clock: a random start value (so counters and
24-bit timestamps wrap during a test) and an optional drift in ppm.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import can
import numpy as np

from ..codec import load_dbc
from .scenarios import WHEELS, Scenario
from .sensors import ADC_LSB, FIELD_LIMITS, SinCosSensor, ToneWheel


@dataclass
class WheelSensors:
    """Which sensors a simulated wheel has, and their models."""

    sincos: SinCosSensor | None = field(default_factory=SinCosSensor)
    encoder: ToneWheel | None = field(default_factory=ToneWheel)
    sincos_drift_ppm: float = 0.0
    encoder_drift_ppm: float = 0.0
    sincos_latency_s: float = 0.0   # extra delay latch -> bus of this ECU (filtering, buffering): arrival only
    encoder_latency_s: float = 0.0


SINCOS_RATE = 1000.0   # Hz, two samples per frame
ENC_PERIOD = 0.005     # s
REF_PERIOD = 0.010     # s
BUS_LATENCY = 150e-6   # s from latch to arrival (one frame time plus arbitration)


def _late(frames, latency: float):
    """An ECU that holds each frame ``latency`` longer before it reaches the bus (its samples are latched on
    time; only arrival moves, which the gateway cannot tell from motion with one sensor)."""
    return frames if not latency else [(t + latency, i, d) for t, i, d in frames]


def generate_frames(scenario: Scenario, wheels: dict[str, WheelSensors], seed: int = 0,
                    vehicle_ref: bool = True, dbc=None, t0: float = 0.0) -> list[can.Message]:
    """All frames of all ECUs for the scenario, time-ordered, timestamps = arrival time (t0 + true time)."""
    db = dbc or load_dbc()
    rng = np.random.default_rng(seed)
    frames: list[tuple[float, int, bytes]] = []
    for wheel in WHEELS:
        cfg = wheels.get(wheel)
        if cfg is None:
            continue
        motion = scenario.wheels[wheel]
        if cfg.sincos is not None:
            frames += _late(_sincos_frames(db, wheel, motion, cfg.sincos, cfg.sincos_drift_ppm, scenario.duration,
                                           rng), cfg.sincos_latency_s)
        if cfg.encoder is not None:
            frames += _late(_encoder_frames(db, wheel, motion, cfg.encoder, cfg.encoder_drift_ppm,
                                            scenario.duration, rng), cfg.encoder_latency_s)
    if vehicle_ref:
        frames += _ref_frames(db, scenario, rng)
    frames.sort(key=lambda f: f[0])
    return [can.Message(timestamp=float(t0 + t), arbitration_id=i, data=d, is_extended_id=False, channel=None)
            for t, i, d in frames]


def _ecu_clock(rng, drift_ppm, span):
    """ECU clock: ecu_time = offset + true_time * (1 + drift); offset random within its counter span."""
    return float(rng.uniform(0, span)), 1.0 + drift_ppm * 1e-6


def _sincos_frames(db, wheel, motion, sensor: SinCosSensor, drift_ppm, duration, rng):
    msg = db.get_message_by_name(f"SINCOS_{wheel}")
    n0 = int(rng.integers(0, 128)) * 2           # counter start, even
    phase = float(rng.uniform(0, 1e-3))          # first sample instant within the first millisecond
    scale = 1.0 + drift_ppm * 1e-6
    n = np.arange(int((duration - phase) * SINCOS_RATE * scale) // 2 * 2)
    t_true = (phase + n / SINCOS_RATE) / scale
    rs, rc, over = sensor.sample(motion, t_true, rng)
    out = []
    for k in range(0, len(n) - 1, 2):
        status = int(over[k] or over[k + 1])
        data = msg.encode({"Counter": (n0 + k) % 256, "Sin0": rs[k] * ADC_LSB, "Cos0": rc[k] * ADC_LSB,
                           "Sin1": rs[k + 1] * ADC_LSB, "Cos1": rc[k + 1] * ADC_LSB, "Status": status},
                          strict=False)
        out.append((t_true[k + 1] + BUS_LATENCY, msg.frame_id, data))
    return out


def _encoder_frames(db, wheel, motion, wheel_model: ToneWheel, drift_ppm, duration, rng):
    msg = db.get_message_by_name(f"ENC_{wheel}")
    off, scale = _ecu_clock(rng, drift_ppm, 2 ** 24 * 1e-6)
    count0 = int(rng.integers(0, 65536))
    edges = wheel_model.edge_times(motion)
    first = float(rng.uniform(0, ENC_PERIOD))
    t_frames = np.arange(first, duration, ENC_PERIOD / scale)
    n_edges = np.searchsorted(edges, t_frames, side="right")
    ticks = lambda t: np.floor((off + np.asarray(t) * scale) * 1e6).astype(np.int64) % (1 << 24)
    last_tick = np.where(n_edges > 0, ticks(edges[np.maximum(n_edges - 1, 0)]), 0)
    frame_tick = ticks(t_frames)
    out = []
    for k in range(len(t_frames)):
        data = msg.encode({"EdgeCount": (count0 + int(n_edges[k])) % 65536, "LastEdgeTime": int(last_tick[k]),
                           "FrameTime": int(frame_tick[k])})
        out.append((t_frames[k] + BUS_LATENCY, msg.frame_id, data))
    return out


def _ref_frames(db, scenario, rng):
    msg = db.get_message_by_name("VEHICLE_REF")
    t = np.arange(float(rng.uniform(0, REF_PERIOD)), scenario.duration, REF_PERIOD)
    v = np.clip(scenario.vehicle_speed_at(t), 0.0, 655.34)
    return [(tk + BUS_LATENCY, msg.frame_id, msg.encode({"RefSpeed": round(float(vk), 2), "Counter": k % 16}))
            for k, (tk, vk) in enumerate(zip(t, v))]


def write_log(path, frames, channel: str = "can0") -> None:
    """Write frames with python-can's writer chosen by suffix (.log = candump -L, .asc, .blf, .csv ...)."""
    with can.Logger(str(path)) as writer:
        for m in frames:
            if m.channel is None:
                m.channel = channel
            writer.on_message_received(m)


def send_frames(bus: can.BusABC, frames, realtime: bool = True, stop=None, failed: list | None = None) -> int:
    """Send frames on a bus; with ``realtime`` keep their relative timing. Returns frames sent.

    A send the bus refuses (link down, transmit queue full) is dropped like a real ECU would drop
    it and counted in ``failed`` (a one-element list) instead of stopping the ECU."""
    start = time.monotonic()
    t_first = frames[0].timestamp if frames else 0.0
    sent = 0
    for m in frames:
        if stop is not None and stop.is_set():
            break
        if realtime:
            delay = (m.timestamp - t_first) - (time.monotonic() - start)
            if delay > 0:
                time.sleep(delay)
        try:
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
            sent += 1
        except can.CanError:
            if failed is not None:
                failed[0] += 1
    return sent


def sensors_for(config, effects: dict[str, float] | None = None) -> dict[str, WheelSensors]:
    """Simulated sensors matching a gateway configuration (sensors fitted, periods, ppr).

    ``effects`` sets sensor-model fields, ``[POS.]sincos.FIELD``, ``[POS.]encoder.FIELD`` or
    ``[POS.]sincos_drift_ppm`` / ``encoder_drift_ppm`` / ``sincos_latency_s`` / ``encoder_latency_s``
    (no POS: every wheel), e.g.
    ``{"sincos.offset_sin": 0.05, "FL.encoder.eccentricity": 0.002}``."""
    out = {}
    for pos, spec in config.wheels.items():
        out[pos] = WheelSensors(
            sincos=SinCosSensor(periods=spec.periods) if spec.has_sincos else None,
            encoder=ToneWheel(ppr=spec.ppr) if spec.has_encoder else None)
    for key, value in (effects or {}).items():
        parts = key.split(".")
        targets = [parts.pop(0)] if parts[0] in ("FL", "FR", "RL", "RR") else list(out)
        for pos in targets:
            ws = out.get(pos)
            if ws is None:
                raise ValueError(f"effect {key!r}: wheel {pos} is not simulated")
            if len(parts) == 1 and hasattr(ws, parts[0]) and parts[0].endswith(("_ppm", "_latency_s")):
                setattr(ws, parts[0], float(value))
            elif len(parts) == 2 and parts[0] in ("sincos", "encoder"):
                model = getattr(ws, parts[0])
                if model is None:
                    raise ValueError(f"effect {key!r}: wheel {pos} has no {parts[0]} sensor")
                if not hasattr(model, parts[1]):
                    raise ValueError(f"effect {key!r}: {type(model).__name__} has no field {parts[1]!r}")
                lo, hi, unit = FIELD_LIMITS.get(parts[1], (-math.inf, math.inf, ""))
                if not lo <= float(value) <= hi:
                    raise ValueError(f"effect {key!r}: {float(value):g} is outside {lo:g} .. {hi:g} {unit}")
                setattr(model, parts[1], type(getattr(model, parts[1]))(value))
            else:
                raise ValueError(f"effect {key!r}: expected [POS.]sincos.FIELD, [POS.]encoder.FIELD or "
                                 f"[POS.]sincos_drift_ppm / encoder_drift_ppm / sincos_latency_s / "
                                 f"encoder_latency_s")
    return out


async def send_frames_async(bus: can.BusABC, frames, realtime: bool = True, clock=time.monotonic) -> int:
    """asyncio task form of ``send_frames``: sends every frame that is due, then yields to the loop."""
    import asyncio
    start = clock()
    t_first = frames[0].timestamp if frames else 0.0
    i = 0
    while i < len(frames):
        elapsed = clock() - start
        while i < len(frames) and (not realtime or frames[i].timestamp - t_first <= elapsed):
            m = frames[i]
            bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
            i += 1
            if not realtime and i % 64 == 0:
                break
        await asyncio.sleep(0.0005 if realtime else 0)
    return i
