"""``can-gateway replay``: the daemon's engine over a recorded log, as fast as it goes."""
from __future__ import annotations

import json

import click

from .common import (OutputFile, UserError, announce_wheels, config_option, dbc_option, load_calibration_file,
                     make_config, wheel_option)


@click.command("replay")
@click.argument("input_log", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "output_log", required=True, type=OutputFile(log=True),
              help="Output log of the gateway's frames only; format by suffix.")
@dbc_option
@wheel_option
@config_option
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False),
              help="calibration.toml written by 'can-gateway analyze'.")
@click.option("--stats", type=OutputFile(),
              help="Write the gateway's counters as JSON here (and, under \"replay\", which path ran).")
@click.option("--chunk", type=click.IntRange(1), default=65536, show_default=True,
              help="Frames per call into the engine. Any value gives the same outputs (the engine's chunk "
                   "invariance); 1 feeds frame by frame, as a daemon woken per frame would.")
@click.option("--no-learning", is_flag=True,
              help="Without the online Sin-Cos calibration (on by default, as in the daemon): what the offline "
                   "--calibration alone does.")
@click.option("--allow-empty", is_flag=True,
              help="Write the outputs even when the log holds no usable gateway input frame (they are then all "
                   "'not available'); without it such a log is an error (exit 2).")
def command(input_log, output_log, dbc, wheels, config_file, calibration, stats, chunk, no_learning,
            allow_empty):
    """Replay INPUT_LOG through the gateway and write its output frames, on the input's time base."""
    cfg = make_config(config_file, wheels, dbc=dbc, calibration=calibration)
    cal = load_calibration_file(cfg.calibration) if cfg.calibration else None
    announce_wheels(cfg)
    if cal is not None:
        click.echo(_calibration_use(cal, cfg.wheels, cfg.calibration), err=True)
    from ..offline.frames import LogFormatError
    from ..replay import replay_log
    info: dict = {}
    try:
        counters = replay_log(input_log, output_log, cfg, calibration=cal, chunk=chunk, info=info,
                              allow_empty=allow_empty, learning=not no_learning)
    except LogFormatError as exc:
        raise UserError(str(exc)) from None
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    sent = sum(counters["sent"].values())
    engine_s = (info.get("stages") or {}).get("engine", 0.0)
    click.echo(f"{counters['received']} frames in, {sent} out -> {output_log}; rejected "
               f"{sum(counters['rejected'].values())}, lost {counters['lost_input_frames']} "
               f"(engine {engine_s:.2f} s)")
    if stats:
        replay = {k: info[k] for k in ("path", "chunk", "frames", "outputs", "stages") if k in info}
        with open(stats, "w") as fh:
            json.dump({**counters, "replay": replay}, fh, indent=2)


def _calibration_use(cal, wheels, path) -> str:
    """One line: which calibration entries this replay applies and which it reads but does not use."""
    import tomllib
    applied, ignored = [], []
    for w, c in cal.items():
        if w not in wheels:
            ignored.append(f"{w} (wheel not run)")
            continue
        if c.sincos is not None and (not c.sincos.identity or c.sincos.clock_ppm):
            applied.append(f"{w} sincos")
        if c.encoder is not None and not c.encoder.identity:
            applied.append(f"{w} encoder")
        if c.sensor_lag_s:
            applied.append(f"{w} sensor_lag_s")
        if c.radius_scale != 1.0:
            ignored.append(f"{w} radius_scale")
    with open(path, "rb") as fh:
        ignored += [f"vehicle.{k}" for k in tomllib.load(fh).get("vehicle", {})]
    return (f"calibration {path}: applied {', '.join(applied) or 'nothing'}; ignored (informational) "
            f"{', '.join(ignored) or 'nothing'}")
