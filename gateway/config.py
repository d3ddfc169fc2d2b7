"""Gateway configuration: per-wheel specs from the command line and a TOML file, validated up front.

A wheel SPEC is ``POS[:key=value,...]``, POS one of FL FR RL RR, e.g.
``FL:sensors=sincos+encoder,periods=1,ppr=48,radius=0.30,estimator=sg,output-rate=100,delay=5ms``.
The TOML file has ``[bus]`` (interface, channel, dbc) and ``[wheels.FL]`` ...
tables with the same keys; the command line overrides the file key by key.
Every error names the key, the value and what was expected.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from .estimators import DEFAULT_ENCODER, DEFAULT_SINCOS, ESTIMATORS, sensor_of
from .estimators.phase import MAX_DELAY   # the longest delay any estimator gives (phase-fit)
from .lock import LockThresholds
from .tomlfile import read_toml

WHEELS = ("FL", "FR", "RL", "RR")
SENSORS = ("sincos", "encoder", "sincos+encoder")


class ConfigError(ValueError):
    """A configuration value is wrong; the message says which, what it was and what was expected."""


@dataclass(frozen=True)
class WheelSpec:
    position: str
    sensors: str = "sincos+encoder"
    periods: int = 1              # Sin-Cos electrical periods per wheel revolution
    ppr: int = 48                 # tone-wheel pulses per revolution
    radius: float = 0.30          # m, for LinearSpeed and slip
    estimator: str = ""           # primary estimator; "" = default for the sensors fitted
    output_rate: float = 100.0    # Hz, WHEEL_SPEED and WHEEL_ACCEL
    lock_speed: float = 0.3       # m/s, see gateway.lock
    release_speed: float = 0.6
    moving_speed: float = 2.0
    stale_timeout: float = 0.02   # s without input before the output is invalid (10 Sin-Cos frames)
    delay: float | None = None        # s, the speed's delay; None: the estimator's own (5 ms for phase-fit)
    accel_delay: float | None = None  # s, the acceleration's; None: the estimator's own (15 ms for phase-fit)

    @property
    def has_sincos(self) -> bool:
        return "sincos" in self.sensors

    @property
    def has_encoder(self) -> bool:
        return "encoder" in self.sensors

    @property
    def primary(self) -> str:
        if self.estimator:
            return self.estimator
        return DEFAULT_SINCOS if self.has_sincos else DEFAULT_ENCODER

    @property
    def delay_estimator(self) -> str:
        """The estimator that ``delay`` and ``accel-delay`` set: the primary one (fused: its Sin-Cos part);
        a one-sensor primary's cross-check on the other sensor keeps its own delays."""
        return DEFAULT_SINCOS if sensor_of(self.primary) == "both" else self.primary

    def delays_for(self, name: str) -> dict:
        """``make_estimator`` keywords for the estimator ``name`` of this wheel: the chosen delays if it is
        the ``delay_estimator``, else none."""
        if name != self.delay_estimator:
            return {}
        return {k: v for k, v in (("delay", self.delay), ("accel_delay", self.accel_delay)) if v is not None}

    @property
    def lock_thresholds(self) -> LockThresholds:
        return LockThresholds(self.lock_speed, self.release_speed, self.moving_speed)


# key as written by the user -> (field name, parser, description of what is expected)
def _int_min(lo):
    def p(v):
        if isinstance(v, bool) or (isinstance(v, float) and not v.is_integer()):
            raise ValueError
        i = int(v)
        if i < lo:
            raise ValueError
        return i
    return p


def _float_range(lo, hi, lo_open=True):
    def p(v):
        if isinstance(v, bool):
            raise ValueError
        f = float(v)
        if not (lo < f <= hi if lo_open else lo <= f <= hi) or f != f:
            raise ValueError
        return f
    return p


_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


def _delay(v):
    """Seconds: a number, or a string with a unit (``5ms``, ``0.005 s``, ``5000us``), 0 to MAX_DELAY."""
    if isinstance(v, bool):
        raise ValueError
    if isinstance(v, str):
        text = v.strip().lower()
        unit = next((u for u in ("ms", "us", "s") if text.endswith(u)), None)
        v = float(text[:-len(unit)].strip()) * _TIME_UNITS[unit] if unit else float(text)
    f = float(v)
    if not 0.0 <= f <= MAX_DELAY:     # NaN fails too
        raise ValueError
    return f


