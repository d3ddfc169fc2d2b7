"""Commands that run no engine do not import numba (1 s of a 1.2 s start-up, issue 21): ``--help`` of every
command, ``check-config`` and a bad argument answer quickly on a small board."""
import subprocess
import sys

import pytest

COMMANDS = [["--help"], ["compile", "--help"], ["run", "--help"], ["replay", "--help"], ["analyze", "--help"], ["fleet", "--help"],
            ["simulate", "--help"], ["demo", "--help"], ["check-config", "--help"],
            ["replay", "/nonexistent.log", "--out", "/tmp/never.log"]]


@pytest.mark.parametrize("args", COMMANDS, ids=[" ".join(a) for a in COMMANDS])
def test_command_without_the_engine_does_not_import_numba(args):
    code = ("import sys; from gateway.cli import main\n"
            "try:\n    main(%r, standalone_mode=True)\nexcept SystemExit:\n    pass\n"
            "print('NUMBA' if 'numba' in sys.modules else 'NO-NUMBA')" % (args,))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.stdout.strip().splitlines()[-1] == "NO-NUMBA", (args, p.stdout[-500:], p.stderr[-500:])
