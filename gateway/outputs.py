"""Reading the gateway's own output frames back (for tests, benchmarks, analysis and the demo).

Decoded with cantools by the ICD's message and signal names, exactly as a
consumer would; "NotAvailable" patterns become NaN.
"""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from .codec import WHEELS, load_dbc


def decode_outputs(frames, db=None) -> dict[str, dict[str, np.ndarray]]:
    """Per wheel: arrays ``t``, ``speed``, ``linear``, ``quality``, ``accel``, ``accel_quality``;
    ``lock_t``, ``locked``, ``slip``, ``locked_time``; ``diag_t``, ``fault``. Frames of other nodes are skipped."""
    db = db or load_dbc()
    by_id = {}
    for w in WHEELS:
        for kind in ("SPEED", "ACCEL", "LOCK", "DIAG"):
            m = db.get_message_by_name(f"WHEEL_{kind}_{w}")
            by_id[m.frame_id] = (kind, w, m)
    cols = {w: defaultdict(list) for w in WHEELS}
    for msg in frames:
        entry = by_id.get(msg.arbitration_id)
        if entry is None or msg.is_error_frame or msg.is_remote_frame:
            continue
        kind, w, m = entry
        d = m.decode(bytes(msg.data), decode_choices=True)
        c = cols[w]
        if kind == "SPEED":
            c["t"].append(msg.timestamp)
            c["speed"].append(_num(d["Speed"]))
            c["linear"].append(_num(d["LinearSpeed"]))
            c["quality"].append(_num(d["Quality"]))
        elif kind == "ACCEL":
            c["accel_t"].append(msg.timestamp)
            c["accel"].append(_num(d["Accel"]))
            c["accel_quality"].append(_num(d["Quality"]))
        elif kind == "LOCK":
            c["lock_t"].append(msg.timestamp)
            c["locked"].append(_num(d["Locked"]))
            c["slip"].append(_num(d["Slip"]))
            c["locked_time"].append(_num(d["LockedTime"]))
        else:
            c["diag_t"].append(msg.timestamp)
            c["fault"].append(_num(d["FaultCode"]))
            c["amplitude"].append(_num(d["Amplitude"]))
    return {w: {k: np.asarray(v, float) for k, v in c.items()} for w, c in cols.items() if c}


def _num(v) -> float:
    """cantools value -> float; a named 'NotAvailable' choice -> NaN, other named choices -> their raw value."""
    if isinstance(v, (int, float)):
        return float(v)
    if str(v) == "NotAvailable":
        return math.nan
    return float(v.value)


def rmse_against_truth(t, value, truth_fn, delay: float, mask=None) -> float:
    """RMSE of ``value`` against ``truth_fn(t - delay)`` over finite samples (and ``mask``)."""
    t, value = np.asarray(t), np.asarray(value)
    ok = np.isfinite(value)
    if mask is not None:
        ok &= mask
    if not ok.any():
        return math.nan
    err = value[ok] - truth_fn(t[ok] - delay)
    return float(np.sqrt(np.mean(err * err)))


def after_input_silence(t_out, streams, silence: float = 0.02, hold: float = 0.12) -> np.ndarray:
    """Mask of outputs (times ``t_out``) that fall in a silence of any one input stream longer than
    ``silence`` (or before its first frame, or after its last), or within ``hold`` after it: where the gateway must say STALE_INPUT (default: the 20 ms
    stale timeout, judged per sensor) and keeps the fault for its 100 ms hold. Outputs there are rightly
    not valid. ``streams``: the arrival times of each sensor's frames (one array per sensor)."""
    t_out = np.asarray(t_out, float)
    mask = np.zeros(len(t_out), bool)
    for t_in in streams:
        t_in = np.sort(np.asarray(t_in, float))
        if not len(t_in):
            continue
        mask |= t_out <= t_in[0] + hold          # before its first frame a stream is silent too
        mask |= t_out > t_in[-1] + silence       # and after its last (the sensors stopped, the gateway ticks on)
        for g in np.flatnonzero(np.diff(t_in) > silence):
            mask |= (t_out > t_in[g] + silence) & (t_out <= t_in[g + 1] + hold)
    return mask


def sensor_streams(frames, wheel: str, db=None) -> list[np.ndarray]:
    """Arrival times of the wheel's SINCOS and ENC frames (the two streams its stale rule watches)."""
    db = db or load_dbc()
    ids = [db.get_message_by_name(f"{kind}_{wheel}").frame_id for kind in ("SINCOS", "ENC")]
    return [np.array([m.timestamp for m in frames if m.arbitration_id == i and not m.is_error_frame])
            for i in ids]


def tick_instants(times, period: float) -> np.ndarray:
    """Tick instants of a gap-free sequence of periodic outputs (the gateway never omits one), from their
    send times alone: the k-th frame belongs to tick T0 + k period, T0 the latest grid point not after any
    frame's send time. For judging a value at the instant it describes, however late a loaded machine sent it."""
    times = np.asarray(times, float)
    k = np.arange(len(times))
    if not len(times):
        return times
    t0 = np.min(times - k * period)
    return np.floor(t0 / period + 1e-6) * period + k * period
