"""Cost of the engine's compiled decode and encode stages, and what compiling them costs at start-up.

    .venv/bin/python benchmarks/engine_codec.py [--frames 100000] [--repeat 5]

* ns per ``decode_frame`` and per ``encode_*`` call, called from a njit loop (the way the engine calls
  them) over a synthetic full-load stream (four wheels, Sin-Cos at 500 frames/s, ENC at 200, VEHICLE_REF
  at 100); best of ``--repeat`` runs;
* first call in a fresh process: with an empty numba cache (compile) and again with the cache it left.

Every figure is [CPU time of the process, wall time]: on a shared machine the CPU time is the cost.
Prints one JSON object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gateway.codec import WHEELS, load_dbc  # noqa: E402
from gateway.engine import decode as D  # noqa: E402
from gateway.engine import encode as E  # noqa: E402
from gateway.engine._jit import njit  # noqa: E402


def full_load_stream(db, n: int):
    """n frames in arrival order with advancing counters and clocks, as columns."""
    rng = np.random.default_rng(1)
    sources = [(f"SINCOS_{w}", 0.002) for w in WHEELS] + [(f"ENC_{w}", 0.005) for w in WHEELS] + \
        [("VEHICLE_REF", 0.01)]
    per_second = sum(1 / p for _, p in sources)
    duration = n / per_second * 1.01
    events = sorted((k * p + j * 1e-5, name) for j, (name, p) in enumerate(sources)
                    for k in range(int(duration / p) + 1))[:n]
    count = {}
    data = np.zeros((n, 8), np.uint8)
    ts, ids = np.zeros(n), np.zeros(n, np.int64)
    for i, (t, name) in enumerate(events):
        m = db.get_message_by_name(name)
        k = count[name] = count.get(name, -1) + 1
        if name.startswith("SINCOS"):
            v = dict(Counter=(2 * k) % 256, Status=0, **{s: int(rng.integers(-2000, 2000))
                                                          for s in ("Sin0", "Cos0", "Sin1", "Cos1")})
        elif name.startswith("ENC"):
            frame_us = 5000 * k + 17
            v = dict(FrameTime=frame_us % (1 << 24), LastEdgeTime=(frame_us - 300) % (1 << 24),
                     EdgeCount=(40 * k) % 65536)
        else:
            v = dict(RefSpeed=2000, Counter=k % 16)
        data[i] = np.frombuffer(m.encode(v, scaling=False), np.uint8)
        ts[i], ids[i] = t, m.frame_id
    return ts, ids, np.zeros(n, np.int64), np.full(n, 8, np.int64), np.full(n, 8, np.int64), data


@njit
def decode_loop(ids, sig_i, sig_f, st_i, st_f, counts, ts, arb, flags, dlc, dlen, data, rec):
    kinds = 0
    for n in range(ts.shape[0]):
        kinds += D.decode_frame(ids, sig_i, sig_f, st_i, st_f, counts, ts[n], arb[n], flags[n], dlc[n], dlen[n],
                                data[n], rec)
    return kinds


@njit
def encode_loop(which, etab, es, n, row, model, faults):
    total = 0
    for k in range(n):
        x = (k % 1000) * 0.7 - 300.0                 # in range, out of range, both signs
        w = k & 3
        if which == 0:
            aid, q = E.encode_speed(etab, es, w, x, 0.3, k & 3, row)
            total += aid + q
        elif which == 1:
            total += E.encode_accel(etab, es, w, x * 10.0, k & 3, row)
        elif which == 2:
            total += E.encode_lock(etab, es, w, (k & 1) == 1, x * 0.5, x * 100.0, row)
        elif which == 3:
            model[0] = x * 0.01
            total += E.encode_diag(etab, es, w, model, k & 15, k & 3, row)
        else:
            total += E.encode_status(etab, es, k * 0.01, faults, k, k & 255, 3, x * 0.2, False, False, row)
        total += row[0]
    return total


def best_ns(fn, n, repeat):
    """Best of ``repeat`` runs, ns per call: (CPU time of this process, wall time); the machine is shared."""
    cpu = wall = float("inf")
    for _ in range(repeat):
        c0, w0 = time.process_time_ns(), time.perf_counter_ns()
        fn()
        cpu, wall = min(cpu, time.process_time_ns() - c0), min(wall, time.perf_counter_ns() - w0)
    return round(cpu / n, 1), round(wall / n, 1)


FIRST_CALL = """
import time
clock = lambda: (time.process_time(), time.perf_counter())
t0 = clock()
import numpy as np
from gateway.codec import load_dbc
from gateway.engine import decode as D, encode as E
db = load_dbc(); tab = D.build_decoder(db); st = D.new_state(4); et = E.build_encoder(db); es = E.new_state(et)
t1 = clock()
row = np.zeros(8, np.uint8); rec = np.zeros(D.REC_SIZE)
D.decode_frame(tab.ids, tab.sig_i, tab.sig_f, st.st_i, st.st_f, st.counts, 0.0, 0x80, 0, 8, 8, row, rec)
t2 = clock()
E.encode_speed(et, es, 0, 1.0, 0.3, 0, row); E.encode_accel(et, es, 0, 1.0, 0, row)
E.encode_lock(et, es, 0, False, 1.0, 0.0, row); E.encode_diag(et, es, 0, np.zeros(7), 0, 0, row)
E.encode_status(et, es, 1.0, np.zeros(4, np.int64), 1, 1, 1, 1.0, False, False, row)
t3 = clock()
print(*(b[k] - a[k] for a, b in ((t0, t1), (t1, t2), (t2, t3)) for k in (0, 1)))
"""


def first_call(cache_dir: str) -> dict:
    """Seconds (CPU, wall) of a fresh process: import + tables, the first decode_frame, the first encode_* calls."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", FIRST_CALL], cwd=ROOT, env=env, capture_output=True, text=True,
                         check=True)
    v = [round(float(x), 3) for x in out.stdout.split()]
    return {"import_and_tables_s": v[0:2], "decode_first_call_s": v[2:4], "encode_first_calls_s": v[4:6]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    db = load_dbc()
    cols = full_load_stream(db, a.frames)
    tab = D.build_decoder(db)
    rec = np.zeros(D.REC_SIZE)

    def run_decode():
        s = D.new_state(len(tab.wheels))
        run_decode.kinds = decode_loop(tab.ids, tab.sig_i, tab.sig_f, s.st_i, s.st_f, s.counts, *cols, rec)
        run_decode.counts = s.counts

    run_decode()                                        # compile / load outside the timing
    result = {"frames": a.frames, "decode_ns_per_frame": best_ns(run_decode, a.frames, a.repeat),
              "decode_accepted": int(run_decode.counts[D.C_ACCEPTED]),
              "decode_rejected": int(run_decode.counts[:D.C_ACCEPTED].sum())}
    et = E.build_encoder(db)
    row, model, faults = np.zeros(8, np.uint8), np.full(len(E.DIAG_FIELDS), 0.1), np.zeros(len(WHEELS), np.int64)
    for which, name in enumerate(("speed", "accel", "lock", "diag", "status")):
        es = E.new_state(et)
        encode_loop(which, et, es, 10, row, model, faults)
        result[f"encode_{name}_ns"] = best_ns(lambda: encode_loop(which, et, es, a.frames, row, model, faults),
                                              a.frames, a.repeat)
    with tempfile.TemporaryDirectory() as cache:
        result["cold_cache"] = first_call(cache)        # empty cache: everything compiles
        result["warm_cache"] = first_call(cache)        # the cache the cold start wrote
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
