"""Wake-up latency of a bare asyncio loop on this machine: the floor under the daemon's tick latency.

    .venv/bin/python benchmarks/wakeup.py [--wakes 1500] [--json PATH]

The daemon wakes at each 10 ms output tick on a timerfd (``gateway.timerfd``) registered with its asyncio
loop. This loop does nothing else: it arms the timer for the next tick, waits, and records how late the
Python code ran after the instant asked for (``time.time()`` after the wake-up minus the armed instant).
Two ways the daemon could be woken, measured alternately: the coroutine awaiting a future that the timer's
reader callback completes (how ``gateway.daemon.Wakeup`` works) and the reader callback itself doing the
tick's work. No frames, no engine: whatever latency is measured here, every output of the daemon pays on
top of its processing.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gateway.timerfd import realtime_timer  # noqa: E402

PERIOD = 0.010   # s: the output cadence


async def _coroutine(n: int) -> np.ndarray:
    loop = asyncio.get_running_loop()
    timer, late, fut = realtime_timer(), [], [None]

    def expired():
        timer.clear()
        if fut[0] is not None and not fut[0].done():
            fut[0].set_result(None)

    loop.add_reader(timer.fileno(), expired)
    at = time.time()
    for _ in range(n):
        at += PERIOD
        fut[0] = loop.create_future()
        timer.arm(at)
        await fut[0]
        late.append(time.time() - at)
    loop.remove_reader(timer.fileno())
    timer.close()
    return np.array(late)


async def _callback(n: int) -> np.ndarray:
    loop = asyncio.get_running_loop()
    timer, late, done = realtime_timer(), [], loop.create_future()
    at = [time.time() + PERIOD]

    def expired():
        timer.clear()
        late.append(time.time() - at[0])
        if len(late) >= n:
            done.set_result(None)
            return
        at[0] += PERIOD
        timer.arm(at[0])

    timer.arm(at[0])
    loop.add_reader(timer.fileno(), expired)
    await done
    loop.remove_reader(timer.fileno())
    timer.close()
    return np.array(late)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wakes", type=int, default=1500, help="wake-ups per variant and repetition (10 ms apart)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    if realtime_timer() is None:
        print("no timerfd on this system", file=sys.stderr)
        return 2
    rows = []
    for rep in range(a.repeat):
        for name, variant in (("coroutine", _coroutine), ("callback", _callback)):
            ms = asyncio.run(variant(a.wakes)) * 1e3
            p50, p90, p99 = np.percentile(ms, [50, 90, 99])
            rows.append({"variant": name, "repeat": rep, "p50_ms": p50, "p90_ms": p90, "p99_ms": p99,
                         "max_ms": float(ms.max()), "wakes": len(ms)})
            print(f"{name:9s} wake-up late by p50 {p50:.3f} p90 {p90:.3f} p99 {p99:.3f} max {ms.max():.2f} ms",
                  flush=True)
    if a.json:
        import os
        a.json.write_text(json.dumps({"rows": rows, "loadavg": os.getloadavg(), "period_s": PERIOD}, indent=2))
        print(f"-> {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
