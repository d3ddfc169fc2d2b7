"""HIL-style tests on a real kernel vcan: simulated ECUs, the gateway and an independent logger, each in
its own process, as on a rig.

One gateway process serves the phases of this module in order (starting a Python process costs tens of
seconds inside the software-emulated VM): ECUs -> vcan -> gateway -> vcan -> ``candump -L``; the same
frames injected with ``canplayer``; a flood of foreign and error frames; a burst larger than the default
socket buffer while the gateway is stopped; and last the interface going down. Assertions are on
throughput and correctness, never on wall-clock pacing: inside the VM the gateway lags behind real time,
which its receive buffer and kernel timestamps make harmless.
"""
from __future__ import annotations

import os
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.config import GatewayConfig, WheelSpec
from gateway.outputs import after_input_silence, decode_outputs, sensor_streams, tick_instants
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

pytestmark = pytest.mark.vcan

CLI = str(Path(sys.executable).parent / "can-gateway")
DB = load_dbc()
WHEELS = ("FL",)                            # one wheel keeps the emulated CPU within reach
WHEEL_ARGS = [a for w in WHEELS for a in ("--wheel", w)]
SEED = 21
ID = {m.name: m.frame_id for m in DB.messages}


def candump_frames(path: Path) -> list[can.Message]:
    return list(can.LogReader(str(path))) if path.exists() else []


def wait_for(predicate, timeout, step=0.2):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


class Rig:
    """candump + the gateway process on the vcan, recording everything."""

    def __init__(self, channel: str, tmp: Path):
        self.channel = channel
        self.tmp = tmp
        self.dump = tmp / "candump.log"
        # -r: a 16 MiB receive buffer, so that the logger itself never drops on a busy emulated CPU
        self.candump = subprocess.Popen(["candump", "-L", "-r", "16777216", channel], stdout=open(self.dump, "w"),
                                        stderr=subprocess.DEVNULL)
        self.gw_log = open(tmp / "gateway.err", "w")
        self.gateway = subprocess.Popen([CLI, "-v", "run", "--interface", "socketcan", "--channel", channel,
                                         *WHEEL_ARGS, "--record", str(tmp / "record")],
                                        stdout=subprocess.DEVNULL, stderr=self.gw_log)
        # up when its first output (sent from start-up on) reaches the independent logger
        assert wait_for(lambda: any(m.arbitration_id == ID["GATEWAY_STATUS"] for m in candump_frames(self.dump)),
                        240), "gateway did not come up"
        self._last_quiesce = time.time()

    def frames(self):
        return candump_frames(self.dump)

    def log_text(self) -> str:
        self.gw_log.flush()
        return (self.tmp / "gateway.err").read_text()

    def quiesce(self, since=None, timeout=240, frames=None):
        """Wait until the gateway has worked off its backlog: after the phase began (``since``, default: the
        last call) its status reported frames received, and then two seconds with none. ``frames``: where
        to read its status (default: the rig's logger)."""
        since = self._last_quiesce if since is None else since
        frames = frames or self.frames

        def idle():
            st = [DB.decode_message(m.arbitration_id, m.data)["FramesReceived"] for m in frames()
                  if m.arbitration_id == ID["GATEWAY_STATUS"] and m.timestamp >= since]
            busy = [i for i, n in enumerate(st) if n > 0]
            return bool(busy) and len(st) - busy[-1] > 2
        assert wait_for(idle, timeout, step=0.5), "gateway never went idle"
        self._last_quiesce = time.time()

    def close(self):
        for p in (self.gateway, self.candump):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in (self.gateway, self.candump):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
        self.gw_log.close()


@pytest.fixture(scope="module")
def rig(vcan_channel, tmp_path_factory):
    import shutil
    if shutil.which("candump") is None:
        pytest.skip("candump not found (install Debian's can-utils; tools/setup-vcan-vm does)")
    r = Rig(vcan_channel, tmp_path_factory.mktemp("rig"))
    yield r
    r.close()


