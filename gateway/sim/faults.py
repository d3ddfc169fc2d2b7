"""Fault injection into simulated ECU frames: what a broken sensor, harness or ECU puts on the bus.

Each injector takes the time-ordered frame list of ``generate_frames`` and
returns a new list; ``wheel`` selects the ECU, ``t0``/``t1`` the interval (s,
on the frames' time base). Frames are re-encoded with cantools, so every
injected fault is still a well-formed ICD frame unless the fault is the frame
itself (wrong DLC, remote, error, FD, babbling).
"""
from __future__ import annotations

import copy

import can
import numpy as np

from ..codec import load_dbc

_DB = None


def _db():
    global _DB
    if _DB is None:
        _DB = load_dbc()
    return _DB


def _id(name: str) -> int:
    return _db().get_message_by_name(name).frame_id


def _edit(frames, name, t0, t1, fn):
    """Apply ``fn(values: dict, t) -> dict | None`` (None drops the frame) to message ``name`` in [t0, t1)."""
    m = _db().get_message_by_name(name)
    out = []
    for f in frames:
        if f.arbitration_id == m.frame_id and t0 <= f.timestamp < t1:
            v = fn(m.decode(bytes(f.data), decode_choices=False), f.timestamp)
            if v is None:
                continue
            f = copy.copy(f)
            f.data = bytearray(m.encode(v, strict=False))
        out.append(f)
    return out


def scale_sincos(frames, wheel, t0, t1, gain):
    """Amplitude changes (air gap, connector, supply): LOS for gain ~0, degradation, clipping above ~1.14."""
    def fn(v, t):
        over = False
        for k in ("Sin0", "Cos0", "Sin1", "Cos1"):
            x = v[k] * gain
            if x > 5.1175 or x < -5.12:
                over = True
            v[k] = float(np.clip(np.round(x / 0.0025) * 0.0025, -5.12, 5.1175))
        v["Status"] = int(v["Status"]) | (1 if over else 0)
        return v
    return _edit(frames, f"SINCOS_{wheel}", t0, t1, fn)


def set_status(frames, wheel, t0, t1, bits):
    return _edit(frames, f"SINCOS_{wheel}", t0, t1, lambda v, t: {**v, "Status": int(v["Status"]) | bits})


def drop(frames, name, t0, t1, every: int = 1):
    """Drop frames of message ``name`` in the interval (every n-th one with ``every`` > 1)."""
    fid = _id(name)
    out, k = [], 0
    for f in frames:
        if f.arbitration_id == fid and t0 <= f.timestamp < t1:
            k += 1
            if k % every == 0:
                continue
        out.append(f)
    return out


def encoder_jump(frames, wheel, t0, t1, edges):
    """EdgeCount jumps by ``edges`` (a glitch: far more edges than the wheel can make)."""
    return _edit(frames, f"ENC_{wheel}", t0, t1, lambda v, t: {**v, "EdgeCount": (int(v["EdgeCount"]) + edges) % 65536})


def encoder_time_backwards(frames, wheel, t0, t1, us):
    """LastEdgeTime moves back by ``us`` (ECU timer capture fault)."""
    return _edit(frames, f"ENC_{wheel}", t0, t1,
                 lambda v, t: {**v, "LastEdgeTime": (int(v["LastEdgeTime"]) - us) % (1 << 24)})


def duplicate(frames, name, t0, t1):
    fid = _id(name)
    out = []
    for f in frames:
        out.append(f)
        if f.arbitration_id == fid and t0 <= f.timestamp < t1:
            g = copy.copy(f)
            g.timestamp = f.timestamp + 1e-5
            out.append(g)
    return out


def swap_pair(frames, name, t0, t1):
    """The first two ``name`` frames in [t0, t1) arrive in each other's place (order and time stamps swapped)."""
    fid = _id(name)
    frames = list(frames)
    a, b = [i for i, f in enumerate(frames) if f.arbitration_id == fid and t0 < f.timestamp < t1][:2]
    frames[a], frames[b] = frames[b], frames[a]
    frames[a].timestamp, frames[b].timestamp = frames[b].timestamp, frames[a].timestamp
    return frames


def babble(frames, t0, t1, rate, arbitration_id=0x08F, seed=0):
    """A babbling node flooding an id inside the input range at ``rate`` frames/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(t0, t1, 1.0 / rate)
    extra = [can.Message(timestamp=float(tk), arbitration_id=arbitration_id, is_extended_id=False,
                         data=bytes(rng.integers(0, 256, 8, dtype=np.uint8))) for tk in t]
    return sorted(frames + extra, key=lambda f: f.timestamp)


def encoder_scale(frames, wheel, t0, t1, factor):
    """Edges counted ``factor`` times too fast in [t0, t1) (e.g. a wrong tone wheel or a noisy pick-up);
    the count stays consistent afterwards, so only speeds inside the window are wrong."""
    m = _db().get_message_by_name(f"ENC_{wheel}")
    out, c0, shift = [], None, 0
    for f in frames:
        if f.arbitration_id == m.frame_id:
            v = m.decode(bytes(f.data), decode_choices=False)
            c = int(v["EdgeCount"])
            if t0 <= f.timestamp < t1:
                c0 = c if c0 is None else c0
                shift = round((factor - 1.0) * ((c - c0) % 65536))
            if shift:
                f = copy.copy(f)
                f.data = bytearray(m.encode({**v, "EdgeCount": (c + shift) % 65536}))
        out.append(f)
    return out


def garbage_sincos(frames, wheel, t0, t1, seed=0):
    """Random ADC codes (a broken ADC or a wrong harness): the estimator must be caught diverging."""
    rng = np.random.default_rng(seed)
    return _edit(frames, f"SINCOS_{wheel}", t0, t1, lambda v, t: {
        **v, **{k: float(np.round(rng.uniform(-4.5, 4.5) / 0.0025) * 0.0025) for k in ("Sin0", "Cos0", "Sin1", "Cos1")}})
