"""Restart after a crash (issue 22): the daemon as a process (``run --simulate`` on the virtual bus, its state in
$STATE_DIRECTORY as the systemd unit has it). A run that stops saves its learned state; a run killed by
SIGABRT (what systemd's watchdog sends) or SIGKILL leaves the files of the last whole save; the next start
loads it and says which generation, its outputs are valid within RESTART_VALID_S of its first input, and
GATEWAY_STATUS says it restarted: Uptime starts again from 0."""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from gateway.codec import load_dbc

CLI = str(Path(sys.executable).parent / "can-gateway")
DB = load_dbc()
ID = {m.name: m.frame_id for m in DB.messages}
#: documented in docs/reliability.md and README: outputs valid this long after the first input of a restart
RESTART_VALID_S = 1.0   # measured 0.23-0.30 s here (2 loaded cores, the ECUs started before the loop: a backlog)


def args(channel, *extra):
    return [CLI, "-v", "run", "--interface", "virtual", "--channel", channel, "--wheel", "FL", "--simulate",
            "constant", *extra]


@pytest.mark.parametrize("sig", [signal.SIGABRT, signal.SIGKILL])
def test_after_a_crash_the_learned_state_is_back_outputs_valid_soon_and_status_says_restarted(tmp_path, sig):
    state = tmp_path / "state"
    env = {**os.environ, "STATE_DIRECTORY": str(state)}
    channel = f"restart{os.getpid()}{sig}"
    p = subprocess.run(args(channel, "--duration", "3"), env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    saved = (state / "learning-FL.json").read_bytes()
    doc = json.loads(saved)
    assert doc["generation"] == 1 and doc["report"]["revolutions"] >= 5
    # a run that crashes: killed once its inputs flow (no periodic save within a minute: the files stay)
    proc = subprocess.Popen(args(channel, "--duration", "60"), env=env, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    for line in proc.stderr:
        if "inputs flowing" in line or time.time() > deadline:
            break
    time.sleep(1.0)
    proc.send_signal(sig)
    proc.wait(30)
    proc.stderr.close()
    assert proc.returncode == -sig
    assert (state / "learning-FL.json").read_bytes() == saved           # the last whole save, untouched
    # the restart
    rec = tmp_path / "rec"
    p = subprocess.run(args(channel, "--duration", "2.5", "--record", str(rec)), env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert re.search(r"FL learned state loaded from .*learning-FL\.json: generation 1, saved at ", p.stderr), p.stderr
    assert f"after {doc['report']['revolutions']} revolutions" in p.stderr
    frames = []
    for f in sorted(rec.glob("*.log")):
        frames += list(can.LogReader(str(f)))
    first_in = min(m.timestamp for m in frames if m.arbitration_id == ID["SINCOS_FL"])
    speed = [(m.timestamp, DB.decode_message(m.arbitration_id, m.data, decode_choices=False)["Quality"])
             for m in frames if m.arbitration_id == ID["WHEEL_SPEED_FL"]]
    valid_at = next(t for t, q in speed if t > first_in and q == 0)
    assert valid_at - first_in <= RESTART_VALID_S, valid_at - first_in
    last_in = max(m.timestamp for m in frames if m.arbitration_id in (ID["SINCOS_FL"], ID["ENC_FL"]))
    late = [q for t, q in speed if valid_at < t <= last_in]              # and stays valid while inputs flow
    assert sum(q == 0 for q in late) >= 0.95 * len(late)                 # (a loaded machine: a late frame)
    status = [DB.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in frames
              if m.arbitration_id == ID["GATEWAY_STATUS"]]
    assert status[0]["Uptime"] <= 1 and [s["Uptime"] for s in status] == sorted(s["Uptime"] for s in status)
    print(f"restart: outputs valid {1000 * (valid_at - first_in):.0f} ms after the first input")
    # it went on from what it had
    assert json.loads((state / "learning-FL.json").read_text())["report"]["revolutions"] > doc["report"]["revolutions"]
    assert json.loads((state / "learning-FL.json").read_text())["generation"] == 2