def config():
    return GatewayConfig(wheels={w: WheelSpec(w) for w in WHEELS})


def record_frames(rig, since):
    """The gateway's own --record: inputs with their kernel timestamps, outputs stamped with the arrival
    time of the input frame that produced them (the data's time, however late the emulated CPU sent it)."""
    return [m for f in sorted((rig.tmp / "record").glob("*.log")) for m in can.LogReader(str(f))
            if m.timestamp >= since]


def softnet_drops() -> int:
    """Frames the kernel dropped from its per-CPU receive backlogs (all receivers, all interfaces)."""
    try:
        return sum(int(line.split()[1], 16) for line in Path("/proc/net/softnet_stat").read_text().splitlines())
    except (OSError, IndexError, ValueError):
        return 0


def late_windows(rec, grace=0.05):
    """From the gateway's record (in its processing order): each input that arrived after outputs stamped
    later than it had gone out (the quiet-bus timer spoke for a tick before this frame reached the socket).
    Returns (arrival, newest output stamp) pairs: the ticks between them went out without that frame."""
    windows, newest = [], float("-inf")
    for m in rec:
        if m.arbitration_id >= 0x090 and not m.is_error_frame:
            newest = max(newest, m.timestamp)
        elif m.timestamp < newest - 1e-6:
            windows.append((m.timestamp - grace, newest + grace))
    return windows


def key(m):
    """A frame's content without its rolling counter."""
    if m.arbitration_id < 0x090:
        return m.arbitration_id, bytes(m.data)
    d = DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
    d.pop("Counter", None)
    return m.arbitration_id, d


