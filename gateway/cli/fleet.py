"""``can-gateway fleet analyze|replay``: the single-log commands over a fleet's logs on a Dask cluster."""
from __future__ import annotations

import click

from .common import config_option, dbc_option, make_config, wheel_option

paths_argument = click.argument("paths", nargs=-1, metavar="PATH_OR_GLOB...")
out_option = click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
                          help="Output directory; rerun with the same one to resume (finished logs are skipped).")
manifest_option = click.option(
    "--manifest", type=click.Path(exists=True, dir_okay=False),
    help="CSV with columns path, vehicle, recorded_at (ISO) and any free columns. Without it the layout "
         "VEHICLE/YYYY-MM-DD/FILE says which vehicle and day a log is.")
scheduler_option = click.option("--scheduler", metavar="ADDRESS",
                                help="A running Dask scheduler, e.g. tcp://host:8786 (the workers must reach the "
                                     "log paths). Default: a local cluster of worker processes.")
workers_option = click.option("--workers", type=click.IntRange(min=1),
                              help="Worker processes of the local cluster (default: the number of cores).")


def fleet_options(fn):
    """The options both fleet commands share (the logs, the output, the cluster, the wheels)."""
    for option in reversed((paths_argument, out_option, manifest_option, scheduler_option, workers_option,
                            dbc_option, wheel_option)):
        fn = option(fn)
    return fn


def _entries(paths, manifest):
    from ..fleet.inventory import FleetError, inventory
    try:
        return inventory(paths, manifest)
    except FleetError as exc:
        raise click.UsageError(str(exc)) from None


def _check(scheduler, workers):
    if scheduler and workers:
        raise click.UsageError("give --scheduler ADDRESS or --workers N, not both")


def _exit(summary):
    if summary.interrupted:
        raise SystemExit(130)
    if summary.lost:
        click.echo(f"{len(summary.lost)} logs not finished (worker lost): rerun to retry them", err=True)
        raise SystemExit(1)


@click.group("fleet")
def command():
    """Analyse or replay every log of a fleet on Dask (a local cluster by default)."""


@command.command("analyze")
@fleet_options
@click.option("--map", "map_file", type=click.Path(exists=True, dir_okay=False),
              help="TOML mapping another DBC's signals onto the analysis' roles (as for 'analyze').")
@click.option("--no-plots", is_flag=True, help="fleet.md without the PNG plots.")
def analyze_command(paths, out_dir, manifest, scheduler, workers, dbc, wheels, map_file, no_plots):
    """Run 'analyze' on every log; write logs.parquet/, effects.parquet/ (by vehicle) and fleet.md with the
    sensors whose parameters drifted or changed."""
    from ..fleet.inventory import FleetError
    from ..fleet.jobs import fleet_analyze
    _check(scheduler, workers)
    entries = _entries(paths, manifest)
    if wheels:
        make_config(None, wheels)      # a bad --wheel is a user error before any task runs
    try:
        summary, report = fleet_analyze(entries, out_dir, scheduler=scheduler, workers=workers,
                                        wheel_specs=wheels, dbc=dbc, map_file=map_file, plots=not no_plots,
                                        echo=lambda m: click.echo(m, err=True))
    except FleetError as exc:
        raise click.UsageError(str(exc)) from None
    for f in report["flags"]:
        click.echo(f"FLAGGED {f['vehicle']} {f['wheel']} {f['sensor']} {f['effect']}.{f['param']}: "
                   f"{'sudden change on' if f['kind'] == 'step' else 'drift over'} {f['day']} "
                   f"({f['before']:.4g} -> {f['after']:.4g}, {f['z']:.0f} sigma)")
    click.echo(f"{report['logs']} logs, {report['failed']} failed, {len(report['flags'])} parameters flagged; "
               f"{summary.done} done now, {summary.skipped} earlier ({summary.elapsed_s:.1f} s) -> {out_dir}/fleet.md")
    _exit(summary)


@command.command("replay")
@fleet_options
@config_option
@click.option("--calibration-dir", type=click.Path(exists=True, file_okay=False),
              help="Calibrations per vehicle: DIR/<VEHICLE>.toml or DIR/<VEHICLE>/calibration.toml.")
@click.option("--against", metavar="DIR_OR_VERSION",
              help="Baseline: a previous 'fleet replay' output directory, or a gateway version replayed into "
                   "--out before. Default: the gateway outputs recorded in each log.")
def replay_command(paths, out_dir, manifest, scheduler, workers, dbc, wheels, config_file, calibration_dir, against):
    """Re-run the gateway over every log and compare its outputs with a baseline: speed differences, lock
    and fault decisions changed, per log and wheel (summary.md)."""
    from ..fleet.compare import differs
    from ..fleet.inventory import FleetError
    from ..fleet.jobs import fleet_replay
    _check(scheduler, workers)
    entries = _entries(paths, manifest)
    cfg = make_config(config_file, wheels, dbc=dbc)
    try:
        summary, rows = fleet_replay(entries, out_dir, cfg, calibration_dir=calibration_dir, against=against,
                                     scheduler=scheduler, workers=workers, echo=lambda m: click.echo(m, err=True))
    except FleetError as exc:
        raise click.UsageError(str(exc)) from None
    compared = [r for r in rows if r.get("wheels") is not None]
    changed = [r for r in compared if differs(r["wheels"])]
    locks = sum(len(c["lock_changes"]) for r in compared for c in r["wheels"].values())
    click.echo(f"{len(rows)} logs, {len(compared)} compared, {len(changed)} differ, {locks} lock decisions "
               f"changed; {summary.done} replayed now, {summary.skipped} earlier -> {out_dir}/summary.md")
    _exit(summary)
