"""The fleet engine on dask.distributed: one task per log, results stored as they finish, resumable.

Without a scheduler address (``--scheduler``, else Dask's ``scheduler-address`` config: ``DASK_SCHEDULER_ADDRESS``)
a ``LocalCluster`` of worker processes (one thread each by default: the single-log functions are CPU-bound Python
and numpy) runs on this machine, listening on localhost only unless told otherwise; with one, the running cluster
is used (``tls://`` with Dask's security settings, ``distributed.comm.tls.*``) and every worker must be able to
open the log paths (shared filesystem, or URLs fsspec opens). A worker that dies has its
tasks rerun by the scheduler (``distributed.scheduler.allowed-failures`` times, default 3); a log that kills
workers that often comes back as ``KilledWorker`` and is reported, not stored, so the next run tries again.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import warnings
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


LOCAL_OPTIONS = ("workers", "threads_per_worker", "memory_limit", "listen")


def scheduler_address(scheduler: str | None = None) -> tuple[str | None, str]:
    """The running scheduler to use and where its address came from: ``--scheduler``, else Dask's own
    ``scheduler-address`` setting (the environment variable ``DASK_SCHEDULER_ADDRESS`` or a Dask config file)."""
    if scheduler:
        return scheduler, "--scheduler"
    import dask
    address = dask.config.get("scheduler-address", None)
    return (str(address), "DASK_SCHEDULER_ADDRESS (Dask's scheduler-address)") if address else (None, "")


def _option(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_memory_limit(value: str) -> str:
    """``--memory-limit`` as ``LocalCluster`` takes it: bytes per worker (``4GiB``), a fraction of this machine's
    memory (``0.25``), ``auto`` (the memory split between the workers) or ``0`` (no limit)."""
    from dask.utils import parse_bytes
    v = str(value).strip()
    try:
        if v.lower() == "auto":
            return "auto"
        try:
            x = float(v)
        except ValueError:
            x = float(parse_bytes(v))
        if x < 0:
            raise ValueError(v)
        return v
    except ValueError:
        raise FleetError(f"--memory-limit {value}: expected bytes per worker (4GiB, 500MB), a fraction of this "
                         f"machine's memory (0.25), auto or 0 (no limit)") from None


def cluster_options(scheduler=None, **local) -> dict:
    """The cluster a fleet command runs on, checked before any work: ``{"scheduler": address}``, or the local
    cluster's settings (``LOCAL_OPTIONS``, None for the default) when no scheduler address is given or configured."""
    given = {k: v for k, v in local.items() if v is not None}
    unknown = set(given) - set(LOCAL_OPTIONS)
    if unknown:
        raise TypeError(f"unknown cluster options {sorted(unknown)}")
    address, source = scheduler_address(scheduler)
    if address and given:
        opt = _option(next(k for k in LOCAL_OPTIONS if k in given))
        raise FleetError(f"give --scheduler ADDRESS or {opt}, not both: {opt} is for a local cluster" if scheduler else
                         f"{source} is set ({address}) and {opt} is for a local cluster: unset it or drop {opt}, "
                         f"not both")
    if "memory_limit" in given:
        given["memory_limit"] = check_memory_limit(given["memory_limit"])
    if ":" in given.get("listen", ""):
        raise FleetError(f"--listen {given['listen']}: give a host name or an IPv4 address (0.0.0.0: every "
                         f"interface)")
    return {"scheduler": address, "source": source} if address else given


def _tls_check(address: str, source: str) -> None:
    """A ``tls://`` scheduler needs Dask's TLS settings (CA, client certificate and key): without them, or with
    files that do not load, say so in one line instead of distributed's TypeError deep in its connector."""
    if not address.startswith("tls://"):
        return
    import ssl

    from distributed import Security
    sec = Security()
    if not (sec.tls_ca_file and sec.tls_client_cert):
        raise FleetError(f"{source} {address}: TLS needs Dask's security settings distributed.comm.tls.ca-file, "
                         f".client.cert and .client.key (e.g. DASK_DISTRIBUTED__COMM__TLS__CA_FILE=ca.pem, "
                         f"..._CLIENT__CERT, ..._CLIENT__KEY; docs/fleet.md)")
    try:
        sec.get_connection_args("client")
    except (OSError, ssl.SSLError, ValueError) as exc:
        raise FleetError(f"{source} {address}: Dask's TLS settings do not load: {exc}") from None