def test_ecus_gateway_logger_in_separate_processes(rig, vcan_report):
    """Simulated ECUs process -> vcan -> gateway process -> vcan -> candump -L; decoded with cantools."""
    phase_start = time.time()
    drops0 = softnet_drops()
    frames = generate_frames(make_scenario("lock"), sensors_for(config()), seed=SEED)
    ecu = subprocess.run([CLI, "simulate", "--scenario", "lock", "--interface", "socketcan", "--channel",
                          rig.channel, *WHEEL_ARGS, "--seed", str(SEED)], capture_output=True, text=True,
                         timeout=600)
    assert ecu.returncode == 0, ecu.stderr
    sent = int(re.search(r"sent (\d+) frames", ecu.stdout).group(1))
    assert sent == len(frames)
    rig.quiesce()
    rec = record_frames(rig, phase_start)
    time.sleep(1.5)     # the logger's stdio buffer reaches the file: then it holds all the record holds
    everything = rig.frames()
    seen = [m for m in everything if m.timestamp >= phase_start]
    inputs = [m for m in seen if m.arbitration_id < 0x090]
    assert len(inputs) == sent                                   # the logger saw every ECU frame
    rec_in = [m for m in rec if m.arbitration_id < 0x090]
    rec_out = [m for m in rec if m.arbitration_id >= 0x090]
    assert len(rec_in) == sent                                   # the gateway received every one
    # the independent logger saw every output the gateway recorded as sent, in the same order
    kernel_dropped = softnet_drops() - drops0
    rec_keys = [(m.arbitration_id, bytes(m.data)) for m in rec_out]
    dump_out = [m for m in everything if m.arbitration_id >= 0x090]
    dump_keys = [(m.arbitration_id, bytes(m.data)) for m in dump_out]
    # where the record's first outputs are in the logger's: outputs repeat with their 4-bit rolling counters,
    # so the window matched must span a GATEWAY_STATUS frame (1 Hz, its Uptime differs every second) to be
    # unique - a 16-frame window once matched one period early on the emulated rig, where the batched daemon
    # sends up to a drain after the stamp it records
    win = min(len(rec_keys), 1200)
    starts = [j for j in range(len(dump_keys) - win + 1) if dump_out[j].timestamp >= rec_out[0].timestamp - 0.01
              and dump_keys[j:j + win] == rec_keys[:win]]
    vcan_report(f"outputs: gateway record {len(rec_out)}, candump {len(dump_keys)} in all; kernel backlog "
                f"drops {kernel_dropped}")
    assert starts, "the gateway's first outputs of the phase are not in the independent logger's recording"
    j = starts[0]
    got = dump_keys[j:j + len(rec_keys)]
    missing = sum(a != b for a, b in zip(got, rec_keys)) + len(rec_keys) - len(got)
    assert got == rec_keys, f"the logger's outputs differ from the gateway's record at {missing} frames"
    logged_out = dump_out[j:j + len(rec_keys)]
    logged = decode_outputs(logged_out, DB)
    assert set(logged) == set(WHEELS)
    # truth: simulator time of each bus instant from the ECU frames as received
    bus_t = np.array([m.timestamp for m in rec_in])
    sim_t = np.array([f.timestamp for f in frames])
    sc = make_scenario("lock")
    dec = decode_outputs(rec_out, DB)
    for w in WHEELS:
        c = dec[w]
        live = (c["t"] >= bus_t[0] + 0.05) & (c["t"] <= bus_t[-1])
        assert abs(live.sum() - (bus_t[-1] - bus_t[0] - 0.05) / 0.01) <= 3, w   # 100 Hz, none omitted
        valid = live & (c["quality"] == 0)
        silent = after_input_silence(c["t"], sensor_streams(rec_in, w, DB))   # the ECU process starved
        assert (live & ~silent).sum() >= 50, "the ECU hardly ran: too few outputs to judge"
        assert valid[live & ~silent].mean() >= 0.97, w
        truth = sc.wheels[w].at(np.interp(c["t"][valid], bus_t, sim_t) - 0.005)[1]
        rmse = float(np.sqrt(np.mean((c["speed"][valid] - truth) ** 2)))
        vcan_report(f"{w}: {valid.sum()} valid outputs, speed RMSE {rmse:.3f} rad/s")
        assert rmse < 1.0, w
        lt = c["lock_t"][(c["lock_t"] > bus_t[0] + 0.2) & (c["lock_t"] < bus_t[-1])]
        assert 0.09 <= np.median(np.diff(lt)) <= 0.101, w                        # WHEEL_LOCK every 100 ms
    fl = dec["FL"]
    t_lock = float(np.interp(sc.lock_time["FL"], sim_t, bus_t))
    locked_at = fl["lock_t"][fl["locked"] == 1]
    assert len(locked_at) and t_lock - 0.005 <= locked_at[0] <= t_lock + 0.030
    vcan_report(f"FL lock reported {1000 * (locked_at[0] - t_lock):.1f} ms after the true lock (input time)")
    status = [DB.decode_message(m.arbitration_id, m.data) for m in seen if m.arbitration_id == ID["GATEWAY_STATUS"]]
    assert status and all(s["FramesLost"] == 0 for s in status)
    assert sum(s["FramesReceived"] for s in status) == sent
    vcan_report(f"frames sent by the ECU process {sent}, seen by candump {len(inputs)}, received by the gateway "
                f"{len(rec_in)} (status says {sum(s['FramesReceived'] for s in status)}), lost 0")


