"""The fleet engine on dask.distributed: one task per log, results stored as they finish, resumable.

Without a scheduler address a ``LocalCluster`` of worker processes (one thread each: the single-log functions
are CPU-bound Python and numpy) runs on this machine; with one, the running cluster is used and every worker
must be able to open the log paths (shared filesystem, or URLs fsspec opens). A worker that dies has its
tasks rerun by the scheduler (``distributed.scheduler.allowed-failures`` times, default 3); a log that kills
workers that often comes back as ``KilledWorker`` and is reported, not stored, so the next run tries again.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from dataclasses import dataclass, field

from .inventory import FleetError, LogEntry
from .store import ResultStore, safe
from .tasks import identity


@dataclass
class RunSummary:
    total: int = 0
    skipped: int = 0             # finished by an earlier run (same content, gateway version and settings)
    done: int = 0                # finished in this run, stored
    failed: int = 0              # of those, the log's own error (stored: a corrupt log stays reported)
    lost: list = field(default_factory=list)   # (entry, reason): not stored, a rerun retries them
    interrupted: bool = False
    elapsed_s: float = 0.0
    dashboard: str | None = None
    results: dict = field(default_factory=dict)   # path -> (key, result) for every entry with a result

    @property
    def remaining(self) -> int:
        return self.total - self.skipped - self.done


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None):
    """A Client on the given scheduler, or on a LocalCluster of ``workers`` processes (default: the cores)."""
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="15s")
        except (OSError, TimeoutError) as exc:
            raise FleetError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    logging.getLogger("distributed").setLevel(logging.ERROR)   # its shutdown chatter would bury the summary
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, silence_logs=logging.ERROR)
    client = Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()


class Progress:
    """One status line: done / failed / remaining, rate and ETA; redrawn in place on a terminal, else at
    most every 5 s."""

    def __init__(self, summary: RunSummary, stream=None):
        self.s, self.stream = summary, stream or sys.stderr
        self.t0 = time.monotonic()
        self.tty = self.stream.isatty()
        self.last = 0.0

    def line(self) -> str:
        s = self.s
        el = time.monotonic() - self.t0
        rate = s.done / el if el > 0 else 0.0
        left = s.remaining - len(s.lost)
        eta = f"{left / rate:.0f} s" if rate > 0 else "-"
        return (f"[fleet] {s.done + s.skipped}/{s.total} done ({s.skipped} from earlier runs), {s.failed} failed, "
                f"{len(s.lost)} lost, {left} remaining, {rate:.2f} logs/s, ETA {eta}")

    def update(self, final: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
            self.stream.flush()
        elif final or now - self.last >= 5.0:
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self.last = now


def run(entries: list[LogEntry], store: ResultStore, submit, key_of, scheduler=None, workers=None,
        echo=None) -> RunSummary:
    """Run ``submit(client, entry, skip_shas) -> Future`` for every entry not finished yet.

    ``key_of(sha, vehicle)`` names a log's result (content hash + gateway version [+ settings]); a result is stored by
    this process as soon as its task returns. Ctrl-C cancels what is pending and returns (``interrupted``):
    everything stored stays valid and the same command resumes."""
    echo = echo or (lambda m: print(m, file=sys.stderr))
    s = RunSummary(total=len(entries))
    t0 = time.monotonic()
    by_ident, shas_by_size = {}, {}
    for _, r in store.all():
        if r.get("sha256") and r.get("key") == key_of(r["sha256"], r.get("vehicle")):
            by_ident[(r["path"], r.get("size"), r.get("mtime_ns"))] = r
            shas_by_size.setdefault(r.get("size"), set()).add(r["sha256"])
    todo = []
    for e in entries:
        try:
            ident = identity(e.path)
        except OSError:
            ident = (None, None)      # the client may not see it; the worker will tell
        r = by_ident.get((e.path, *ident))
        if r is not None:
            s.skipped += 1
            s.results[e.path] = (r["key"], r)
        else:
            todo.append((e, shas_by_size.get(ident[0], set())))
    progress = Progress(s)
    if not todo:
        echo(f"[fleet] all {s.total} logs already done in {store.root} (same content and gateway version)")
        s.elapsed_s = time.monotonic() - t0
        return s
    from distributed import as_completed
    with dask_client(scheduler, workers) as client:
        s.dashboard = client.dashboard_link if _has_dashboard(client) else None
        n_workers = len(client.scheduler_info().get("workers", {}))
        echo(f"[fleet] {len(todo)} logs to do on {client.scheduler.address} ({n_workers} workers); dashboard: "
             f"{s.dashboard or 'none (install bokeh >= 3.1 for it)'}")
        futures = {submit(client, e, skip): e for e, skip in todo}
        try:
            for fut in as_completed(list(futures)):
                e = futures.pop(fut)
                _collect(fut, e, store, key_of, s)
                progress.update()
        except KeyboardInterrupt:
            s.interrupted = True
            client.cancel(list(futures))
            progress.update(final=True)
            echo(f"[fleet] interrupted: {s.done} logs finished in this run are stored; "
                 f"{len(futures)} not finished; run the same command again to resume")
        else:
            progress.update(final=True)
    s.elapsed_s = time.monotonic() - t0
    return s


def _has_dashboard(client) -> bool:
    try:
        return "dashboard" in client.scheduler_info().get("services", {})
    except Exception:          # an older scheduler without the field: assume none rather than fail the run
        return False


def _collect(fut, e: LogEntry, store: ResultStore, key_of, s: RunSummary) -> None:
    if fut.status == "cancelled":
        return
    if fut.status == "error":
        exc = fut.exception()
        s.lost.append((e, f"{type(exc).__name__}: {exc}"))   # worker loss beyond the retries: not the log's fault
        return
    r = fut.result()
    if r["status"] == "already_done":
        key = key_of(r["sha256"], e.vehicle)
        # the same content stored before, perhaps under another vehicle's directory (a copied log)
        old = next(iter(sorted(store.dir.glob(f"*/{key}.json"))), None)
        if old is not None:
            import json
            s.skipped += 1
            s.results[e.path] = (key, {**json.loads(old.read_text()), "path": e.path, "vehicle": e.vehicle,
                                       "recorded_at": e.recorded_at})
            return
        s.lost.append((e, "its stored result vanished while the run went on"))
        return
    if not r.get("sha256"):
        # unreadable: no content hash to key it by, so not stored; reported in this run's table
        s.done += 1
        s.failed += 1
        s.results[e.path] = (f"unreadable-{safe(e.path)[-40:]}", {**r, "vehicle": e.vehicle})
        return
    key = key_of(r["sha256"], e.vehicle)
    r.update(key=key, vehicle=e.vehicle, recorded_at=e.recorded_at, extra=e.extra, path=e.path)
    arrays = {}
    for part in ("outputs", "recorded"):
        for k, v in (r.pop(part, None) or {}).items():
            arrays[f"{part}/{k}"] = v
    store.write(e.vehicle, key, r, arrays)
    s.done += 1
    s.failed += r["status"] != "ok"
    s.results[e.path] = (key, r)
