"""Options and helpers shared by the subcommands."""
from __future__ import annotations

import click

from ..config import ConfigError, build_config

wheel_option = click.option(
    "--wheel", "wheels", multiple=True, metavar="SPEC",
    help="Per-wheel settings POS[:key=value,...], POS in FL FR RL RR; keys sensors (sincos, encoder, "
         "sincos+encoder), periods, ppr, radius, estimator, output-rate, lock-speed, release-speed, "
         "moving-speed, stale-timeout. Repeat per wheel. Default: all four wheels, both sensors.")
config_option = click.option("--config", "config_file", type=click.Path(dir_okay=False),
                             help="TOML file with [bus] and [wheels.<POS>] tables; the command line overrides it.")
dbc_option = click.option("--dbc", type=click.Path(dir_okay=False), help="DBC file (default: the gateway's own).")


def make_config(config_file=None, wheels=(), **bus):
    try:
        return build_config(config_file, tuple(wheels), **bus)
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