def test_canplayer_injection_gives_the_same_estimates_as_replay(rig, tmp_path, require_tool, vcan_report):
    require_tool("canplayer")
    log = tmp_path / "inject.log"
    write_log(log, generate_frames(make_scenario("abs", 1.5), sensors_for(config()), seed=SEED + 1), channel="can0")
    phase_start = time.time()
    p = subprocess.run(["canplayer", "-I", str(log), f"{rig.channel}=can0"], capture_output=True, timeout=300)
    assert p.returncode == 0, p.stderr
    rig.quiesce()
    rec = record_frames(rig, phase_start)
    inputs = [m for m in rec if m.arbitration_id < 0x090]
    original = list(can.LogReader(str(log)))
    assert [key(m) for m in inputs] == [key(m) for m in original]     # every injected frame, in order
    # replay of that log, as the rig received it (kernel arrival times), gives the gateway's estimates
    received = tmp_path / "received.log"
    with can.Logger(str(received)) as w:
        for m in inputs:
            w.on_message_received(m)
    out = tmp_path / "replayed.log"
    # the replay runs the daemon's own engine (any --chunk gives the same outputs)
    subprocess.run([CLI, "replay", str(received), "--out", str(out), *WHEEL_ARGS], check=True,
                   timeout=600)
    lo, hi = inputs[0].timestamp + 0.3, inputs[-1].timestamp   # past the live gateway's previous phase
    status = ID["GATEWAY_STATUS"]

    def outputs(frames):
        """Output frames in the window by (id, stamp): both runs stamp a tick with the same input time."""
        return {(m.arbitration_id, round(m.timestamp, 6)): key(m)[1] for m in frames
                if m.arbitration_id >= 0x090 and m.arbitration_id != status and lo <= m.timestamp <= hi}
    live, rep = outputs(rec), outputs(can.LogReader(str(out)))
    # a frame held up in the kernel after its time stamp, past the quiet-bus timer of its tick, makes that
    # tick differ from the replay by design; the gateway's record shows each such frame, so excuse those
    late = late_windows(rec)
    excused = {k for k in live.keys() | rep.keys() if any(a < k[1] <= b for a, b in late)}
    judged = (live.keys() | rep.keys()) - excused
    only_live = sorted(judged - rep.keys(), key=lambda k: k[1])
    only_rep = sorted(judged - live.keys(), key=lambda k: k[1])
    both = judged & live.keys() & rep.keys()
    differ = sorted((k for k in both if live[k] != rep[k]), key=lambda k: k[1])
    speeds = [abs(live[k]["Speed"] - rep[k]["Speed"]) for k in both if "Speed" in live[k]]
    worst = max(speeds) if speeds else float("nan")
    vcan_report(f"{len(original)} frames injected by canplayer; outputs in the window: live {len(live)}, replay "
                f"{len(rep)}; {len(excused)} excused after {len(late)} late frame(s); of the other {len(judged)}: "
                f"{len(both) - len(differ)} identical, {len(only_live)} only live, {len(only_rep)} only in the "
                f"replay, worst speed difference {worst:.3f} rad/s")
    assert len(live) > 200
    assert len(judged) >= 0.8 * len(live | rep), "too many late frames to compare"
    assert not only_live and not only_rep, (only_live[:3], only_rep[:3])
    assert not differ, [(k, live[k], rep[k]) for k in differ[:3]]


def _send_error_frames(channel: str, n: int) -> int:
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.bind((channel,))
    sent = 0
    for i in range(n):
        try:
            s.send(struct.pack("=IB3x8s", 0x20000000 | 0x004, 8, bytes(8)))   # CAN_ERR_FLAG | CAN_ERR_CRTL
            sent += 1
        except OSError:
            break
    s.close()
    return sent


