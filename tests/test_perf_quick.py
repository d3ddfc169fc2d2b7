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
WHOLE_VS_FRAME_BY_FRAME_CPU = 5.0   # the engine fed the whole log vs one frame per call (a daemon woken per
WHOLE_VS_FRAME_BY_FRAME_WALL = 3.0  # frame): the per-call cost of crossing into the compiled code
GATEWAY_VS_NAIVE_CPU = 2.5       # measured 1.5-1.8x: the full gateway (lock, diagnostics, status, fault
                                 # checks, two sensors) costs more than the naive Sin-Cos-only baseline


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory):
    from gateway.sim import write_log
    p = tmp_path_factory.mktemp("perf") / "drive.log"
    write_log(p, benchlogs.frames_for(OFFLINE_SECONDS, seed=3))
    return p


def test_replay_in_big_chunks_is_many_times_frame_by_frame(drive_log, tmp_path):
    """One engine, two feeds: the whole log in 65,536-frame chunks (replay) and one frame per call - the
    same outputs byte for byte, and the batch far cheaper per frame."""
    from gateway.config import GatewayConfig
    from gateway.replay import replay_log
    cfg = GatewayConfig()
    replay_log(drive_log, tmp_path / "warm.log", cfg)            # imports, kernels: not part of the measurement
    t0, c0 = time.perf_counter(), time.process_time()
    whole = replay_log(drive_log, tmp_path / "whole.log", cfg)
    fw, fc = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    single = replay_log(drive_log, tmp_path / "single.log", cfg, chunk=1)
    sw, sc = time.perf_counter() - t0, time.process_time() - c0
    assert whole == single
    assert (tmp_path / "whole.log").read_bytes() == (tmp_path / "single.log").read_bytes()
    print(f"whole {fc:.2f} s CPU / {fw:.2f} s wall, one frame per call {sc:.2f} / {sw:.2f}: x{sc / fc:.1f} CPU, "
          f"x{sw / fw:.1f} wall")
    assert sc / fc >= WHOLE_VS_FRAME_BY_FRAME_CPU
    assert sw / fw >= WHOLE_VS_FRAME_BY_FRAME_WALL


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
