"""`run` with the online calibration: the state file written on stop into $STATE_DIRECTORY, loaded at the
next start, `--no-learning` and `--reset-learning` (the daemon as a process, simulated ECUs on the virtual bus)."""
import json
import os
import subprocess
import sys
from pathlib import Path

CLI = str(Path(sys.executable).parent / "can-gateway")


def run(state, *extra, duration="3"):
    env = {**os.environ, "STATE_DIRECTORY": str(state)}
    p = subprocess.run([CLI, "-v", "run", "--interface", "virtual", "--channel", f"learn{os.getpid()}",
                        "--wheel", "FL", "--simulate", "constant", "--duration", duration, *extra],
                       env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return p.stderr


def revolutions(state):
    return json.loads((state / "learning-FL.json").read_text())["report"]["revolutions"]


def test_learned_state_survives_a_restart_and_the_flags_switch_it(tmp_path):
    run(tmp_path)
    first = revolutions(tmp_path)
    assert first >= 5                                   # 60 rad/s for 2 s: ~19 revolutions, all but the first
    err = run(tmp_path, duration="1")
    assert "FL learned calibration loaded" in err
    assert revolutions(tmp_path) > first                # went on from what it had
    before = (tmp_path / "learning-FL.json").read_bytes()
    err = run(tmp_path, "--no-learning", duration="1")
    assert "learned calibration loaded" not in err and (tmp_path / "learning-FL.json").read_bytes() == before
    err = run(tmp_path, "--reset-learning", "--no-learning", duration="0.5")
    assert "reset" in err and not (tmp_path / "learning-FL.json").exists()
