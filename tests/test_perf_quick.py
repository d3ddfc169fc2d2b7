"""Quick versions of benchmarks/offline.py and benchmarks/realtime.py: performance regressions caught by RATIO
against a baseline measured in the same test (never by absolute time: the machines running the suite are
shared and noisy). About 45 s in all."""
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import benchlogs  # noqa: E402

OFFLINE_SECONDS = 15.0      # ~43,000 frames
REALTIME_SECONDS = 4.0      # of traffic per daemon, after the 2 s warm-up

# Measured ratios (docs/performance.md) and the bounds asserted here, with room for noise:
FAST_VS_STREAMING_CPU = 5.0      # measured ~10x on this 15 s log (fixed costs), ~45x on 10 minutes
FAST_VS_STREAMING_WALL = 3.0
GATEWAY_VS_NAIVE_CPU = 2.5       # measured 1.5-1.8x: the full gateway (lock, diagnostics, status, fault
                                 # checks, two sensors) costs more than the naive Sin-Cos-only baseline


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory):
    from gateway.sim import write_log
    p = tmp_path_factory.mktemp("perf") / "drive.log"
    write_log(p, benchlogs.frames_for(OFFLINE_SECONDS, seed=3))
    return p


def test_fast_replay_is_many_times_the_streaming_replay(drive_log, tmp_path):
    from gateway.config import GatewayConfig
    from gateway.replay import replay_log
    cfg = GatewayConfig()
    replay_log(drive_log, tmp_path / "warm.log", cfg)            # imports, caches: not part of the measurement
    info = {}
    t0, c0 = time.perf_counter(), time.process_time()
    fast = replay_log(drive_log, tmp_path / "fast.log", cfg, info=info)
    fw, fc = time.perf_counter() - t0, time.process_time() - c0
    assert info["path"] == "fast", info.get("fallback_reason")
    t0, c0 = time.perf_counter(), time.process_time()
    stream = replay_log(drive_log, tmp_path / "stream.log", cfg, streaming=True)
    sw, sc = time.perf_counter() - t0, time.process_time() - c0
    assert fast == stream
    assert (tmp_path / "fast.log").read_bytes() == (tmp_path / "stream.log").read_bytes()
    print(f"fast {fc:.2f} s CPU / {fw:.2f} s wall, streaming {sc:.2f} / {sw:.2f}: x{sc / fc:.1f} CPU, x{sw / fw:.1f} wall")
    assert sc / fc >= FAST_VS_STREAMING_CPU
    assert sw / fw >= FAST_VS_STREAMING_WALL


def test_fast_reader_is_many_times_python_can(drive_log):
    import can
    from gateway.offline.candump import read_candump
    t0 = time.process_time()
    n = len(read_candump(drive_log))
    fast = time.process_time() - t0
    t0 = time.process_time()
    m = sum(1 for _ in can.LogReader(str(drive_log)))
    ref = time.process_time() - t0
    assert n == m
    assert ref / fast >= 5.0, (ref, fast)


def test_realtime_daemon_against_the_naive_baseline():
    import realtime
    out = realtime.run(seconds=REALTIME_SECONDS, log=lambda *a: None)
    g, n = out, out["baseline"]
    for r in (g, n):
        assert r["frames_lost"] == 0
        assert r["frames_in"] == r["frames_sent_by_ecu"]
        assert r["input_rate_hz"] > 2500          # really at full load (about 2,900 frames/s)
        assert r["frames_out"] > 700 * REALTIME_SECONDS
    assert g["cpu_fraction"] <= GATEWAY_VS_NAIVE_CPU * n["cpu_fraction"], (g["cpu_fraction"], n["cpu_fraction"])
    assert g["cpu_fraction_core"] <= 2 * GATEWAY_VS_NAIVE_CPU * n["cpu_fraction_core"]
    assert set(out["machine"]) >= {"cpu", "cores", "python", "loadavg_start", "loadavg_end"}


def test_naive_baseline_is_a_working_gateway():
    """The baseline must do the job it stands for: the paper's SG speed, 100 Hz outputs per wheel."""
    import numpy as np
    from gateway.config import GatewayConfig
    from gateway.outputs import decode_outputs
    from gateway.sim import generate_frames, make_scenario
    from gateway.sim.ecu import sensors_for
    from naive_gateway import NaiveGateway
    frames = generate_frames(make_scenario("constant", 1.0, speed=60.0), sensors_for(GatewayConfig()), seed=1)
    g = NaiveGateway()
    out = []
    for m in frames:
        out += g.on_time(m.timestamp)
        out += g.on_message(m)
    dec = decode_outputs(out)
    for w, c in dec.items():
        assert 95 <= len(c["t"]) <= 101
        ok = c["quality"] == 0
        err = c["speed"][ok] - 60.0
        assert ok.sum() > 90 and np.sqrt(np.mean(err ** 2)) < 0.6 and np.abs(err).max() < 2.0, w   # SG noise
