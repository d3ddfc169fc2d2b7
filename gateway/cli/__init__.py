"""``can-gateway`` command line: one module per subcommand (cantools' ``subparsers`` layout)."""
from __future__ import annotations

import logging

import click

from . import analyze, check_config, compile, demo, fleet, replay, run, simulate


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
def main(verbose: int) -> None:
    """Wheel-speed gateway: Sin-Cos and tone-wheel encoder frames in, wheel speed, acceleration and lock out."""
    level = logging.WARNING - 10 * min(verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


for module in (run, simulate, replay, demo, check_config, compile, analyze, fleet):
    main.add_command(module.command)
