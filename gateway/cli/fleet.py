"""``can-gateway fleet analyze|replay``: the single-log commands over a fleet's logs on a Dask cluster."""
from __future__ import annotations

import click

from .common import UserError, config_option, dbc_option, make_config, need, wheel_option

#: exit codes besides 0 (every log done), 2 (a user error: nothing run) and 130 (interrupted: rerun to resume)
EXIT_FAILED = 3    # done, but some logs failed (their own fault: corrupt, empty, outside the layout): rows say why
EXIT_LOST = 4      # some logs not finished (their worker was lost beyond the retries): a rerun retries them

paths_argument = click.argument("paths", nargs=-1, metavar="PATH_OR_GLOB...")
out_option = click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
                          help="Output directory; rerun with the same one to resume (finished logs are skipped).")
manifest_option = click.option(
    "--manifest", type=click.Path(exists=True, dir_okay=False),
    help="CSV with columns path, vehicle, recorded_at (ISO) and any free columns. Without it the layout "
         "VEHICLE/YYYY-MM-DD/FILE says which vehicle and day a log is.")
scheduler_option = click.option("--scheduler", metavar="ADDRESS",
                                help="A running Dask scheduler, e.g. tcp://host:8786 or tls://host:8786 (with Dask's "
                                     "TLS settings, docs/fleet.md; the workers must reach the log paths). Default: "
                                     "DASK_SCHEDULER_ADDRESS if set, else a local cluster of worker processes.")
workers_option = click.option("--workers", type=click.IntRange(min=1),
                              help="Worker processes of the local cluster (default: the cores / --threads-per-worker).")
threads_option = click.option("--threads-per-worker", type=click.IntRange(min=1),
                              help="Threads of each local worker process (default 1: the tasks are CPU-bound Python).")
memory_option = click.option("--memory-limit", metavar="BYTES",
                             help="Memory limit of each local worker: 4GiB, a fraction of this machine's (0.25), "
                                  "auto (default: the memory split between the workers) or 0 (none).")
listen_option = click.option("--listen", metavar="HOST",
                             help="Interface the local cluster's scheduler, workers and dashboard listen on "
                                  "(default 127.0.0.1: this machine only; 0.0.0.0: every interface).")


def fleet_options(fn):
    """The options both fleet commands share (the logs, the output, the cluster, the wheels)."""
    for option in reversed((paths_argument, out_option, manifest_option, scheduler_option, workers_option,
                            threads_option, memory_option, listen_option, dbc_option, wheel_option)):
        fn = option(fn)
    return fn


def _entries(paths, manifest):
    from ..fleet.inventory import FleetError, inventory
    try:
        return inventory(paths, manifest)
    except FleetError as exc:
        raise UserError(str(exc)) from None


def _cluster(scheduler, **local) -> dict:
    """The cluster to run on, checked before any work (``gateway.fleet.runner.cluster_options``)."""
    from ..fleet.inventory import FleetError
    from ..fleet.runner import cluster_options
    try:
        return cluster_options(scheduler, **local)
    except FleetError as exc:
        raise UserError(str(exc)) from None


def _finish(summary, failed: int, line: str) -> None:
    """The counts as the last line, then the exit code: 130 interrupted, ``EXIT_LOST``, ``EXIT_FAILED``, 0."""
    if summary.lost and not summary.interrupted:
        click.echo(f"{len(summary.lost)} logs not finished (worker lost): rerun to retry them", err=True)
    click.echo(line)
    if summary.interrupted:
        raise SystemExit(130)
    if summary.lost:
        raise SystemExit(EXIT_LOST)
    if failed:
        raise SystemExit(EXIT_FAILED)


@click.group("fleet")
def command():
    """Analyse or replay every log of a fleet on Dask (a local cluster by default)."""


@command.command("analyze")
@fleet_options
@click.option("--map", "map_file", type=click.Path(exists=True, dir_okay=False),
              help="TOML mapping another DBC's signals onto the analysis' roles (as for 'analyze').")