@contextlib.contextmanager
def _sigint_blocked():
    """SIGINT blocked in this thread while the local cluster starts: the threads that start now (the cluster's
    event loop and the nannies' process watchers) inherit the mask, and so do the worker processes they spawn,
    then and on every restart. A terminal's Ctrl-C goes to the whole process group; this way only this process
    gets it (once unblocked here, a pending one is raised), and it stops the workers itself - no
    ``KeyboardInterrupt`` traceback from each worker."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    # multiprocessing's resource tracker, launched on first use (the nannies' queues), unblocks SIGINT in the
    # thread that launches it: launch it here first
    from multiprocessing import resource_tracker
    resource_tracker.ensure_running()
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None, threads_per_worker: int | None = None,
                memory_limit: str | None = None, listen: str | None = None, source: str = "--scheduler"):
    """A Client on the given scheduler, or on a LocalCluster of ``workers`` processes (default: the cores over
    ``threads_per_worker``, default 1) with ``memory_limit`` each (default ``auto``), whose scheduler, workers and
    dashboard (port 8787, else a free one) listen on ``listen`` (default 127.0.0.1: this machine only)."""
    from distributed import Client, LocalCluster
    if scheduler:
        _tls_check(scheduler, source)
        try:
            client = Client(scheduler, timeout="15s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise FleetError(f"{source} {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    threads = threads_per_worker or 1
    n = workers or max(1, (os.cpu_count() or 1) // threads)
    host = listen or "127.0.0.1"
    logging.getLogger("distributed").setLevel(logging.ERROR)   # its shutdown chatter would bury the summary
    # the dashboard link is printed, with the port it got
    warnings.filterwarnings("ignore", message=r"Port \d+ is already in use", category=UserWarning)
    cluster = None
    try:
        with _sigint_blocked():
            cluster = LocalCluster(n_workers=n, threads_per_worker=threads, processes=True, host=host,
                                   dashboard_address=f"{host}:8787", memory_limit=memory_limit or "auto",
                                   silence_logs=logging.ERROR)
        client = Client(cluster)
    except BaseException as exc:       # a Ctrl-C while it started is raised here, once SIGINT is unblocked
        if cluster is not None:
            cluster.close()
        # an address it cannot listen on (distributed wraps the OSError in a RuntimeError)
        cause = exc if isinstance(exc, OSError) else exc.__cause__ if isinstance(exc, RuntimeError) else None
        if isinstance(cause, OSError):
            raise FleetError(f"{'--listen ' + host if listen else 'the local cluster on ' + host}: cannot listen "
                             f"there ({cause.strerror or cause})") from None
        raise
    try:
        yield client
    finally:
        client.close()
        cluster.close()


def _describe(client) -> str:
    """``2 workers, 1 thread each, memory limit 3.8 GiB each`` from what the scheduler knows of its workers."""
    from dask.utils import format_bytes
    ws = list(client.scheduler_info().get("workers", {}).values())
    threads = {w.get("nthreads") for w in ws}
    mem = {w.get("memory_limit") for w in ws}
    text = f"{len(ws)} worker{'s' if len(ws) != 1 else ''}"
    if len(threads) == 1:
        t = threads.pop()
        text += f", {t} thread{'s' if t != 1 else ''} each"
    else:
        text += f", {sum(w.get('nthreads') or 0 for w in ws)} threads"
    if len(mem) == 1:
        m = mem.pop()
        text += f", memory limit {format_bytes(m)} each" if m else ", no memory limit"
    return text


class Progress:
    """One status line: done / failed / remaining, rate and ETA; redrawn in place on a terminal, else at
    most every 5 s."""

    def __init__(self, summary: RunSummary, stream=None):
        self.s, self.stream = summary, stream or sys.stderr
        self.t0 = time.monotonic()
        self.tty = self.stream.isatty()
        self.last = 0.0
        self.shown = None          # the counts of the last line written

    def counts(self) -> tuple:
        s = self.s
        return s.done, s.skipped, s.failed, len(s.lost), s.total

    def line(self) -> str:
        s = self.s
        el = time.monotonic() - self.t0
        rate = s.done / el if el > 0 else 0.0
        left = s.remaining - len(s.lost)
        eta = f"{left / rate:.0f} s" if rate > 0 else "-"
        return (f"[fleet] {s.done + s.skipped}/{s.total} done ({s.skipped} from earlier runs), {s.failed} failed, "
                f"{len(s.lost)} lost, {left} remaining, {rate:.2f} logs/s, ETA {eta}")

    def update(self, final: bool = False) -> None:
        """Redraw (terminal) or write the line; the final one once: not again when the last line written
        already showed these counts."""
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.line() + ("\n" if final else ""))
            self.stream.flush()
        elif (final and self.counts() != self.shown) or (not final and now - self.last >= 5.0):
            self.stream.write(self.line() + "\n")
            self.stream.flush()
            self.last, self.shown = now, self.counts()


def run(entries: list[LogEntry], store: ResultStore, submit, key_of, scheduler=None, workers=None,
        echo=None, cluster=None) -> RunSummary:
    """Run ``submit(client, entry, skip_shas) -> Future`` for every entry not finished yet.

    ``key_of(sha, vehicle)`` names a log's result (content hash + gateway version [+ settings]); a result is stored by
    this process as soon as its task returns. Ctrl-C cancels what is pending and returns (``interrupted``):
    everything stored stays valid and the same command resumes. ``cluster``: ``cluster_options(...)``'s answer
    (``scheduler``/``workers`` are the short form of it)."""
    cluster = dict(cluster) if cluster is not None else cluster_options(scheduler, workers=workers)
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
    futures: dict = {}
    try:
        with dask_client(**cluster) as client:
            s.dashboard = client.dashboard_link if _has_dashboard(client) else None
            echo(f"[fleet] {len(todo)} logs to do on {client.scheduler.address} ({_describe(client)}); dashboard: "
                 f"{s.dashboard or 'none (install bokeh >= 3.1 for it)'}")
            try:
                for e, skip in todo:
                    futures[submit(client, e, skip)] = e
                for fut in as_completed(list(futures)):
                    e = futures.pop(fut)
                    _collect(fut, e, store, key_of, s)
                    progress.update()
            except KeyboardInterrupt:
                s.interrupted = True
                client.cancel(list(futures))
            progress.update(final=True)
    except KeyboardInterrupt:          # while the cluster started or stopped
        s.interrupted = True
    if s.interrupted:
        echo(f"[fleet] interrupted: {s.done} logs finished in this run are stored; "
             f"{s.remaining - len(s.lost)} not finished; run the same command again to resume")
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
        s.results[e.path] = (f"unreadable-{safe(e.path)[-40:]}", {**r, "vehicle": e.vehicle,
                                                                   "recorded_at": e.recorded_at, "extra": e.extra})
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
