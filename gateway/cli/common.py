"""Options and helpers shared by the subcommands.

User errors (a bad file, key or value) end the command with one line ``Error: ...`` naming the file, the line
or key and what was expected, and exit code 2 (``UserError``); option syntax errors are click's own (also 2).
Only click is imported up front: ``--help`` and a mistyped option answer at once, without loading python-can,
cantools or the estimators.
"""
from __future__ import annotations

import math

import click

wheel_option = click.option(
    "--wheel", "wheels", multiple=True, metavar="SPEC",
    help="Per-wheel settings POS[:key=value,...], POS in FL FR RL RR; keys sensors (sincos, encoder, "
         "sincos+encoder), periods, ppr, radius, estimator, output-rate, lock-speed, release-speed, "
         "moving-speed, stale-timeout, delay and accel-delay (the speed's and the acceleration's delay, "
         "e.g. FL:delay=10ms,accel-delay=20ms). Repeat per wheel: only the wheels given run (each --wheel "
         "adds one). Default: all four wheels, both sensors.")
config_option = click.option("--config", "config_file", type=click.Path(dir_okay=False),
                             help="TOML file with [bus] and [wheels.<POS>] tables; the command line overrides it.")
dbc_option = click.option("--dbc", type=click.Path(dir_okay=False), help="DBC file (default: the gateway's own).")


class UserError(click.ClickException):
    """A bad file, key or value the user gave: one line, exit code 2 (as click's own usage errors)."""

    exit_code = 2


def need(extra: str, command: str, alternative: str = "") -> None:
    """A ``UserError`` naming the extra when ``command`` needs what this install lacks (``gateway.extras``)."""
    from ..extras import MissingExtra, require
    try:
        require(extra, command, alternative)
    except MissingExtra as exc:
        raise UserError(str(exc)) from None


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange, which lets nan (and inf without bounds) through: a number here must be finite."""

    name = "finite float range"

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not math.isfinite(rv):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return rv


class OutputFile(click.Path):
    """A file the command will write: its directory must exist; ``log=True``: a suffix python-can writes."""

    def __init__(self, log: bool = False):
        super().__init__(dir_okay=False)
        self.log = log

    def convert(self, value, param, ctx):
        from pathlib import Path
        rv = super().convert(value, param, ctx)
        p = Path(rv)
        if not p.parent.is_dir():
            self.fail(f"{str(p)!r}: directory {str(p.parent)!r} does not exist", param, ctx)
        if self.log:
            sfx = [x.lower() for x in p.suffixes]
            fmt = sfx[-2] if len(sfx) >= 2 and sfx[-1] == ".gz" else (sfx[-1] if sfx else "")
            if fmt not in LOG_WRITERS:
                from can.io.logger import MESSAGE_WRITERS    # a writer plugin may add one
                if fmt not in MESSAGE_WRITERS:
                    self.fail(f"{str(p)!r}: unknown log format {fmt or '(no suffix)'!r}; expected a suffix "
                              f"{', '.join(sorted(MESSAGE_WRITERS))} (optionally .gz)", param, ctx)
        return rv


#: python-can's own writers by suffix (``can.io.logger.MESSAGE_WRITERS``, checked by a test), known here so
#: that checking ``--out`` does not import python-can
LOG_WRITERS = (".asc", ".blf", ".csv", ".db", ".log", ".mf4", ".trc", ".txt")


def duration_option(help_text: str, maximum: float | None = None):
    """``--duration`` in seconds, > 0 (and at most ``maximum``)."""
    return click.option("--duration", type=FiniteFloatRange(0.0, maximum, min_open=True), help=help_text)


class LazyChoice(click.Choice):
    """click's Choice whose choices are loaded when first needed (the scenarios live beside python-can)."""

    def __init__(self, load):
        self._load, self._choices = load, None
        super().__init__(())

    @property
    def choices(self):
        if self._choices is None:
            self._choices = tuple(self._load())
        return self._choices

    @choices.setter
    def choices(self, value):     # click's __init__ sets it: the loader decides
        pass


