"""Soak: the daemon on the virtual bus at full four-wheel load (about 2,900 frames/s: both sensors on
four wheels plus VEHICLE_REF) with faults injected at random, for SOAK_SECONDS (default 60; the benchmark
runs longer). No growth in memory, no lost frames, all counters consistent, outputs always in range."""
import asyncio
import math
import os
import threading
import time

import can
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.daemon import acceptance_filters, serve
from gateway.sim import faults as inject
from gateway.sim import generate_frames, make_scenario, send_frames
from gateway.sim.ecu import sensors_for

SECONDS = float(os.environ.get("SOAK_SECONDS", "60"))
DB = load_dbc()
OUT = {m.frame_id: m for m in DB.messages if m.senders == ["GATEWAY"]}


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def faulty_frames(seconds, seed=11):
    cfg = GatewayConfig()
    frames = generate_frames(make_scenario("constant", seconds, speed=80.0), sensors_for(cfg), seed=seed)
    rng = np.random.default_rng(seed)
    injected = {"duplicate": 0, "babble": 0}
    t = 3.0
    while t < seconds - 2.0:
        w = str(rng.choice(["FL", "FR", "RL", "RR"]))
        kind = int(rng.integers(0, 6))
        t1 = t + float(rng.uniform(0.05, 0.5))
        if kind == 0:
            frames = inject.scale_sincos(frames, w, t, t1, 0.05)
        elif kind == 1:
            frames = inject.drop(frames, f"SINCOS_{w}", t, t1, every=7)
        elif kind == 2:
            frames = inject.scale_sincos(frames, w, t, t1, 1.25)
        elif kind == 3:
            before = len(frames)
            frames = inject.duplicate(frames, f"ENC_{w}", t, t1)
            injected["duplicate"] += len(frames) - before
        elif kind == 4:
            before = len(frames)
            frames = inject.babble(frames, t, t + 0.2, rate=2000, seed=int(t * 10))
            injected["babble"] += len(frames) - before
        else:
            frames = inject.set_status(frames, w, t, t1, 0x02)
        t = t1 + float(rng.uniform(0.5, 3.0))
    return cfg, frames, injected


@pytest.mark.slow
async def test_soak_full_load_with_random_faults():
    cfg, frames, injected = faulty_frames(SECONDS)
    channel = f"soak-{os.getpid()}"
    core = GatewayCore(cfg)
    ecu = can.Bus(interface="virtual", channel=channel)
    gw = can.Bus(interface="virtual", channel=channel, can_filters=acceptance_filters(core.db))
    mon = can.Bus(interface="virtual", channel=channel)
    bad, n_out = [], [0]

    def monitor(m):
        spec = OUT.get(m.arbitration_id)
        if spec is None:
            return
        n_out[0] += 1
        for name, v in spec.decode(bytes(m.data), decode_choices=False).items():
            sig = spec.get_signal_by_name(name)
            if not (math.isfinite(v) and sig.minimum - 1.01 * sig.scale <= v <= sig.maximum + 1.01 * sig.scale):
                bad.append((spec.name, name, v))

    loop = asyncio.get_running_loop()
    notifier = can.Notifier(mon, [monitor], loop=loop)
    stop = asyncio.Event()
    daemon = asyncio.create_task(serve(core, gw, stop))
    memory = []
    sender = threading.Thread(target=send_frames, args=(ecu, frames), daemon=True)
    start = time.monotonic()
    sender.start()
    while sender.is_alive():
        await asyncio.sleep(1.0)
        # python-can's virtual bus queues every frame on every other handle of the channel: the ECUs' handle
        # is never read, so the gateway's outputs (~900/s) would pile up there and read as a leak
        while ecu.recv(timeout=0) is not None:
            pass
        memory.append((time.monotonic() - start, rss_mb()))
    deadline = time.monotonic() + 30
    while core.stats.received < len(frames) and time.monotonic() < deadline:
        await asyncio.sleep(0.1)    # let the daemon drain what the ECUs sent
    await asyncio.sleep(0.2)
    stop.set()
    assert await daemon == 0
    # the daemon's last batch may still be on its way to the monitor's listener: let it arrive
    sent = sum(core.counters()["sent"].values())
    deadline = time.monotonic() + 5
    while n_out[0] < sent and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    notifier.stop()
    for b in (ecu, gw, mon):
        b.shutdown()
    c = core.counters()
    elapsed = time.monotonic() - start
    print(f"\nsoak: {elapsed:.0f} s, {c['received']} frames in ({c['received'] / elapsed:.0f}/s), "
          f"{n_out[0]} out, rejected {c['rejected']}, faults raised "
          f"{ {w: v['faults_raised'] for w, v in c['wheels'].items()} }, memory {memory[2][1]:.1f} -> "
          f"{memory[-1][1]:.1f} MB")
    assert c["received"] == len(frames)                                  # nothing lost on the way in
    assert c["received"] == c["accepted"] + c["ignored"] + sum(c["rejected"].values())
    assert c["rejected"].get("duplicate", 0) == injected["duplicate"]
    assert c["rejected"].get("unknown_input_id", 0) == injected["babble"]
    assert n_out[0] == sum(c["sent"].values())                           # everything sent was seen
    assert not bad, bad[:5]
    assert c["received"] / elapsed > 2000                                # it really was full load
    # memory: after warm-up, no growth beyond noise (compare first and last quarter)
    rss = np.array([m for t, m in memory if t > 5.0])
    q = max(1, len(rss) // 4)
    assert np.median(rss[-q:]) - np.median(rss[:q]) < 8.0, memory
