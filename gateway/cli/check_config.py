"""``can-gateway check-config``: validate a configuration file and nothing else, every error in one run."""
from __future__ import annotations

from pathlib import Path

import click

from .common import UserError, check_dbc, check_interface
from ..tomlfile import read_toml


@click.command("check-config")
@click.argument("config_file", type=click.Path(dir_okay=False))
def command(config_file):
    """Validate CONFIG_FILE; exit 0 and print the wheels if it is good, else one line per error and exit 2."""
    from ..config import ConfigError, load_config_file
    errors = config_errors(config_file)
    if errors:
        for e in errors:
            click.echo(f"Error: {e}", err=True)
        click.get_current_context().exit(2)
    try:
        cfg = load_config_file(config_file)
    except ConfigError as exc:       # a rule config_errors did not reach by fragments: the loader's own word
        raise UserError(str(exc)) from None
    click.echo(f"{config_file}: ok; bus {cfg.bus.interface}/{cfg.bus.channel}")
    from ..estimators.base import ms
    from .common import wheel_delays
    for pos, s in cfg.wheels.items():
        d, da = wheel_delays(s)
        click.echo(f"  {pos}: sensors={s.sensors} estimator={s.primary} periods={s.periods} ppr={s.ppr} "
                   f"radius={s.radius} output-rate={s.output_rate:g} delay={ms(d, 3)} accel-delay={ms(da, 3)}")


def config_errors(path) -> list[str]:
    """Every error of the config file, each naming the key, the value and what was expected.

    The file's parts are validated one by one with the rules ``load_config_file`` applies (which stops at the
    first): each top-level key, each [bus] key, each wheel key, then each wheel's keys together."""
    from ..config import WHEELS, ConfigError, WheelSpec, _apply, _check, config_from_dict
    p = Path(path)
    try:
        data = read_toml(p, "config", ConfigError)
    except ConfigError as exc:
        return [str(exc)]
    where = f"config {p}"
    errors: list[str] = []

    def check(fragment: dict) -> bool:
        try:
            config_from_dict(fragment, where)
        except ConfigError as exc:
            errors.append(str(exc))
            return False
        return True

    for key, value in data.items():
        if key == "bus" and isinstance(value, dict):
            for k, v in value.items():
                if check({"bus": {k: v}}) and k in ("dbc", "interface"):
                    try:
                        check_dbc(v, gateway=True) if k == "dbc" else check_interface(v, "[bus] interface")
                    except UserError as exc:
                        errors.append(f"{where}: {exc.message}")
        elif key == "wheels" and isinstance(value, dict):
            for pos, table in value.items():
                if pos not in WHEELS or not isinstance(table, dict):
                    check({"wheels": {pos: table}})
                    continue
                spec, ok = WheelSpec(pos), True
                for k, v in table.items():
                    try:
                        spec = _apply(spec, k, v, f"{where}: [wheels.{pos}]")
                    except ConfigError as exc:
                        errors.append(str(exc))
                        ok = False
                if ok:       # the rules between keys (estimator vs sensors and delays, release above lock speed)
                    try:
                        _check(spec, f"{where}: [wheels.{pos}]")
                    except ConfigError as exc:
                        errors.append(str(exc))
        elif check({key: value}) and key == "calibration":
            from ..calibration import load_calibration
            try:
                load_calibration(value)
            except ValueError as exc:
                errors.append(f"{where}: {exc}")
    return errors
