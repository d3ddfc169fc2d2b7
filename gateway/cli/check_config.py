"""``can-gateway check-config``: validate a configuration file and nothing else."""
from __future__ import annotations

import click

from ..config import ConfigError, load_config_file


@click.command("check-config")
@click.argument("config_file", type=click.Path(dir_okay=False))
def command(config_file):
    """Validate CONFIG_FILE; exit 0 and print the wheels if it is good, exit 2 naming the error if not."""
    try:
        cfg = load_config_file(config_file)
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    click.echo(f"{config_file}: ok; bus {cfg.bus.interface}/{cfg.bus.channel}")
    for pos, s in cfg.wheels.items():
        click.echo(f"  {pos}: sensors={s.sensors} estimator={s.primary} periods={s.periods} ppr={s.ppr} "
                   f"radius={s.radius} output-rate={s.output_rate:g}")