def _sensors(v):
    if v not in SENSORS:
        raise ValueError
    return v


def _estimator(v):
    if v not in ESTIMATORS:
        raise ValueError
    return v


KEYS = {
    "sensors": ("sensors", _sensors, "one of " + ", ".join(SENSORS)),
    "periods": ("periods", _int_min(1), "an integer >= 1 (electrical periods per revolution)"),
    "ppr": ("ppr", _int_min(1), "an integer >= 1 (tone-wheel pulses per revolution)"),
    "radius": ("radius", _float_range(0.05, 2.0), "a wheel radius in m, 0.05 < r <= 2"),
    "estimator": ("estimator", _estimator, "an estimator name"),
    "output-rate": ("output_rate", _float_range(1.0, 500.0, lo_open=False), "a rate in Hz from 1 to 500"),
    "lock-speed": ("lock_speed", _float_range(0.0, 10.0), "a speed in m/s, 0 < v <= 10"),
    "release-speed": ("release_speed", _float_range(0.0, 20.0), "a speed in m/s, 0 < v <= 20"),
    "moving-speed": ("moving_speed", _float_range(0.5, 50.0), "a speed in m/s, 0.5 < v <= 50"),
    "stale-timeout": ("stale_timeout", _float_range(0.002, 10.0), "a time in s, 0.002 < t <= 10"),
    "delay": ("delay", _delay, "the speed's delay in s or with a unit (0.005, 5ms, 5000us), 0 to 0.5 s"),
    "accel-delay": ("accel_delay", _delay, "the acceleration's delay in s or with a unit (0.015, 15ms), 0 to 0.5 s"),
}


def _apply(spec: WheelSpec, key: str, value, where: str) -> WheelSpec:
    key_n = key.replace("_", "-")
    if key_n not in KEYS:
        raise ConfigError(f"{where}: unknown key {key!r}; expected one of {', '.join(KEYS)}")
    name, parse, expected = KEYS[key_n]
    if isinstance(value, str) and name not in ("sensors", "estimator"):
        value = value.strip()
    try:
        parsed = parse(value)
    except (ValueError, TypeError):
        extra = f" (known: {', '.join(sorted(ESTIMATORS))})" if name == "estimator" else ""
        raise ConfigError(f"{where}: {key_n} = {value!r} is not valid; expected {expected}{extra}") from None
    return replace(spec, **{name: parsed})


def _check(spec: WheelSpec, where: str) -> WheelSpec:
    if spec.estimator:
        s = sensor_of(spec.estimator)
        if s == "sincos" and not spec.has_sincos or s == "encoder" and not spec.has_encoder or \
                s == "both" and spec.sensors != "sincos+encoder":
            raise ConfigError(f"{where}: estimator = {spec.estimator!r} needs a {s} sensor but sensors = "
                              f"{spec.sensors!r}")
    if spec.delay is not None or spec.accel_delay is not None:
        # the estimator's own rules: each maps the delays onto its window or bandwidth, or says what it can give
        try:
            ESTIMATORS[spec.delay_estimator].delay_parameters(spec.delay, spec.accel_delay)   # at the ICD's 1 kHz
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    if spec.release_speed <= spec.lock_speed:
        raise ConfigError(f"{where}: release-speed = {spec.release_speed} must be above lock-speed = "
                          f"{spec.lock_speed}")
    return spec


