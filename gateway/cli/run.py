"""``can-gateway run``: the daemon on a CAN interface."""
from __future__ import annotations

import asyncio
import logging
import signal
import sys

import click

from .common import config_option, dbc_option, make_config, wheel_option

log = logging.getLogger("gateway")


@click.command("run")
@click.option("--interface", help="python-can interface (socketcan, virtual, pcan, kvaser, ...). Default: [bus] or virtual.")
@click.option("--channel", help="Channel (can0, vcan0, ...). Default: [bus] or vcan0.")
@dbc_option
@wheel_option
@config_option
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False),
              help="calibration.toml written by 'can-gateway analyze'.")
@click.option("--duration", type=float, help="Stop after this many seconds (default: run until SIGINT/SIGTERM).")
def command(interface, channel, dbc, wheels, config_file, calibration, duration):
    """Run the gateway daemon until SIGINT or SIGTERM."""
    from ..core import GatewayCore
    from ..daemon import open_bus, serve, acceptance_filters
    cfg = make_config(config_file, wheels, interface=interface, channel=channel, dbc=dbc, calibration=calibration)
    cal = None
    if cfg.calibration:
        from ..calibration import load_calibration
        cal = load_calibration(cfg.calibration)
    logging.getLogger().setLevel(min(logging.getLogger().level, logging.INFO))
    core = GatewayCore(cfg, calibration=cal)
    try:
        bus = open_bus(cfg, can_filters=acceptance_filters(core.db))
    except Exception as exc:  # python-can raises many kinds here; all mean "cannot open"
        raise click.ClickException(f"cannot open {cfg.bus.interface} channel {cfg.bus.channel}: {exc}") from None
    log.info("gateway on %s/%s, wheels %s", cfg.bus.interface, cfg.bus.channel,
             ", ".join(f"{w}({s.sensors},{s.primary})" for w, s in cfg.wheels.items()))

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if duration:
            loop.call_later(duration, stop.set)
        return await serve(core, bus, stop)

    try:
        code = asyncio.run(main())
    finally:
        bus.shutdown()
    sys.exit(code)
