"""``--record`` on a file system that fills up (issue 22): a small tmpfs mounted by the test (root), filled
while the daemon records. The gateway keeps estimating and sending, says the recording is failing in
GATEWAY_STATUS.RecordingFailing and in the log, resumes when space returns, and every file it leaves reads
as whole candump lines.

The daemon is ``serve`` with the ``run`` command's Recorder, on python-can's virtual bus with its acceptance
filters, simulated ECUs and a monitoring node (``tests/live.py``'s pattern)."""
import asyncio
import logging
import os
import re
import subprocess
import time

import can
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.config import GatewayConfig
from gateway.core import GatewayCore
from gateway.daemon import acceptance_filters, serve
from gateway.record import Recorder
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import send_frames_async, sensors_for

DB = load_dbc()
STATUS = DB.get_message_by_name("GATEWAY_STATUS")
SPEED = {DB.get_message_by_name(f"WHEEL_SPEED_{w}").frame_id: w for w in ("FL", "FR", "RL", "RR")}
LINE = re.compile(r"^\(\d+\.\d{6}\) \S+ [0-9A-F]{3,8}#[0-9A-F]*( [RT])?$")


@pytest.fixture
def small_fs(tmp_path):
    mnt = tmp_path / "rec"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mnt)]).returncode:
        pytest.skip("cannot mount a tmpfs here (not root?)")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)])


def fill(path):
    with open(path, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass


def test_a_full_disk_under_record_is_flagged_survived_and_resumed(small_fs, caplog):
    caplog.set_level(logging.INFO, logger="gateway")

    async def main():
        cfg = GatewayConfig()
        frames = generate_frames(make_scenario("constant", 5.0, speed=60.0), sensors_for(cfg), seed=4)
        channel = f"full-{os.getpid()}-{time.monotonic_ns()}"
        core = GatewayCore(cfg)
        core.warm_up()
        recorder = Recorder(small_fs, "can0")
        gw = can.Bus(interface="virtual", channel=channel, can_filters=acceptance_filters(core.db))
        ecu = can.Bus(interface="virtual", channel=channel)
        mon = can.Bus(interface="virtual", channel=channel)
        seen = []
        notifier = can.Notifier(mon, [seen.append], loop=asyncio.get_running_loop())
        stop = asyncio.Event()
        daemon = asyncio.create_task(serve(core, gw, stop, recorder=recorder))
        await asyncio.sleep(0.05)
        marks = {}

        async def disk():
            await asyncio.sleep(1.2)
            marks["full"] = time.time()
            await asyncio.to_thread(fill, small_fs / "filler")
            await asyncio.sleep(1.5)
            (small_fs / "filler").unlink()
            marks["room"] = time.time()

        await asyncio.gather(send_frames_async(ecu, frames), disk())
        await asyncio.sleep(0.3)
        stop.set()
        code = await daemon
        recorder.close()
        await asyncio.sleep(0.1)
        notifier.stop()
        for b in (gw, ecu, mon):
            b.shutdown()
        return core, recorder, code, seen, marks

    core, recorder, code, seen, marks = asyncio.run(main())
    assert code == 0
    st = [(m.timestamp, STATUS.decode(bytes(m.data), decode_choices=False)) for m in seen
          if m.arbitration_id == STATUS.frame_id]
    flags = [d["RecordingFailing"] for _, d in st]
    assert flags[0] == 0 and 1 in flags and flags[-1] == 0, flags       # flagged, then resumed
    failing_t = [t for t, d in st if d["RecordingFailing"]]
    assert marks["full"] <= failing_t[0] <= marks["room"] + 1.1
    # it kept estimating and sending: every wheel's speed at 100 Hz through the whole run, valid
    for aid, w in SPEED.items():
        t = np.array([m.timestamp for m in seen if m.arbitration_id == aid])
        full = (t > marks["full"]) & (t < marks["room"])
        assert full.sum() >= 0.8 * 100 * (marks["room"] - marks["full"]), w
        d = [DB.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in seen
             if m.arbitration_id == aid and marks["full"] < m.timestamp < marks["room"]]
        # estimating: the true 60 rad/s, valid or (a loaded machine's late frames: STALE_INPUT) degraded
        ok = np.array([x["Quality"] <= 1 and abs(x["Speed"] - 60) < 2 for x in d])
        before = np.array([x["Quality"] <= 1 and abs(x["Speed"] - 60) < 2 for x in
                           (DB.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in seen
                            if m.arbitration_id == aid and marks["full"] - 1.0 < m.timestamp < marks["full"])])
        # as well as before the disk filled (on a loaded machine late frames degrade some in both)
        assert ok.mean() >= min(0.95, before.mean() - 0.1), (w, ok.mean(), before.mean())
    # said in the log, once each way; the counts
    text = [r.getMessage() for r in caplog.records]
    assert sum("recording failing" in m for m in text) == recorder.failures == 1, text
    assert sum("recording resumed" in m for m in text) == 1
    assert recorder.dropped > 0 and recorder.frames > 0
    # every file left is readable, whole lines, and the record went on after the disk had room again
    files = sorted(p for p in small_fs.glob("can0*.log"))
    assert len(files) >= 2
    total, last = 0, 0.0
    for f in files:
        lines = f.read_text().splitlines()
        assert all(LINE.match(ln) for ln in lines), f
        msgs = list(can.LogReader(str(f)))
        total += len(msgs)
        if msgs:
            last = max(last, msgs[-1].timestamp)
    assert total == recorder.frames
    assert last > marks["room"]