def parse_wheel_spec(text: str, base: WheelSpec | None = None) -> WheelSpec:
    """Parse ``POS[:key=value,...]`` on top of ``base`` (or the defaults)."""
    pos, _, rest = text.strip().partition(":")
    pos = pos.strip().upper()
    if pos not in WHEELS:
        raise ConfigError(f"--wheel {text!r}: position {pos!r} is not valid; expected one of {', '.join(WHEELS)}")
    spec = base if base is not None and base.position == pos else WheelSpec(pos)
    for item in filter(None, (s.strip() for s in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"--wheel {text!r}: {item!r} is not key=value")
        spec = _apply(spec, key.strip(), value.strip(), f"--wheel {pos}")
    return _check(spec, f"--wheel {pos}")


@dataclass(frozen=True)
class BusSettings:
    interface: str = "virtual"
    channel: str = "vcan0"
    dbc: str | None = None
    bitrate: int = 1_000_000


@dataclass(frozen=True)
class GatewayConfig:
    wheels: dict[str, WheelSpec] = field(default_factory=lambda: {w: WheelSpec(w) for w in WHEELS})
    bus: BusSettings = field(default_factory=BusSettings)
    calibration: str | None = None


BUS_KEYS = {f.name for f in fields(BusSettings)}


def load_config_file(path: str | Path) -> GatewayConfig:
    data = read_toml(path, "config", ConfigError)
    return config_from_dict(data, str(Path(path)))


def config_from_dict(data: dict, where: str = "config") -> GatewayConfig:
    unknown = set(data) - {"bus", "wheels", "calibration"}
    if unknown:
        raise ConfigError(f"{where}: unknown table or key {sorted(unknown)[0]!r}; expected [bus], [wheels.<POS>] or calibration")
    bus = BusSettings()
    b = data.get("bus", {})
    if not isinstance(b, dict):
        raise ConfigError(f"{where}: [bus] must be a table")
    for k, v in b.items():
        if k not in BUS_KEYS:
            raise ConfigError(f"{where}: [bus] unknown key {k!r}; expected one of {', '.join(sorted(BUS_KEYS))}")
        if k == "bitrate":
            if not isinstance(v, int) or isinstance(v, bool) or not 10_000 <= v <= 1_000_000:
                raise ConfigError(f"{where}: [bus] bitrate = {v!r} is not valid; expected an integer bit/s from 10000 to 1000000")
        elif not isinstance(v, str) or not v:
            raise ConfigError(f"{where}: [bus] {k} = {v!r} is not valid; expected a non-empty string")
        bus = replace(bus, **{k: v})
    wheels_t = data.get("wheels")
    wheels = {w: WheelSpec(w) for w in WHEELS}
    if wheels_t is not None:
        if not isinstance(wheels_t, dict):
            raise ConfigError(f"{where}: [wheels] must contain tables [wheels.FL] ... [wheels.RR]")
        wheels = {}
        for pos, table in wheels_t.items():
            if pos not in WHEELS:
                raise ConfigError(f"{where}: [wheels.{pos}] is not a wheel position; expected one of {', '.join(WHEELS)}")
            if not isinstance(table, dict):
                raise ConfigError(f"{where}: [wheels.{pos}] must be a table")
            spec = WheelSpec(pos)
            for k, v in table.items():
                spec = _apply(spec, k, v, f"{where}: [wheels.{pos}]")
            wheels[pos] = _check(spec, f"{where}: [wheels.{pos}]")
    cal = data.get("calibration")
    if cal is not None and not isinstance(cal, str):
        raise ConfigError(f"{where}: calibration = {cal!r} is not valid; expected a file path")
    return GatewayConfig(wheels, bus, cal)


def build_config(config_file: str | None, wheel_specs: tuple[str, ...] = (), interface=None, channel=None,
                 dbc=None, calibration=None) -> GatewayConfig:
    """File, then command line on top. ``--wheel`` options given replace the file's wheel set when the file
    had none; otherwise they amend or add wheels."""
    cfg = load_config_file(config_file) if config_file else GatewayConfig()
    wheels = dict(cfg.wheels)
    if wheel_specs:
        base = wheels if config_file else {}
        wheels = dict(base)
        for text in wheel_specs:
            pos = text.partition(":")[0].strip().upper()
            spec = parse_wheel_spec(text, wheels.get(pos))
            wheels[spec.position] = spec
    bus = cfg.bus
    for k, v in (("interface", interface), ("channel", channel), ("dbc", dbc)):
        if v is not None:
            bus = replace(bus, **{k: v})
    return GatewayConfig(dict(sorted(wheels.items(), key=lambda kv: WHEELS.index(kv[0]))), bus,
                         calibration if calibration is not None else cfg.calibration)
