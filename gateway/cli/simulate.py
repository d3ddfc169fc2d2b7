"""``can-gateway simulate``: the simulated sensor ECUs, into a log file or live on a bus."""
from __future__ import annotations

import math

import click

from .common import (FiniteFloatRange, OutputFile, announce_wheels, check_interface, duration_option, make_config,
                     scenario_type, wheel_option)


@click.command("simulate")
@click.option("--scenario", type=scenario_type(), default="abs", show_default=True)
@duration_option("Seconds, at most 3600 (default: the scenario's own length).", maximum=3600.0)
@click.option("--out", "out", type=OutputFile(log=True), help="Log file; format by suffix (.log = candump).")
@wheel_option
@click.option("--seed", type=int, default=0, show_default=True, help="Noise and ECU clock seed.")
@click.option("--speed", type=FiniteFloatRange(-400.0, 400.0),
              help="Constant speed in rad/s for constant/highspeed (|speed| <= 400).")
@click.option("--no-ref", is_flag=True, help="Do not send VEHICLE_REF.")
@click.option("--interface", help="Send live on this python-can interface instead of writing a log.")
@click.option("--channel", help="Channel for --interface.")
@click.option("--as-fast-as-possible", "afap", is_flag=True, help="Live: do not pace in real time.")
@click.option("--effect", "effects", multiple=True, metavar="[POS.]SENSOR.FIELD=VALUE",
              help="Sensor imperfection, e.g. sincos.offset_sin=0.05, FL.encoder.eccentricity=0.002, "
                   "sincos_drift_ppm=80, FL.sincos_latency_s=0.004 (an ECU's extra latency); changing during the run: "
                   "sincos.step_at=5 with sincos.step_offset_sin=0.05 (a step), sincos.drift_from=2 with "
                   "sincos.drift_offset_sin=0.002 (V/s) or sincos.drift_gain_cos=0.001 (1/s) (a slow drift). "
                   "Fields: see gateway/sim/sensors.py. Repeatable.")
@click.option("--ecu", "ecus", multiple=True, metavar="POS.SENSOR|ref",
              help="Only this ECU's frames (e.g. FL.sincos, RR.encoder, ref); repeat for several. "
                   "Run one process per ECU this way; the same --seed keeps them one consistent vehicle.")
def command(scenario, duration, out, wheels, seed, speed, no_ref, interface, channel, afap, effects, ecus):
    """Generate the frames of the simulated sensor ECUs for a scenario."""
    if not out and not interface:
        raise click.UsageError("give --out LOG or --interface/--channel")
    if interface:
        check_interface(interface)
    cfg = make_config(None, wheels)
    announce_wheels(cfg)
    from ..sim import generate_frames, make_scenario, send_frames, write_log
    from ..sim.ecu import sensors_for
    radius = next(iter(cfg.wheels.values())).radius if cfg.wheels else 0.30
    sc = make_scenario(scenario, duration, radius=radius, speed=speed)
    parsed = {}
    for e in effects:
        key, eq, value = e.partition("=")
        try:
            parsed[key.strip()] = float(value)
        except ValueError:
            raise click.UsageError(f"--effect {e!r}: expected KEY=NUMBER") from None
        if not math.isfinite(parsed[key.strip()]):
            raise click.UsageError(f"--effect {e!r}: expected KEY=NUMBER (a finite number)")
    try:
        sensors = sensors_for(cfg, parsed)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    keep = _ecu_ids(ecus) if ecus else None     # validated before the (long) generation; the DBC read once
    frames = generate_frames(sc, sensors, seed=seed, vehicle_ref=not no_ref)
    if keep is not None:
        frames = [f for f in frames if f.arbitration_id in keep]
    if out:
        write_log(out, frames, channel=channel or "can0")
        click.echo(f"{len(frames)} frames, {sc.duration:g} s of '{scenario}' -> {out}")
    if interface:
        import can
        failed = [0]
        with can.Bus(interface=interface, channel=channel or "vcan0") as bus:
            n = send_frames(bus, frames, realtime=not afap, failed=failed)
        click.echo(f"sent {n} frames on {interface}/{channel or 'vcan0'}"
                   + (f"; {failed[0]} refused by the bus" if failed[0] else ""))


def _ecu_ids(ecus) -> set[int]:
    from ..codec import load_dbc
    db = load_dbc()
    ids = set()
    for e in ecus:
        if e.lower() == "ref":
            ids.add(db.get_message_by_name("VEHICLE_REF").frame_id)
            continue
        pos, _, sensor = e.partition(".")
        name = {"sincos": "SINCOS", "encoder": "ENC"}.get(sensor.lower())
        if pos.upper() not in ("FL", "FR", "RL", "RR") or name is None:
            raise click.UsageError(f"--ecu {e!r}: expected POS.sincos, POS.encoder or ref (POS in FL FR RL RR)")
        ids.add(db.get_message_by_name(f"{name}_{pos.upper()}").frame_id)
    return ids
