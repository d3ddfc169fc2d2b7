"""``can-gateway analyze``: residuals of the nominal model in a recorded log, traced to physical effects."""
from __future__ import annotations

import click

from .common import UserError, check_dbc, dbc_option, make_config, need, wheel_option


@click.command("analyze")
@click.argument("input_log", type=click.Path(exists=True, dir_okay=False))
@click.option("--report", "report_dir", required=True, type=click.Path(file_okay=False),
              help="Directory for report.md, report.json, PNG plots and calibration.toml.")
@dbc_option
@wheel_option
@click.option("--map", "map_file", type=click.Path(exists=True, dir_okay=False),
              help="TOML mapping another DBC's signals onto the analysis' roles (wheel speeds, pulse counters, "
                   "yaw rate, longitudinal acceleration, reference speed); see examples/brz-map.toml.")
@click.option("--blocks", type=click.IntRange(2, 64), help="Number of alternating train/held-out blocks (default: 4..8 by length).")
@click.option("--no-plots", is_flag=True, help="Skip the PNG plots (faster).")
@click.option("-q", "--quiet", is_flag=True, help="Only the summary line.")
@click.option("-v", "--verbose", is_flag=True, help="Also every candidate of every selection round (on stderr).")
def command(input_log, report_dir, dbc, wheels, map_file, blocks, no_plots, quiet, verbose):
    """Analyse INPUT_LOG (any python-can format): fit the nominal model, find the effects that explain its
    residual (validated on held-out time), and write the report and a calibration."""
    if wheels:
        make_config(None, wheels)      # a bad --wheel is an error before the log is read
    if dbc and not map_file:      # a maker's DBC (--map) is read leniently by the analysis, each drop named
        check_dbc(dbc, gateway=True)
    if not no_plots:
        need("report", "analyze", "give --no-plots")
    from ..analysis import analyze
    from ..analysis.mapping import MapError
    from ..config import ConfigError
    say = None if quiet else (lambda m: click.echo(m, err=True))
    detail = say if verbose else None
    try:
        res = analyze(input_log, report_dir, dbc=dbc, wheel_specs=wheels, map_file=map_file, blocks=blocks,
                      plots=not no_plots, log=say, detail=detail)
    except (MapError, ConfigError) as exc:
        raise UserError(str(exc)) from None
    except Exception as exc:
        bad = _unreadable(input_log)      # the analysis' own reader does not say which line: ours does
        if bad is not None:
            raise UserError(bad) from None
        if isinstance(exc, ValueError):   # the log's content does not fit (no gateway frames, nothing mapped ...)
            raise UserError(str(exc)) from None
        if isinstance(exc, OSError):
            raise click.ClickException(str(exc)) from None
        raise
    from ..analysis.report import headline_metric
    for w, sensors in res["wheels"].items():
        for s, e in sensors.items():
            names = ", ".join(x["name"] for x in e["effects"]) or "nothing added"
            key, unit = headline_metric(e)      # motion-limited: the metric that applies, not speed_rms
            click.echo(f"{w} {s}: {names}; {key} {e['error_before'][key]:.4g} -> "
                       f"{e['error_after'][key]:.4g} {unit} (held-out)")
    click.echo(f"report -> {report_dir}/report.md ({res['elapsed_s']:.1f} s)")


def _unreadable(path) -> str | None:
    """Why ``path`` cannot be read as a log (file, line, what was expected), or None when it can."""
    from ..offline import read_table
    from ..offline.frames import LogFormatError
    try:
        read_table(path)
    except LogFormatError as exc:
        return str(exc)
    return None
