"""The daemon as systemd runs it: sd_notify against a real datagram socket, signals, --record after
SIGTERM, SIGINT and SIGKILL. The daemon runs as a separate process with its simulated ECUs on the
virtual bus (``run --simulate``)."""
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

CLI = str(Path(sys.executable).parent / "can-gateway")


def start(tmp_path, *extra, scenario="lock", notify=True):
    env = dict(os.environ)
    sock = None
    if notify:
        path = str(tmp_path / "notify.sock")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.05)
        env.update(NOTIFY_SOCKET=path, WATCHDOG_USEC="200000")
        env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen([CLI, "-v", "run", "--interface", "virtual", "--channel", f"svc{os.getpid()}",
                             "--simulate", scenario, "--record", str(tmp_path / "rec"), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, sock


def collect(sock, seconds, until=None):
    """Notifications for ``seconds`` - or, with ``until`` (a text), until one containing it came (at most
    ``seconds``): the start-up of the engine takes seconds on a loaded machine."""
    got, end = [], time.time() + seconds
    while time.time() < end:
        try:
            data = sock.recv(4096).decode()
            got.append((time.time(), data))
            if until is not None and until in data:
                break
        except socket.timeout:
            pass
    return got


def recorded(tmp_path):
    frames = []
    for f in sorted((tmp_path / "rec").glob("*.log")):
        lines = f.read_text().splitlines()
        assert all(re.match(r"^\(\d+\.\d{6}\) \S+ [0-9A-F]{3,8}#[0-9A-F]*( [RT])?$", ln) for ln in lines), f
        frames += list(can.LogReader(str(f)))
    return frames


def test_sd_notify_ready_watchdog_stopping_and_record_after_sigterm(tmp_path):
    proc, sock = start(tmp_path)
    try:
        msgs = collect(sock, 120.0, until="READY=1")
        msgs += collect(sock, 5.0)      # the scenario lasts 2.5 s from start-up: inputs stop after it
        proc.send_signal(signal.SIGTERM)
        msgs += collect(sock, 1.5)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
        sock.close()
    assert proc.returncode == 0, err
    texts = [m for _, m in msgs]
    ready = [t for t, m in msgs if "READY=1" in m]
    assert len(ready) == 1
    frames = recorded(tmp_path)
    inputs = [m for m in frames if m.arbitration_id < 0x090]
    assert inputs and ready[0] >= inputs[0].timestamp          # READY only once inputs flow
    pings = [t for t, m in msgs if m == "WATCHDOG=1"]
    last_input = inputs[-1].timestamp
    assert len([p for p in pings if p < last_input]) >= 10     # fed every ~0.1 s while inputs flow
    assert not [p for p in pings if p > last_input + 1.3]      # and not after they stop
    assert any(m.startswith("STATUS=") for m in texts)
    assert texts[-1].startswith("STOPPING=1")
    m = re.search(r"received (\d+), accepted (\d+)", err)
    assert m and int(m.group(1)) == len(inputs)                 # the record holds every frame received
    sent = int(re.search(r"sent (\d+)", err).group(1))
    assert sent == len(frames) - len(inputs)                    # ... and every frame sent


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_record_is_complete_and_readable_after_sigint_and_kill(tmp_path, sig):
    proc, _ = start(tmp_path, notify=False)
    try:
        # wait until the daemon is well into the scenario: start-up compiles the engine when its cache is
        # cold (a fresh install, or an edited kernel source), which takes minutes under load
        deadline = time.time() + 300
        while (time.time() < deadline and proc.poll() is None
               and sum(len(f.read_bytes()) for f in (tmp_path / "rec").glob("*.log")) < 300_000):
            time.sleep(0.2)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=10)
    finally:
        proc.kill()
    frames = recorded(tmp_path)
    inputs = [m for m in frames if m.arbitration_id < 0x090]
    assert len(inputs) > 3000 and len(frames) > len(inputs) + 500
    if sig == signal.SIGINT:
        assert proc.returncode == 0
        m = re.search(r"received (\d+)", err)
        assert int(m.group(1)) == len(inputs)
    else:
        assert proc.returncode == -signal.SIGKILL