def _scenario_names():
    from ..sim import SCENARIOS
    return list(SCENARIOS)


def scenario_type():
    return LazyChoice(_scenario_names)


def make_config(config_file=None, wheels=(), **bus):
    from ..config import ConfigError, build_config
    try:
        cfg = build_config(config_file, tuple(wheels), **bus)
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    if cfg.bus.dbc:
        check_dbc(cfg.bus.dbc, gateway=True)
    return cfg


def check_interface(name: str, where: str = "--interface") -> None:
    """A python-can interface name (python-can itself would only say so when the bus is opened)."""
    from can.interfaces import VALID_INTERFACES
    if name not in VALID_INTERFACES:
        raise UserError(f"{where} {name!r} is not a python-can interface; expected one of "
                        f"{', '.join(sorted(VALID_INTERFACES))}")


def check_dbc(path, gateway: bool):
    """Load a ``--dbc`` (or ``[bus] dbc``) file; ``gateway``: it must hold every message of the gateway's DBC."""
    import cantools

    from ..codec import load_dbc
    try:
        db = cantools.database.load_file(str(path), strict=gateway)
    except Exception as exc:   # cantools raises OSError, ParseError, ValueError ... by format; all mean unreadable
        text = str(exc).strip().splitlines()
        raise UserError(f"DBC {path}: not readable ({text[0] if text else type(exc).__name__}); expected a "
                        "DBC file") from None
    if gateway:
        have = {m.name for m in db.messages}
        missing = [m.name for m in load_dbc().messages if m.name not in have]
        if missing:
            raise UserError(f"DBC {path}: lacks the gateway's messages {', '.join(missing[:4])}"
                            f"{' ...' if len(missing) > 4 else ''}; expected every message of the ICD "
                            "(dbc/wheel_gateway.dbc)")
    return db


def load_calibration_file(path):
    """The calibration a ``--calibration`` option (or the config's ``calibration``) names; errors name the key."""
    from ..calibration import load_calibration
    try:
        return load_calibration(path)
    except ValueError as exc:
        raise UserError(str(exc)) from None


def delay_estimator_of(spec):
    """The estimator instance a wheel's ``delay``/``accel-delay`` set, built as the engine builds it."""
    from ..estimators import make_estimator
    return make_estimator(spec.delay_estimator, sample_rate=1000.0, periods=spec.periods, ppr=spec.ppr,
                          **spec.delays_for(spec.delay_estimator))


def wheel_delays(spec) -> tuple[float, float]:
    """(speed delay, acceleration delay) in s of a wheel's outputs: what its delay estimator declares."""
    from ..estimators import declared_delays
    return declared_delays(delay_estimator_of(spec))


def wheels_summary(cfg) -> str:
    """Which wheels run, with sensors, estimator and the delays of speed and acceleration, e.g.
    ``FL, FR (sincos+encoder, phase-fit: speed 5 ms, accel 15 ms); not run: RL, RR (...)``."""
    from ..config import WHEELS
    from ..estimators.base import ms
    groups: dict[tuple, list] = {}
    for w, s in cfg.wheels.items():
        d, da = wheel_delays(s)
        groups.setdefault((s.sensors, s.primary, d, da), []).append(w)
    runs = "; ".join(f"{', '.join(ws)} ({sensors}, {primary}: speed {ms(d, 3)}, accel {ms(da, 3)})"
                     for (sensors, primary, d, da), ws in groups.items())
    rest = [w for w in WHEELS if w not in cfg.wheels]
    return f"{runs or 'none'}" + (f"; not run: {', '.join(rest)} (each needs its own --wheel)" if rest else "")


def announce_wheels(cfg) -> None:
    """One line on stderr: which wheels this command runs (given --wheel options replace the default four),
    each with its estimator and the delays of its speed and acceleration."""
    click.echo(f"wheels: {wheels_summary(cfg)}", err=True)
