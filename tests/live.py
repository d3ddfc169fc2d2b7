"""Helpers to run the simulated ECUs and the daemon as separate asyncio tasks on python-can's virtual bus."""
import asyncio
import os
import time
from dataclasses import dataclass, field

import can

from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.daemon import acceptance_filters, serve
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import send_frames_async, sensors_for


@dataclass
class LiveRun:
    scenario: object
    core: GatewayCore
    gateway_inputs: list = field(default_factory=list)   # what the daemon received, as it received it
    gateway_outputs: list = field(default_factory=list)  # what it sent
    monitor: list = field(default_factory=list)          # what an independent node on the bus saw
    wall_at_first_frame: float = 0.0
    t_first: float = 0.0
    exit_code: int = -1

    frames: list = field(default_factory=list)           # what the simulated ECUs sent, in order

    def _pacing(self):
        """(bus time at which the monitor saw each ECU frame, its simulator time): the real pacing,
        however late a loaded machine made the sender."""
        import numpy as np
        seen = np.array([m.timestamp for m in self.monitor if m.arbitration_id < 0x090])
        sim = np.array([f.timestamp for f in self.frames])[:len(seen)]
        return seen, sim

    def wall(self, sim_t):
        """Bus (wall-clock) time of a simulator instant."""
        import numpy as np
        seen, sim = self._pacing()
        return np.interp(sim_t, sim, seen)

    def sim_time(self, wall_t):
        """Simulator instant of a bus time."""
        import numpy as np
        seen, sim = self._pacing()
        return np.interp(wall_t, seen, sim)


async def run_live(scenario="lock", duration=None, config=None, seed=1, frames=None, effects=None, tail=0.1):
    cfg = config or GatewayConfig()
    sc = make_scenario(scenario, duration, radius=next(iter(cfg.wheels.values())).radius)
    frames = frames if frames is not None else generate_frames(sc, sensors_for(cfg, effects), seed=seed)
    channel = f"test-{os.getpid()}-{time.monotonic_ns()}"
    core = GatewayCore(cfg)
    core.warm_up()      # as `run` does before it opens the bus: a compile must not stall the live loop
    run = LiveRun(sc, core, t_first=frames[0].timestamp, frames=frames)
    ecu = can.Bus(interface="virtual", channel=channel)
    gw = can.Bus(interface="virtual", channel=channel, can_filters=acceptance_filters(core.db))
    mon = can.Bus(interface="virtual", channel=channel)
    loop = asyncio.get_running_loop()
    notifier = can.Notifier(mon, [run.monitor.append], loop=loop)

    def recorder(m):
        (run.gateway_outputs if m.is_rx is False else run.gateway_inputs).append(m)

    stop = asyncio.Event()
    daemon = asyncio.create_task(serve(core, gw, stop, recorder=recorder))
    await asyncio.sleep(0.05)
    run.wall_at_first_frame = time.time()
    await send_frames_async(ecu, frames)
    deadline = time.monotonic() + 30
    while core.stats.received < len(frames) and time.monotonic() < deadline:
        await asyncio.sleep(0.01)   # a loaded machine may leave the daemon behind: let it drain
    await asyncio.sleep(tail)
    stop.set()
    run.exit_code = await daemon
    deadline = time.monotonic() + 5     # the monitor's reader may still hold the daemon's last outputs
    while (sum(1 for m in run.monitor if m.arbitration_id >= 0x090) < len(run.gateway_outputs)
           and time.monotonic() < deadline):
        await asyncio.sleep(0.01)
    notifier.stop()
    for b in (ecu, gw, mon):
        b.shutdown()
    return run
