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
@click.option("--stats", type=click.Path(dir_okay=False),
              help="Write the gateway's counters as JSON here (and, under \"replay\", which path ran).")
@click.option("--streaming", is_flag=True,
              help="Force the streaming path (frame by frame through the daemon's core, the reference) instead "
                   "of the fast whole-log path; both give the same outputs, the fast one falls back by itself "
                   "whenever it cannot guarantee that.")
def command(input_log, output_log, dbc, wheels, config_file, calibration, stats, streaming):
    """Replay INPUT_LOG through the gateway and write its output frames, on the input's time base."""
    from ..replay import replay_log
    cfg = make_config(config_file, wheels, dbc=dbc, calibration=calibration)
    cal = None
    if cfg.calibration:
        from ..calibration import load_calibration
        cal = load_calibration(cfg.calibration)
    info: dict = {}
    try:
        counters = replay_log(input_log, output_log, cfg, calibration=cal, streaming=streaming, info=info)
    except (ValueError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    sent = sum(counters["sent"].values())
    path = "fast path" if info.get("path") == "fast" else f"streaming path: {info.get('fallback_reason')}"
    click.echo(f"{counters['received']} frames in, {sent} out -> {output_log}; rejected "
               f"{sum(counters['rejected'].values())}, lost {counters['lost_input_frames']} ({path})")
    if stats:
        replay = {k: info[k] for k in ("path", "fallback_reason", "stages", "stages_cpu", "estimators", "notes")
                  if k in info}
        with open(stats, "w") as fh:
            json.dump({**counters, "replay": replay}, fh, indent=2)
