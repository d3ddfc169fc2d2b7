"""``can-gateway replay``: the gateway's pipeline over a recorded log, as fast as possible."""
from __future__ import annotations

import json

import click

from .common import config_option, dbc_option, make_config, wheel_option


@click.command("replay")
@click.argument("input_log", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "output_log", required=True, type=click.Path(dir_okay=False),
              help="Output log of the gateway's frames only; format by suffix.")
@dbc_option
@wheel_option
@config_option
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False),
              help="calibration.toml written by 'can-gateway analyze'.")
@click.option("--stats", type=click.Path(dir_okay=False), help="Write the gateway's counters as JSON here.")
def command(input_log, output_log, dbc, wheels, config_file, calibration, stats):
    """Replay INPUT_LOG through the gateway and write its output frames, on the input's time base."""
    from ..replay import replay_log
    cfg = make_config(config_file, wheels, dbc=dbc, calibration=calibration)
    cal = None
    if cfg.calibration:
        from ..calibration import load_calibration
        cal = load_calibration(cfg.calibration)
    try:
        counters = replay_log(input_log, output_log, cfg, calibration=cal)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    sent = sum(counters["sent"].values())
    click.echo(f"{counters['received']} frames in, {sent} out -> {output_log}; rejected "
               f"{sum(counters['rejected'].values())}, lost {counters['lost_input_frames']}")
    if stats:
        with open(stats, "w") as fh:
            json.dump(counters, fh, indent=2)
