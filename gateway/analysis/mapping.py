"""``--map FILE``: the roles of a foreign log's signals, so the between-wheel analysis can read it.

TOML, every signal given as ``{ message = NAME, signal = NAME, unit = UNIT, scale = 1.0, offset = 0.0 }``
(``scale``/``offset`` applied after the DBC's own scaling and the unit conversion)::

    dbc = "sample_can_spec.dbc"       # relative to this file; --dbc overrides
    min_speed = 2.0                   # m/s, below it wheel speeds are not analysed

    [wheels.FL]
    speed = { message = "ID_D4", signal = "WS_FL", unit = "m/s" }     # m/s, km/h, rad/s or rpm
    radius = 0.313                    # m: converts between m/s and rad/s
    # or a pulse counter instead of a speed:
    # pulses = { message = "ABS1", signal = "PULSES_FL", wrap = 256, ppr = 48 }

    [vehicle]
    ref_speed  = { message = "ID_D1", signal = "SPEED", unit = "m/s" }
    yaw_rate   = { message = "ID_D0", signal = "GYRO_YAW", unit = "rad/s" }
    accel_long = { message = "ID_D0", signal = "ACCEL_LONG", unit = "m/s^2", scale = -1.0 }
    reverse    = { message = "ID_154", signal = "REVERSE" }   # 1 = driving backwards (speeds are magnitudes)
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from .io import decode_signal
from .vehicle import VehicleData

SPEED_UNITS = {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704}
ANGULAR_UNITS = {"rad/s": 1.0, "rpm": 2 * math.pi / 60, "deg/s": math.pi / 180}
YAW_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180}
ACCEL_UNITS = {"m/s^2": 1.0, "m/s/s": 1.0, "m/s2": 1.0, "g": 9.80665}
WHEELS = ("FL", "FR", "RL", "RR")


class MapError(ValueError):
    pass


def _sigref(d, where, units=None, extra=()):
    if not isinstance(d, dict):
        raise MapError(f"{where} must be a table {{message, signal, unit}}")
    allowed = {"message", "signal", "unit", "scale", "offset", *extra}
    bad = set(d) - allowed
    if bad:
        raise MapError(f"{where}: unknown key {sorted(bad)[0]!r}; expected {', '.join(sorted(allowed))}")
    for k in ("message", "signal"):
        if not isinstance(d.get(k), str) or not d.get(k):
            raise MapError(f"{where}.{k} is missing or not a string")
    if units is not None:
        u = d.get("unit")
        if u not in units:
            raise MapError(f"{where}.unit = {u!r} is not valid; expected one of {', '.join(units)}")
    for k in ("scale", "offset"):
        if k in d and (isinstance(d[k], bool) or not isinstance(d[k], (int, float))):
            raise MapError(f"{where}.{k} = {d[k]!r} is not a number")
    return d


def load_map(path) -> dict:
    p = Path(path)
    try:
        m = tomllib.loads(p.read_text())
    except OSError as exc:
        raise MapError(f"map {p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise MapError(f"map {p}: not valid TOML: {exc}") from None
    where = f"map {p}"
    bad = set(m) - {"dbc", "min_speed", "wheels", "vehicle", "note"}
    if bad:
        raise MapError(f"{where}: unknown key {sorted(bad)[0]!r}; expected dbc, min_speed, [wheels.<POS>], [vehicle]")
    wheels = m.get("wheels", {})
    if not wheels:
        raise MapError(f"{where}: needs [wheels.<POS>] tables with speed or pulses")
    for pos, t in wheels.items():
        w = f"{where}: [wheels.{pos}]"
        if pos not in WHEELS:
            raise MapError(f"{w} is not a wheel position; expected one of {', '.join(WHEELS)}")
        bad = set(t) - {"speed", "pulses", "radius"}
        if bad:
            raise MapError(f"{w}: unknown key {sorted(bad)[0]!r}; expected speed, pulses, radius")
        if ("speed" in t) == ("pulses" in t):
            raise MapError(f"{w}: give exactly one of speed or pulses")
        if "speed" in t:
            _sigref(t["speed"], f"{w} speed", {**SPEED_UNITS, **ANGULAR_UNITS})
        else:
            pl = _sigref(t["pulses"], f"{w} pulses", None, ("wrap", "ppr"))
            for k in ("wrap", "ppr"):
                if not isinstance(pl.get(k), int) or isinstance(pl.get(k), bool) or pl[k] < 1:
                    raise MapError(f"{w} pulses.{k} = {pl.get(k)!r} is not valid; expected an integer >= 1")
        r = t.get("radius", 0.30)
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.05 < r <= 2.0:
            raise MapError(f"{w} radius = {r!r} is not valid; expected a radius in m, 0.05 < r <= 2")
    veh = m.get("vehicle", {})
    kinds = {"ref_speed": {**SPEED_UNITS, **ANGULAR_UNITS}, "yaw_rate": YAW_UNITS, "accel_long": ACCEL_UNITS,
             "reverse": None}
    for k, v in veh.items():
        if k not in kinds:
            raise MapError(f"{where}: [vehicle] unknown key {k!r}; expected one of {', '.join(kinds)}")
        _sigref(v, f"{where}: [vehicle] {k}", kinds[k])
    ms = m.get("min_speed", 2.0)
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not 0 <= ms < 50:
        raise MapError(f"{where}: min_speed = {ms!r} is not valid; expected m/s from 0 to 50")
    if "dbc" in m:
        d = Path(m["dbc"])
        m["dbc"] = str(d if d.is_absolute() else (p.parent / d))
    return m


def _signal(db, frames, ref, where):
    try:
        msg = db.get_message_by_name(ref["message"])
    except KeyError:
        raise MapError(f"{where}: message {ref['message']!r} is not in the DBC") from None
    try:
        sig = msg.get_signal_by_name(ref["signal"])
    except KeyError:
        raise MapError(f"{where}: signal {ref['signal']!r} is not in message {ref['message']}") from None
    key = msg.frame_id + ((1 << 29) if msg.is_extended_frame else 0)
    f = frames.get(key)
    if f is None or not len(f):
        raise MapError(f"{where}: message {ref['message']} (0x{msg.frame_id:X}) does not occur in the log")
    return f.t, decode_signal(sig, f.data)


def _conv(v, ref, units):
    return v * units.get(ref.get("unit"), 1.0) * float(ref.get("scale", 1.0)) + float(ref.get("offset", 0.0))


def vehicle_from_map(frames, db, m) -> VehicleData:
    wheels = m["wheels"]
    speeds, radius, grid = {}, {}, None
    for pos in WHEELS:
        if pos not in wheels:
            continue
        t_ = wheels[pos]
        r = float(t_.get("radius", 0.30))
        radius[pos] = r
        if "speed" in t_:
            ref = t_["speed"]
            t, v = _signal(db, frames, ref, f"map [wheels.{pos}] speed")
            u = ref["unit"]
            v = v * SPEED_UNITS[u] if u in SPEED_UNITS else v * ANGULAR_UNITS[u] * r
            v = v * float(ref.get("scale", 1.0)) + float(ref.get("offset", 0.0))
        else:
            ref = t_["pulses"]
            t, raw = _signal(db, frames, ref, f"map [wheels.{pos}] pulses")
            period = float(np.median(np.diff(t))) if len(t) > 2 else 0.01
            raw = raw.astype(np.int64)
            count = raw[0] + np.concatenate(([0], np.cumsum(np.mod(np.diff(raw), ref["wrap"]))))  # counts only go up
            h = max(1, int(round(0.05 / period)))       # M method over ~0.1 s, centred
            v = np.full(len(t), np.nan)
            v[h:-h] = (count[2 * h:] - count[:-2 * h]) * 2 * np.pi / ref["ppr"] / (t[2 * h:] - t[:-2 * h]) * r
        if grid is None:
            grid = t
            speeds[pos] = v
        else:
            speeds[pos] = np.interp(grid, t, v, left=np.nan, right=np.nan)
    veh = m.get("vehicle", {})
    out = {}
    for k, units in (("ref_speed", {**SPEED_UNITS, **ANGULAR_UNITS}), ("yaw_rate", YAW_UNITS),
                     ("accel_long", ACCEL_UNITS)):
        if k in veh:
            t, v = _signal(db, frames, veh[k], f"map [vehicle] {k}")
            v = _conv(v, veh[k], units)
            out[k] = np.interp(grid, t, v, left=np.nan, right=np.nan)
    direction = np.ones(len(grid))
    if "reverse" in veh:
        # a state signal (1 = reversing): held from its last frame (zero-order hold), not interpolated
        t, v = _signal(db, frames, veh["reverse"], "map [vehicle] reverse")
        v = _conv(v, veh["reverse"], {})
        i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
        direction = np.where(v[i] > 0.5, -1.0, 1.0)
    return VehicleData(grid, speeds, radius, out.get("ref_speed"), out.get("yaw_rate"), out.get("accel_long"),
                       source="map", ref_name=veh.get("ref_speed", {}).get("signal", "mean of the wheels"),
                       min_speed=float(m.get("min_speed", 2.0)), direction=direction)