@click.option("--no-plots", is_flag=True, help="fleet.md without the PNG plots.")
def analyze_command(paths, out_dir, manifest, scheduler, workers, threads_per_worker, memory_limit, listen, dbc,
                    wheels, map_file, no_plots):
    """Run 'analyze' on every log; write logs.parquet/, effects.parquet/ (by vehicle and day) and fleet.md with the
    sensors whose parameters drifted or changed."""
    need("fleet", "fleet analyze")
    if not no_plots:
        need("report", "fleet analyze", "give --no-plots")
    from ..fleet.inventory import FleetError
    from ..fleet.jobs import fleet_analyze
    cluster = _cluster(scheduler, workers=workers, threads_per_worker=threads_per_worker,
                       memory_limit=memory_limit, listen=listen)
    entries = _entries(paths, manifest)
    if wheels:
        make_config(None, wheels)      # a bad --wheel is a user error before any task runs
    try:
        summary, report = fleet_analyze(entries, out_dir, scheduler=scheduler, workers=workers,
                                        wheel_specs=wheels, dbc=dbc, map_file=map_file, plots=not no_plots,
                                        echo=lambda m: click.echo(m, err=True), cluster=cluster)
    except FleetError as exc:
        raise UserError(str(exc)) from None
    for f in report["flags"]:
        click.echo(f"FLAGGED {f['vehicle']} {f['wheel']} {f['sensor']} {f['effect']}.{f['param']}: "
                   f"{'sudden change on' if f['kind'] == 'step' else 'drift over'} {f['day']} "
                   f"({f['before']:.4g} -> {f['after']:.4g}, {f['z']:.0f} sigma)")
    unjudged = (f", too few days to judge {report['unjudged']} sensors of {report['unjudged_vehicles']} vehicles"
                if report.get("unjudged_vehicles") else "")
    _finish(summary, report["failed"],
            f"{report['logs']} logs, {report['failed']} failed, {report['lost']} lost, {len(report['flags'])} "
            f"parameters flagged{unjudged}; {summary.done} done now, {summary.skipped} earlier "
            f"({summary.elapsed_s:.1f} s) -> {out_dir}/fleet.md")


@command.command("replay")
@fleet_options
@config_option
@click.option("--calibration-dir", type=click.Path(exists=True, file_okay=False),
              help="Calibrations per vehicle: DIR/<VEHICLE>.toml or DIR/<VEHICLE>/calibration.toml.")
@click.option("--against", metavar="DIR_OR_VERSION",
              help="Baseline: a previous 'fleet replay' output directory, or a gateway version replayed into "
                   "--out before. Default: the gateway outputs recorded in each log.")
def replay_command(paths, out_dir, manifest, scheduler, workers, threads_per_worker, memory_limit, listen, dbc,
                   wheels, config_file, calibration_dir, against):
    """Re-run the gateway over every log and compare its outputs with a baseline: speed differences, lock
    and fault decisions changed, per log and wheel (summary.md)."""
    need("fleet", "fleet replay")
    from ..fleet.compare import differs
    from ..fleet.inventory import FleetError
    from ..fleet.jobs import fleet_replay
    cluster = _cluster(scheduler, workers=workers, threads_per_worker=threads_per_worker,
                       memory_limit=memory_limit, listen=listen)
    entries = _entries(paths, manifest)
    cfg = make_config(config_file, wheels, dbc=dbc)
    try:
        summary, rows = fleet_replay(entries, out_dir, cfg, calibration_dir=calibration_dir, against=against,
                                     scheduler=scheduler, workers=workers, echo=lambda m: click.echo(m, err=True),
                                     cluster=cluster)
    except FleetError as exc:
        raise UserError(str(exc)) from None
    compared = [r for r in rows if r.get("wheels") is not None]
    changed = [r for r in compared if differs(r["wheels"])]
    locks = sum(len(c["lock_changes"]) for r in compared for c in r["wheels"].values())
    failed = sum(r["status"] == "failed" for r in rows)
    _finish(summary, failed,
            f"{len(rows)} logs, {len(compared)} compared, {len(changed)} differ, {locks} lock decisions changed, "
            f"{failed} failed, {len(summary.lost)} lost; {summary.done} replayed now, {summary.skipped} earlier "
            f"-> {out_dir}/summary.md")