def test_flood_of_foreign_and_error_frames(rig, require_tool, vcan_report):
    require_tool("cangen")
    phase_start = time.time()
    ecu = subprocess.Popen([CLI, "simulate", "--scenario", "constant", "--duration", "3", "--interface",
                            "socketcan", "--channel", rig.channel, *WHEEL_ARGS, "--seed", str(SEED + 2)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # foreign traffic as fast as the VM goes: ids outside the gateway's filter, some extended
    time.sleep(1.0)
    flood = subprocess.run(["cangen", rig.channel, "-g", "0", "-I", "555", "-L", "8", "-n", "20000", "-p", "10"],
                           capture_output=True, timeout=300)
    flood_ext = subprocess.run(["cangen", rig.channel, "-g", "0", "-e", "-n", "5000", "-p", "10"],
                               capture_output=True, timeout=300)
    n_err = _send_error_frames(rig.channel, 200)
    out, err = ecu.communicate(timeout=600)
    assert ecu.returncode == 0, err
    sent = int(re.search(r"sent (\d+) frames", out).group(1))
    rig.quiesce()
    seen = [m for m in rig.frames() if m.timestamp >= phase_start]
    foreign = [m for m in seen if m.arbitration_id == 0x555 or m.is_extended_id]
    status = [DB.decode_message(m.arbitration_id, m.data) for m in seen if m.arbitration_id == ID["GATEWAY_STATUS"]]
    received = sum(s["FramesReceived"] for s in status)
    rejected = sum(s["FramesRejected"] for s in status)
    vcan_report(f"flood: {len(foreign)} foreign frames on the bus, {n_err} error frames sent; gateway received "
                f"{received}, rejected {rejected}, ECU frames {sent}")
    assert len(foreign) >= 20000
    # the kernel filter keeps foreign frames away; error frames are delivered and counted as rejected
    extended_in_range = sum(1 for m in foreign if m.is_extended_id and (m.arbitration_id & 0x7F0) == 0x080)
    assert received == sent + rejected          # only the gateway's own ids got through the kernel filter...
    assert rejected <= n_err + extended_in_range  # ...plus the error frames, every one counted
    assert all(s["FramesLost"] == 0 for s in status)
    rec = record_frames(rig, phase_start)
    dec = decode_outputs([m for m in rec if m.arbitration_id >= 0x090], DB)
    inputs = [m.timestamp for m in rec if m.arbitration_id < 0x090 and not m.is_error_frame]
    for w in WHEELS:
        c = dec[w]
        sel = (c["t"] > inputs[0] + 0.1) & (c["t"] < inputs[-1])
        assert sel.sum() > 100, w
        # the flood may starve the ECU process of CPU (its frames then really are late, and must be flagged
        # stale); where the inputs flowed, the wheels never noticed the flood
        silent = after_input_silence(c["t"], sensor_streams(rec, w, DB))
        vcan_report(f"{w}: {int(sel.sum())} outputs during the flood, {int((sel & silent).sum())} in input "
                    f"silences, valid elsewhere {(c['quality'][sel & ~silent] == 0).mean():.3f}")
        assert (sel & ~silent).sum() >= 50, "the ECU hardly ran: too few outputs to judge"
        assert (c["quality"][sel & ~silent] == 0).mean() > 0.97, w
        assert np.all(np.abs(c["speed"][sel][c["quality"][sel] == 0] - 60.0) < 1.5), w


def test_burst_larger_than_the_default_socket_buffer(rig, tmp_path, require_tool, vcan_report):
    """5000 frames while the gateway is stopped: the default buffer would keep ~280 of them (measured by the
    smoke test); the gateway's own buffer keeps all, and says it lost nothing."""
    require_tool("canplayer")
    log = tmp_path / "burst.log"
    frames = generate_frames(make_scenario("constant", 7.0), sensors_for(config()), seed=SEED + 3)
    burst = frames[:5000]
    assert len(burst) == 5000
    for i, f in enumerate(burst):
        f.timestamp = i * 1e-5                      # as one back-to-back burst
    write_log(log, burst, channel="can0")
    phase_start = time.time()
    rig.gateway.send_signal(signal.SIGSTOP)
    try:
        p = subprocess.run(["canplayer", "-I", str(log), f"{rig.channel}=can0"], capture_output=True, timeout=300)
        assert p.returncode == 0, p.stderr
    finally:
        rig.gateway.send_signal(signal.SIGCONT)
    rig.quiesce()
    seen = [m for m in rig.frames() if m.timestamp >= phase_start]
    status = [DB.decode_message(m.arbitration_id, m.data) for m in seen if m.arbitration_id == ID["GATEWAY_STATUS"]]
    received = sum(s["FramesReceived"] for s in status)
    lost = sum(s["FramesLost"] for s in status)
    vcan_report(f"burst: {len(burst)} frames while stopped; gateway received {received}, lost {lost}")
    assert received == len(burst) and lost == 0


def test_interface_down_and_up_resumes_by_itself_and_gone_exits(rig, vcan_channel, tmp_path, vcan_report):
    """Chosen behaviour: link down -> the daemon keeps running and resumes by itself when the link is up
    again (its socket stays bound); interface removed -> it exits with 75 so that systemd
    (Restart=on-failure, and the unit is wanted by the device) starts it again when it is back."""
    ecu = subprocess.Popen([CLI, "simulate", "--scenario", "constant", "--duration", "8", "--interface",
                            "socketcan", "--channel", vcan_channel, *WHEEL_ARGS, "--seed", str(SEED + 4)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.5)
    subprocess.run(["ip", "link", "set", vcan_channel, "down"], check=True)
    time.sleep(0.5)
    subprocess.run(["ip", "link", "set", vcan_channel, "up"], check=True)
    up_at = time.time()
    dump = tmp_path / "after.log"      # candump gives up on a downed link: a new logger after it
    cd = subprocess.Popen(["candump", "-L", "-r", "16777216", vcan_channel], stdout=open(dump, "w"),
                          stderr=subprocess.DEVNULL)
    out, err = ecu.communicate(timeout=600)
    assert ecu.returncode == 0, err
    assert wait_for(lambda: len(candump_frames(dump)) > 100, 120)
    assert rig.gateway.poll() is None, "the gateway died when the link went down"
    rig.quiesce(frames=lambda: candump_frames(dump))
    after = candump_frames(dump)
    assert any(m.arbitration_id >= 0x090 for m in after), "no output reached the logger after the link came up"
    # resumption in input time, from the gateway's record (however far the emulated CPU let it lag behind):
    # from the first tick at which the ECU's streams flowed again without a silence of their own
    rec = record_frames(rig, up_at - 1.0)
    rin = [m for m in rec if m.arbitration_id < 0x090 and m.timestamp >= up_at]
    dec = decode_outputs([m for m in rec if m.arbitration_id >= 0x090], DB)["FL"]
    t = dec["t"]
    flowing = t[(t >= rin[0].timestamp) & ~after_input_silence(t, sensor_streams(rin, "FL", DB))]
    valid = t[(dec["quality"] == 0) & (t >= rin[0].timestamp)]
    assert len(flowing) and len(valid), "no valid output after the link came up"
    resumed = max(0.0, valid[0] - flowing[0])
    vcan_report(f"link down 0.5 s, up: first valid output {1000 * resumed:.0f} ms of input time after the inputs "
                f"flowed again ({1000 * (valid[0] - rin[0].timestamp):.0f} ms after the first frame); ECU: {out.strip()}")
    assert resumed < 1.0
    # the loss is reported: by the interface watch (polled every 0.2 s, which a loop working off a backlog
    # can miss in a 0.5 s window), or by the receive or transmit that met the downed link
    text = rig.log_text()
    assert f"interface {vcan_channel} is down" in text or "link down" in text, text[-2000:]
    # now the interface disappears and comes back with a new index
    gone_at = time.monotonic()
    subprocess.run(["ip", "link", "del", vcan_channel], check=True)
    try:
        code = rig.gateway.wait(timeout=120)
        exited_after = time.monotonic() - gone_at
    finally:
        subprocess.run(["ip", "link", "add", "dev", vcan_channel, "type", "vcan"], check=True)
        subprocess.run(["ip", "link", "set", "up", vcan_channel], check=True)
        cd.kill()
    vcan_report(f"interface removed: gateway exited {code} after {exited_after:.2f} s")
    assert code == 75 and ("is gone" in rig.log_text() or "CAN bus failure" in rig.log_text())
