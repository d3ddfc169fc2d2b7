"""Fleet benchmark: ``fleet analyze`` on a LocalCluster of 1 and 2 workers, scheduler overhead, worker memory.

    .venv/bin/python benchmarks/fleet.py --json PATH [--logs N] [--duration S] [--quick]

Logs: a simulated fleet (``gateway.fleet.simfleet``, constant speed, four wheels, both sensors,
VEHICLE_REF: about 2,900 frames/s), ``--logs`` logs of ``--duration`` seconds (default 8 x 10 s).

Measured in the same run:

bare              ``gateway.fleet.tasks.analyze_task`` (analyze + the counters' replay_log) in this process,
                  one log after the other: the single-log cost without Dask.
workers_N         ``gateway.fleet.jobs.fleet_analyze`` on a fresh LocalCluster of N worker processes (one
                  thread each), the workers warmed by one log first (imports, numba's cache), then every
                  log into a fresh output directory: wall clock, logs/s, frames/s; efficiency =
                  rate(N) / (N x rate(1)).
overhead          ``SUBMIT_N`` empty tasks through ``Client.submit`` / ``as_completed`` on the 2-worker cluster:
                  wall clock per task (what the scheduler and the round trip add to every log).
memory            resident set (psutil) of each worker after the logs, and its peak (the worker's own
                  memory monitor sample maximum is not kept by Dask, so: the RSS after the run, and the
                  process's ``ru_maxrss``, and ``peak_rss_mb``: VmHWM since it was reset just before the logs -
                  ``ru_maxrss`` of a forked worker carries its parent's peak); for ``bare`` the same of this
                  process, and its CPU seconds per log.
                  A worker's memory on a 10-minute log: ``--logs 2 --duration 600``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

SUBMIT_N = 300


def _noop(i):
    return i


def _reset_peak():
    """Start this process's peak RSS (VmHWM) afresh (Linux: ``/proc/self/clear_refs``): a worker forked from a
    parent that had just simulated the fleet would otherwise report the parent's peak."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _memory():
    import resource

    import psutil
    out = {"rss_mb": psutil.Process().memory_info().rss / 2**20,
           "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):       # the peak since _reset_peak
                    out["peak_rss_mb"] = int(line.split()[1]) / 1024
    except OSError:
        pass
    return out


def _frames(logs) -> int:
    from gateway.analysis.io import read_frames
    return sum(sum(len(f) for f in read_frames(p).values()) for p in logs)


def _bare(logs, frames) -> dict:
    from gateway.fleet.tasks import analyze_task, gateway_version
    analyze_task(logs[0], set(), gateway_version())          # imports and numba's cache, as the workers
    _reset_peak()
    t0, c0 = time.perf_counter(), time.process_time()
    notes = set()
    per_log = []
    for p in logs:
        c1 = time.process_time()
        r = analyze_task(p, set(), gateway_version())
        per_log.append(time.process_time() - c1)
        assert r["status"] == "ok", r.get("error")
        if r.get("counters_error"):
            notes.add(r["counters_error"].splitlines()[0])
    el, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"seconds": el, "cpu_s": cpu, "cpu_s_per_log": per_log, "logs_per_s": len(logs) / el,
            "frames_per_s": frames / el, "frames": frames, "counters_errors": sorted(notes), "memory": _memory()}


def _cluster_run(n, entries, warm, tmp, frames) -> dict:
    from distributed import Client, LocalCluster, as_completed

    from gateway.fleet.jobs import fleet_analyze
    from gateway.fleet.tasks import analyze_task, gateway_version
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, silence_logs=40)
    client = Client(cluster)
    start_s = time.perf_counter() - t0
    try:
        # every worker analyses the warm-up log once (imports, numba cache) before the clock starts
        for w in client.scheduler_info()["workers"]:
            client.submit(analyze_task, warm, set(), gateway_version(), workers=[w], pure=False).result()
        client.run(_reset_peak)
        t1 = time.perf_counter()
        summary, _ = fleet_analyze(entries, Path(tmp) / f"out{n}", scheduler=cluster.scheduler_address,
                                   plots=False, echo=lambda m: None)
        el = time.perf_counter() - t1
        assert summary.done == len(entries) and summary.failed == 0
        out = {"workers": n, "cluster_start_s": start_s, "seconds": el, "logs_per_s": len(entries) / el,
               "frames_per_s": frames / el, "frames": frames,
               "memory": list(client.run(_memory).values())}
        if n >= 2:
            t2 = time.perf_counter()
            futs = [client.submit(_noop, i, pure=False) for i in range(SUBMIT_N)]
            for _ in as_completed(futs):
                pass
            out["overhead_ms_per_task"] = (time.perf_counter() - t2) / SUBMIT_N * 1e3
        return out
    finally:
        client.close()
        cluster.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="write the figures here")
    ap.add_argument("--logs", type=int, default=8)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per log")
    ap.add_argument("--quick", action="store_true", help="4 logs of 3 s")
    a = ap.parse_args(argv)
    if a.quick:
        a.logs, a.duration = 4, 3.0
    from gateway.fleet.inventory import from_layout
    from gateway.fleet.simfleet import make_fleet
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        days = max(1, a.logs // 2)
        truth = make_fleet(Path(tmp) / "fleet", vehicles=("B1",), days=days, logs_per_day=2, duration=a.duration,
                           drift=None, tooth=None, corrupt=None, seed=11)
        logs = truth.logs[: a.logs]
        warm = make_fleet(Path(tmp) / "warm", vehicles=("W",), days=1, logs_per_day=1, duration=1.0,
                          drift=None, tooth=None, corrupt=None, seed=12).logs[0]
        entries = from_layout(logs)
        res = {"logs": len(logs), "duration_s": a.duration, "cores": os.cpu_count(),
               "load_average_start": os.getloadavg()}
        frames = _frames(logs)
        res["bare"] = _bare(logs, frames)
        res["workers_1"] = _cluster_run(1, entries, warm, tmp, frames)
        res["workers_2"] = _cluster_run(2, entries, warm, tmp, frames)
        res["efficiency_2"] = res["workers_2"]["logs_per_s"] / (2 * res["workers_1"]["logs_per_s"])
        res["fleet_overhead_per_log_s"] = 1 / res["workers_1"]["logs_per_s"] - 1 / res["bare"]["logs_per_s"]
        res["load_average_end"] = os.getloadavg()
    Path(a.json).write_text(json.dumps(res, indent=1))
    w1, w2 = res["workers_1"], res["workers_2"]
    print(f"{res['logs']} logs x {a.duration:g} s; bare {res['bare']['logs_per_s']:.3f} logs/s "
          f"({res['bare']['cpu_s'] / res['logs']:.1f} CPU s per log, peak RSS "
          f"{res['bare']['memory'].get('peak_rss_mb', res['bare']['memory']['max_rss_mb']):.0f} MB); "
          f"1 worker {w1['logs_per_s']:.3f} logs/s ({w1['frames_per_s']:.0f} frames/s); 2 workers "
          f"{w2['logs_per_s']:.3f} logs/s ({w2['frames_per_s']:.0f} frames/s), efficiency {res['efficiency_2']:.2f}; "
          f"scheduler {w2['overhead_ms_per_task']:.2f} ms/task; worker RSS "
          f"{max(m['rss_mb'] for m in w2['memory']):.0f} MB (peak during the logs "
          f"{max(m.get('peak_rss_mb', m['max_rss_mb']) for m in w1['memory'] + w2['memory']):.0f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
