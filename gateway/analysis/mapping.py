"""``--map FILE``: the roles of a foreign log's signals, so the between-wheel analysis can read it.

TOML, every signal given as ``{ message = NAME, signal = NAME, unit = UNIT, scale = 1.0, offset = 0.0,
bus = CHANNEL, latency = SECONDS }`` (``scale``/``offset`` applied after the DBC's own scaling and the unit
conversion; ``bus`` the log's channel the message is read from - default the top-level ``bus``, else the only
bus the id occurs on; ``latency`` how late the signal describes the vehicle, undone by moving its samples
back)::

    dbc = "sample_can_spec.dbc"       # relative to this file; --dbc overrides
    min_speed = 2.0                   # m/s, below it wheel speeds are not analysed
    bus = "can0"                      # optional: the default bus of every message

    [wheels.FL]
    speed = { message = "ID_D4", signal = "WS_FL", unit = "m/s" }     # m/s, km/h, mph, rad/s or rpm
    radius = 0.313                    # m: converts between m/s and rad/s
    # or a pulse counter instead of a speed:
    # pulses = { message = "ABS1", signal = "PULSES_FL", wrap = 256, ppr = 48 }

    [vehicle]
    ref_speed  = { message = "ID_D1", signal = "SPEED", unit = "m/s" }   # rad/s, rpm: give radius = m
    # from_wheels = true in ref_speed: a speedometer computed from the wheel speeds, not an independent
    # measurement (found from the data too): a common scale of all wheels is then the reference's
    yaw_rate   = { message = "ID_D0", signal = "GYRO_YAW", unit = "rad/s" }
    accel_long = { message = "ID_D0", signal = "ACCEL_LONG", unit = "m/s^2", scale = -1.0 }
    accel_lat  = { message = "ID_D0", signal = "ACCEL_LAT", unit = "m/s^2" }     # positive to the left
    steer_angle = { message = "ID_D0", signal = "STEER_ANGLE", unit = "deg" }    # positive to the left
    reverse    = { message = "ID_154", signal = "REVERSE" }   # 1 = driving backwards (speeds are magnitudes)
    # or from an enumerated gear:  reverse = { message = "GEARBOX", signal = "GEAR", equals = "R" }
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .io import decode_signal
from .vehicle import VehicleData
from ..tomlfile import read_toml

SPEED_UNITS = {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704}
ANGULAR_UNITS = {"rad/s": 1.0, "rpm": 2 * math.pi / 60, "deg/s": math.pi / 180}
YAW_UNITS = {"rad/s": 1.0, "deg/s": math.pi / 180}
ACCEL_UNITS = {"m/s^2": 1.0, "m/s/s": 1.0, "m/s2": 1.0, "g": 9.80665}
STEER_UNITS = {"rad": 1.0, "deg": math.pi / 180}
WHEELS = ("FL", "FR", "RL", "RR")
COMMON_KEYS = ("bus", "latency")
MAX_LATENCY = 2.0           # s: a mapped signal's declared latency beyond this is a typo (ms for s)


class MapError(ValueError):
    pass


def _sigref(d, where, units=None, extra=()):
    if not isinstance(d, dict):
        raise MapError(f"{where} must be a table {{message, signal, unit}}")
    allowed = {"message", "signal", "unit", "scale", "offset", *COMMON_KEYS, *extra}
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
    if "bus" in d and (not isinstance(d["bus"], str) or not d["bus"]):
        raise MapError(f"{where}.bus = {d['bus']!r} is not valid; expected the log's channel name, e.g. \"can1\"")
    if "latency" in d:
        lat = d["latency"]
        if isinstance(lat, bool) or not isinstance(lat, (int, float)) or not 0 <= lat <= MAX_LATENCY:
            raise MapError(f"{where}.latency = {lat!r} is not valid; expected seconds from 0 to {MAX_LATENCY:g}")
    return d


def _radius(r, where):
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not 0.05 < r <= 2.0:
        raise MapError(f"{where} radius = {r!r} is not valid; expected a radius in m, 0.05 < r <= 2")
    return float(r)


VEHICLE_ROLES = {"ref_speed": ({**SPEED_UNITS, **ANGULAR_UNITS}, ("radius", "from_wheels")),
                 "yaw_rate": (YAW_UNITS, ()), "accel_long": (ACCEL_UNITS, ()), "accel_lat": (ACCEL_UNITS, ()),
                 "steer_angle": (STEER_UNITS, ()), "reverse": (None, ("equals",))}


def load_map(path) -> dict:
    p = Path(path)
    m = read_toml(p, "map", MapError)
    where = f"map {p}"
    bad = set(m) - {"dbc", "min_speed", "wheels", "vehicle", "note", "bus"}
    if bad:
        raise MapError(f"{where}: unknown key {sorted(bad)[0]!r}; expected dbc, min_speed, bus, [wheels.<POS>], "
                       "[vehicle]")
    if "bus" in m and (not isinstance(m["bus"], str) or not m["bus"]):
        raise MapError(f"{where}: bus = {m['bus']!r} is not valid; expected the log's channel name, e.g. \"can0\"")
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
        _radius(t.get("radius", 0.30), w)
    veh = m.get("vehicle", {})
    for k, v in veh.items():
        if k not in VEHICLE_ROLES:
            raise MapError(f"{where}: [vehicle] unknown key {k!r}; expected one of {', '.join(VEHICLE_ROLES)}")
        units, extra = VEHICLE_ROLES[k]
        _sigref(v, f"{where}: [vehicle] {k}", units, extra)
    ref = veh.get("ref_speed")
    if ref is not None:
        if "radius" in ref:
            _radius(ref["radius"], f"{where}: [vehicle] ref_speed")
        if "from_wheels" in ref and not isinstance(ref["from_wheels"], bool):
            raise MapError(f"{where}: [vehicle] ref_speed.from_wheels = {ref['from_wheels']!r} is not valid; "
                           "expected true or false")
    rev = veh.get("reverse")
    if rev is not None and "equals" in rev:
        eq = rev["equals"]
        vals = eq if isinstance(eq, list) else [eq]
        if not vals or any(isinstance(x, bool) or not isinstance(x, (str, int, float)) for x in vals):
            raise MapError(f"{where}: [vehicle] reverse.equals = {eq!r} is not valid; expected a value name of "
                           "the signal (e.g. \"R\"), a number, or a list of them")
    ms = m.get("min_speed", 2.0)
    if isinstance(ms, bool) or not isinstance(ms, (int, float)) or not 0 <= ms < 50:
        raise MapError(f"{where}: min_speed = {ms!r} is not valid; expected m/s from 0 to 50")
    if "dbc" in m:
        d = Path(m["dbc"])
        m["dbc"] = str(d if d.is_absolute() else (p.parent / d))
    return m


def mapped_signals(m) -> set[tuple[str, str]]:
    """(message, signal) of every role of a loaded map: what the analysis needs from the DBC."""
    refs = [t.get("speed") or t.get("pulses") for t in m.get("wheels", {}).values()]
    refs += list(m.get("vehicle", {}).values())
    return {(r["message"], r["signal"]) for r in refs if r}


# ---------------------------------------------------------------- the maker's DBC as it is
_DROPPABLE = ("VAL_", "BA_", "BA_DEF_", "BA_DEF_DEF_", "BA_DEF_SGTYPE_", "BA_SGTYPE_", "BA_REL_", "BA_DEF_REL_",
              "BA_DEF_DEF_REL_", "CM_", "SIG_VALTYPE_", "VAL_TABLE_", "BO_TX_BU_", "SG_MUL_VAL_", "SIG_GROUP_",
              "EV_", "ENVVAR_DATA_", "SGTYPE_", "SIG_TYPE_REF_", "CAT_", "CAT_DEF_", "FILTER")


def _statement_lines(lines, i):
    """Lines i.. of the DBC statement starting at line i (a CM_ string may span lines; ';' ends it)."""
    j = i
    in_str = False
    while j < len(lines):
        for ch in lines[j]:
            if ch == '"':
                in_str = not in_str
            elif ch == ";" and not in_str:
                return list(range(i, j + 1))
        j += 1
    return [i]


def load_foreign_dbc(path, needed: set[tuple[str, str]] = frozenset(), max_drops: int = 200):
    """A vehicle maker's DBC as it is -> (cantools database, warnings).

    Loaded with ``strict=False`` (overlapping or out-of-range signals are the maker's business). What cantools
    refuses even then but no mapped signal needs - an unused ``VAL_``/``SIG_VALTYPE_`` entry, an attribute
    without its definition, an unparsable comment or attribute line, a broken signal line of a message the map
    does not use - is dropped, each with a warning naming the line; what still cannot be read is a
    ``MapError`` naming the file, the line and the cause."""
    import re

    import cantools
    p = Path(path)
    try:
        text = p.read_text(encoding="cp1252", errors="replace")
    except OSError as exc:
        raise MapError(f"DBC {p}: cannot read: {exc.strerror}") from None
    lines = text.split("\n")
    dropped: set[int] = set()
    warnings: list[str] = []
    needed_msgs = {msg for msg, _ in needed}

    def drop(idx, why):
        for i in idx:
            dropped.add(i)
        warnings.append(f"DBC {p.name} line {idx[0] + 1}: dropped `{lines[idx[0]].strip()[:80]}` ({why})")

    def owner_message(i):
        for j in range(i, -1, -1):
            mo = re.match(r"\s*BO_\s+\d+\s+(\w+)\s*:", lines[j])
            if mo:
                return mo.group(1)
        return None

    for _ in range(max_drops):
        src = "\n".join("" if i in dropped else ln for i, ln in enumerate(lines))
        try:
            return cantools.database.load_string(src, "dbc", strict=False), warnings
        except Exception as exc:     # noqa: BLE001 - cantools raises many kinds; each is judged below
            cause = exc.__cause__ or exc
            msg = str(cause).strip().strip('"')
            unused = re.match(r"unused (\w+) entries in DBC:\s*(.*)", msg, re.S)
            line = getattr(cause, "line", None)
            if unused:                     # e.g. "VAL_ 295 GEAR": a value table of a signal that is not there
                kw = unused.group(1)
                progress = False
                for entry in unused.group(2).split("\n"):
                    parts = entry.split()
                    if len(parts) < 3:
                        continue
                    pat = re.compile(rf"\s*{re.escape(kw)}\s+{re.escape(parts[1])}\s+{re.escape(parts[2])}\b")
                    for i, ln in enumerate(lines):
                        if i not in dropped and pat.match(ln):
                            drop(_statement_lines(lines, i), f"cantools: unused {kw} entry, its signal "
                                 f"{parts[2]} of message id {parts[1]} is not in the DBC")
                            progress = True
                if progress:
                    continue
            elif isinstance(cause, KeyError):     # an attribute used without its BA_DEF_ definition
                name = str(cause.args[0]) if cause.args else ""
                pat = re.compile(rf'\s*BA_(?:DEF_DEF_|DEF_DEF_REL_|REL_)?\s+"{re.escape(name)}"')
                hits = [i for i, ln in enumerate(lines) if i not in dropped and pat.match(ln)]
                for i in hits:
                    drop(_statement_lines(lines, i), f"attribute {name!r} has no BA_DEF_ definition")
                if hits:
                    continue
            elif line is not None and 1 <= line <= len(lines):
                i = line - 1
                head = lines[i].split()[0] if lines[i].split() else ""
                if head in _DROPPABLE:
                    drop(_statement_lines(lines, i), f"cantools cannot parse it: {msg.splitlines()[0]}")
                    continue
                if head == "SG_":
                    owner = owner_message(i)
                    if owner is not None and owner not in needed_msgs:
                        drop([i], f"cannot be parsed, and its message {owner} is not mapped")
                        continue
            where = f"DBC {p}" + (f" line {line}" if line else "")
            first = msg.splitlines()[0] if msg else type(cause).__name__
            raise MapError(f"{where}: {first}") from None
    raise MapError(f"DBC {p}: more than {max_drops} lines cantools refuses")


def _message(db, ref, where):
    try:
        msg = db.get_message_by_name(ref["message"])
    except KeyError:
        raise MapError(f"{where}: message {ref['message']!r} is not in the DBC") from None
    try:
        sig = msg.get_signal_by_name(ref["signal"])
    except KeyError:
        raise MapError(f"{where}: signal {ref['signal']!r} is not in message {ref['message']}") from None
    return msg, sig


class BusUsage:
    """Which bus each mapped message was read from, for the report (used and ignored per bus)."""

    def __init__(self, frames):
        self.frames = frames
        self.used: dict[str, dict[str, set]] = {}     # bus -> message label -> signals
        self.keys: dict[str, set] = {}                # bus -> frame keys read
        self.notes: list[str] = []

    def summary(self) -> dict:
        per_bus: dict[str, dict] = {}
        for key, f in self.frames.items():
            if f.channel is None:
                continue
            for bus in f.buses():
                d = per_bus.setdefault(bus, {"frames": 0, "ids": set()})
                d["frames"] += int(np.sum(f.channel == bus))
                d["ids"].add(key)
        out = {}
        for bus, d in sorted(per_bus.items()):
            used = self.used.get(bus, {})
            out[bus or "(no channel)"] = {
                "frames": d["frames"],
                "used": {lbl: sorted(sig) for lbl, sig in sorted(used.items())},
                "ignored": [_id_text(k) for k in sorted(d["ids"] - self.keys.get(bus, set()))]}
        return out


def _id_text(key):
    return f"0x{key - (1 << 29):08X}" if key >> 29 else f"0x{key:03X}"


def _frames_of(msg, frames, ref, where, default_bus, usage: BusUsage | None):
    key = msg.frame_id + ((1 << 29) if msg.is_extended_frame else 0)
    f = frames.get(key)
    label = f"{msg.name} (0x{msg.frame_id:X})"
    if f is None or not len(f):
        raise MapError(f"{where}: message {label} does not occur in the log")
    buses = f.buses()
    bus = ref.get("bus", default_bus)
    if bus is not None:
        if f.channel is None or bus not in buses:
            raise MapError(f"{where}: message {label} does not occur on bus {bus!r}; it occurs on "
                           f"{', '.join(repr(b) for b in buses) or 'a log without channels'}")
        f = f.on_bus(bus)
    elif len(buses) > 1:
        lens = "; ".join(f"{b}: {sorted(set(f.on_bus(b).dlc.tolist()))} bytes" for b in buses)
        raise MapError(f"{where}: id 0x{msg.frame_id:X} of {msg.name} occurs on several buses ({lens}): the same "
                       f"id on two buses is two messages - say which with bus = \"{buses[0]}\" (or a top-level bus)")
    else:
        bus = buses[0] if buses else ""
    # frames shorter than the DBC's message cannot carry its signals (another message with this id)
    ok = f.dlc >= msg.length
    if not ok.any():
        raise MapError(f"{where}: message {label} is {msg.length} bytes in the DBC but {sorted(set(f.dlc.tolist()))} "
                       f"bytes on bus {bus!r}: not the same message")
    if not ok.all() and usage is not None:
        usage.notes.append(f"{label} on {bus!r}: {int((~ok).sum())} of {len(ok)} frames shorter than the DBC's "
                           f"{msg.length} bytes were ignored")
    if usage is not None:
        usage.used.setdefault(bus, {}).setdefault(label, set()).add(ref["signal"])
        usage.keys.setdefault(bus, set()).add(key)
    return f.t[ok], f.data[ok]


def _signal(db, frames, ref, where, default_bus=None, usage=None):
    msg, sig = _message(db, ref, where)
    t, data = _frames_of(msg, frames, ref, where, default_bus, usage)
    # the value describes the vehicle latency seconds before it was sent
    return t - float(ref.get("latency", 0.0)), decode_signal(sig, data)


def _conv(v, ref, units):
    return v * units.get(ref.get("unit"), 1.0) * float(ref.get("scale", 1.0)) + float(ref.get("offset", 0.0))


def _reverse_values(db, ref, where):
    """The raw values of the reverse signal that mean 'driving backwards' (from ``equals``)."""
    msg, sig = _message(db, ref, where)
    eq = ref["equals"]
    vals = eq if isinstance(eq, list) else [eq]
    out = []
    choices = {str(v): k for k, v in (sig.choices or {}).items()}
    for v in vals:
        if isinstance(v, str):
            if v not in choices:
                raise MapError(f"{where}.equals = {v!r}: signal {sig.name} has no such value"
                               + (f"; its values are {', '.join(sorted(choices))}" if choices else
                                  " (no VAL_ table in the DBC: give the number)"))
            out.append(float(choices[v]))
        else:
            out.append((float(v) - float(sig.offset)) / float(sig.scale))
    return np.array(out)


def vehicle_from_map(frames, db, m, notes=None) -> VehicleData:
    wheels = m["wheels"]
    default_bus = m.get("bus")
    usage = BusUsage(frames)
    speeds, radius, grid = {}, {}, None
    for pos in WHEELS:
        if pos not in wheels:
            continue
        t_ = wheels[pos]
        r = float(t_.get("radius", 0.30))
        radius[pos] = r
        if "speed" in t_:
            ref = t_["speed"]
            t, v = _signal(db, frames, ref, f"map [wheels.{pos}] speed", default_bus, usage)
            u = ref["unit"]
            v = v * SPEED_UNITS[u] if u in SPEED_UNITS else v * ANGULAR_UNITS[u] * r
            v = v * float(ref.get("scale", 1.0)) + float(ref.get("offset", 0.0))
        else:
            ref = t_["pulses"]
            t, raw = _signal(db, frames, ref, f"map [wheels.{pos}] pulses", default_bus, usage)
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
    for k in ("ref_speed", "yaw_rate", "accel_long", "accel_lat", "steer_angle"):
        if k in veh:
            units = VEHICLE_ROLES[k][0]
            t, v = _signal(db, frames, veh[k], f"map [vehicle] {k}", default_bus, usage)
            u = veh[k].get("unit")
            if k == "ref_speed" and u in ANGULAR_UNITS:
                # an angular reference (a wheel or shaft speed) is a speed only through its radius
                r_ref = float(veh[k].get("radius", np.mean(list(radius.values()))))
                v = v * ANGULAR_UNITS[u] * r_ref * float(veh[k].get("scale", 1.0)) + float(veh[k].get("offset", 0.0))
                usage.notes.append(f"ref_speed in {u}: converted to m/s with radius {r_ref:.4g} m"
                                   + ("" if "radius" in veh[k] else " (the wheels' mean radius; set ref_speed.radius)"))
            else:
                v = _conv(v, veh[k], units)
            out[k] = np.interp(grid, t, v, left=np.nan, right=np.nan)
    direction = np.ones(len(grid))
    if "reverse" in veh:
        # a state signal: held from its last frame (zero-order hold), not interpolated
        where = "map [vehicle] reverse"
        t, v = _signal(db, frames, veh["reverse"], where, default_bus, usage)
        i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, len(t) - 1)
        if "equals" in veh["reverse"]:
            msg, sig = _message(db, veh["reverse"], where)
            raw = (v - float(sig.offset)) / float(sig.scale)
            back = np.isin(np.round(raw), np.round(_reverse_values(db, veh["reverse"], where)))
        else:
            back = _conv(v, veh["reverse"], {}) > 0.5      # 1 = reversing
        direction = np.where(back[i], -1.0, 1.0)
    ref = veh.get("ref_speed", {})
    vd = VehicleData(grid, speeds, radius, out.get("ref_speed"), out.get("yaw_rate"), out.get("accel_long"),
                     source="map", ref_name=ref.get("signal", "mean of the wheels"),
                     min_speed=float(m.get("min_speed", 2.0)), direction=direction,
                     accel_lat=out.get("accel_lat"), steer=out.get("steer_angle"),
                     ref_from_wheels=ref.get("from_wheels"))
    vd.inputs = {k: f"{v['message']}.{v['signal']}" for k, v in veh.items()}
    vd.buses = usage.summary()
    vd.notes = usage.notes + list(notes or [])
    return vd
