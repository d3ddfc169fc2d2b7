"""``can-gateway simulate``: the simulated sensor ECUs, into a log file or live on a bus."""
from __future__ import annotations

import click

from ..sim import SCENARIOS
from .common import make_config, wheel_option


@click.command("simulate")
@click.option("--scenario", type=click.Choice(sorted(SCENARIOS)), default="abs", show_default=True)
@click.option("--duration", type=float, help="Seconds (default: the scenario's own length).")
@click.option("--out", "out", type=click.Path(dir_okay=False), help="Log file; format by suffix (.log = candump).")
@wheel_option
@click.option("--seed", type=int, default=0, show_default=True, help="Noise and ECU clock seed.")
@click.option("--speed", type=float, help="Constant speed in rad/s for constant/highspeed.")
@click.option("--no-ref", is_flag=True, help="Do not send VEHICLE_REF.")
@click.option("--interface", help="Send live on this python-can interface instead of writing a log.")
@click.option("--channel", help="Channel for --interface.")
@click.option("--as-fast-as-possible", "afap", is_flag=True, help="Live: do not pace in real time.")
@click.option("--effect", "effects", multiple=True, metavar="[POS.]SENSOR.FIELD=VALUE",
              help="Sensor imperfection, e.g. sincos.offset_sin=0.05, FL.encoder.eccentricity=0.002, "
                   "sincos_drift_ppm=80. Fields: see gateway/sim/sensors.py. Repeatable.")
def command(scenario, duration, out, wheels, seed, speed, no_ref, interface, channel, afap, effects):
    """Generate the frames of the simulated sensor ECUs for a scenario."""
    from ..sim import generate_frames, make_scenario, send_frames, write_log
    from ..sim.ecu import sensors_for
    if not out and not interface:
        raise click.UsageError("give --out LOG or --interface/--channel")
    cfg = make_config(None, wheels)
    radius = next(iter(cfg.wheels.values())).radius if cfg.wheels else 0.30
    sc = make_scenario(scenario, duration, radius=radius, speed=speed)
    parsed = {}
    for e in effects:
        key, eq, value = e.partition("=")
        try:
            parsed[key.strip()] = float(value)
        except ValueError:
            raise click.UsageError(f"--effect {e!r}: expected KEY=NUMBER") from None
    try:
        sensors = sensors_for(cfg, parsed)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    frames = generate_frames(sc, sensors, seed=seed, vehicle_ref=not no_ref)
    if out:
        write_log(out, frames, channel=channel or "can0")
        click.echo(f"{len(frames)} frames, {sc.duration:g} s of '{scenario}' -> {out}")
    if interface:
        import can
        with can.Bus(interface=interface, channel=channel or "vcan0") as bus:
            n = send_frames(bus, frames, realtime=not afap)
        click.echo(f"sent {n} frames on {interface}/{channel or 'vcan0'}")
