"""Every subcommand on a table of bad inputs, run as a user runs it (a subprocess of the installed
``can-gateway``): exit code 2, never a Python traceback, and the error line names the file, line or key.

To cover a new subcommand add its cases to ``CASES`` under its name as ``can-gateway --help`` shows it (a
group's subcommands as "group sub"): ``test_every_subcommand_has_bad_input_cases`` fails until then.
The runs go in parallel (one process each, tiny inputs) to stay well under a minute."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import click
import pytest

CLI = str(Path(sys.executable).parent / "can-gateway")
#: slower machines (tools/fresh-machine-check --arch arm64 runs under qemu-user: 10-20x) give the CLI longer
TIME_SCALE = float(os.environ.get("GATEWAY_TEST_TIME_SCALE", "1"))

# ------------------------------------------------------------------ the inputs (tiny files, made once)
GOOD_LINES = "".join(f"({1.0 + i * 0.0005:.6f}) can0 080#{i % 256:02X}00000000000000\n" for i in range(4))
FILES = {
    "good.log": GOOD_LINES,
    "garbage.log": "hello world\nthis is not a log\n",
    "badhex.log": "(1.000000) can0 080#0011223344556677\n(1.000500) can0 080#ZZ11223344556677\n",
    "empty.log": "",
    "foreign.log": "".join(f"({1.0 + i * 0.01:.6f}) can0 140#0011223344556677\n" for i in range(5)),
    "garbage.asc": "garbage\nmore garbage\n",
    "garbage.csv": "a,b,c\n1,2,3\n",
    "garbage.trc": "junk\n",
    "binary.log": bytes(range(256)) * 4,
    "rand.blf": bytes((i * 7919 + 13) % 256 for i in range(2000)),
    "rand.mf4": bytes((i * 104729 + 7) % 256 for i in range(2000)),
    "log.xyz": GOOD_LINES,
    "bad_value.toml": '[wheels.FL]\nppr = "zero"\n',
    "bad_key.toml": "[wheels.FL]\ncolour = 3\n",
    "bad_bus.toml": '[bus]\ninterface = "bogus"\n',
    "not_toml.toml": "this is = = not toml\n",
    "many_errors.toml": ('colour = 1\n[bus]\nbitrate = 5\n[wheels.FL]\nppr = "zero"\nradius = 9\n'
                         '[wheels.FR]\nlock-speed = 0.9\n[wheels.XX]\nppr = 3\n'),
    "bad_cal.toml": "[wheels.FL]\nradius_scael = 1.01\n",
    "bad_map.toml": "[nonsense]\nfoo = 1\n",
    "garbage.dbc": "not a dbc\n",
    "foreign.dbc": ('VERSION ""\n\nBU_: ECU\n\nBO_ 320 FOREIGN: 8 ECU\n'
                    ' SG_ Speed : 0|16@1+ (0.01,0) [0|655.35] "km/h" Vector__XXX\n'),
}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("bad_inputs")
    for name, content in FILES.items():
        (d / name).write_bytes(content.encode() if isinstance(content, str) else content)
    day = d / "fleet" / "car1" / "2026-01-01"     # the fleet layout VEHICLE/YYYY-MM-DD/FILE
    day.mkdir(parents=True)
    (day / "good.log").write_text(GOOD_LINES)
    return d


# ------------------------------------------------------------------ the table
# (case id, arguments, what the error line must name); "{d}" is the inputs directory
CASES: dict[str, list[tuple[str, list[str], str]]] = {
    "replay": [
        ("missing file", ["{d}/nope.log", "--out", "{d}/o.log"], "nope.log"),
        ("garbage text", ["{d}/garbage.log", "--out", "{d}/o.log"], "garbage.log:1"),
        ("bad hex", ["{d}/badhex.log", "--out", "{d}/o.log"], "badhex.log:2"),
        ("binary as candump", ["{d}/binary.log", "--out", "{d}/o.log"], "binary.log:1"),
        ("empty log", ["{d}/empty.log", "--out", "{d}/o.log"], "empty.log"),
        ("no gateway input", ["{d}/foreign.log", "--out", "{d}/foreign.out.log"], "foreign.log"),   # and no output:
        # test_cli.test_allow_empty_replays_a_log_without_gateway_input
        ("garbage asc", ["{d}/garbage.asc", "--out", "{d}/o.log"], "garbage.asc"),
        ("garbage csv", ["{d}/garbage.csv", "--out", "{d}/o.log"], "garbage.csv:2"),
        ("garbage trc", ["{d}/garbage.trc", "--out", "{d}/o.log"], "garbage.trc:1"),
        ("random blf", ["{d}/rand.blf", "--out", "{d}/o.log"], "rand.blf"),
        ("random mf4", ["{d}/rand.mf4", "--out", "{d}/o.log"], "rand.mf4"),
        ("unknown input format", ["{d}/log.xyz", "--out", "{d}/o.log"], "log.xyz"),
        ("unknown output format", ["{d}/good.log", "--out", "{d}/o.xyz"], "o.xyz"),
        ("output directory missing", ["{d}/good.log", "--out", "{d}/nodir/o.log"], "nodir"),
        ("stats directory missing", ["{d}/good.log", "--out", "{d}/o.log", "--stats", "{d}/nodir/s.json"], "nodir"),
        ("bad wheel position", ["{d}/good.log", "--out", "{d}/o.log", "--wheel", "XX"], "'XX'"),
        ("bad wheel value", ["{d}/good.log", "--out", "{d}/o.log", "--wheel", "FL:ppr=zero"], "ppr = 'zero'"),
        ("bad wheel key", ["{d}/good.log", "--out", "{d}/o.log", "--wheel", "FL:colour=red"], "'colour'"),
        ("bad wheel item", ["{d}/good.log", "--out", "{d}/o.log", "--wheel", "FL:ppr"], "'ppr' is not key=value"),
        ("config bad value", ["{d}/good.log", "--out", "{d}/o.log", "--config", "{d}/bad_value.toml"],
         "bad_value.toml"),
        ("config not toml", ["{d}/good.log", "--out", "{d}/o.log", "--config", "{d}/not_toml.toml"],
         "not_toml.toml"),
        ("config missing", ["{d}/good.log", "--out", "{d}/o.log", "--config", "{d}/nope.toml"], "nope.toml"),
        ("config binary", ["{d}/good.log", "--out", "{d}/o.log", "--config", "{d}/binary.log"], "binary.log"),
        ("calibration binary", ["{d}/good.log", "--out", "{d}/o.log", "--calibration", "{d}/binary.log"],
         "binary.log"),
        ("calibration bad key", ["{d}/good.log", "--out", "{d}/o.log", "--calibration", "{d}/bad_cal.toml"],
         "radius_scael"),
        ("calibration missing", ["{d}/good.log", "--out", "{d}/o.log", "--calibration", "{d}/nocal.toml"],
         "nocal.toml"),
        ("dbc garbage", ["{d}/good.log", "--out", "{d}/o.log", "--dbc", "{d}/garbage.dbc"], "garbage.dbc"),
        ("dbc without the gateway's messages", ["{d}/good.log", "--out", "{d}/o.log", "--dbc", "{d}/foreign.dbc"],
         "foreign.dbc"),
    ],
    "simulate": [
        ("unknown scenario", ["--scenario", "brake", "--out", "{d}/s.log"], "brake"),
        ("negative duration", ["--duration", "-1", "--out", "{d}/s.log"], "--duration"),
        ("zero duration", ["--duration", "0", "--out", "{d}/s.log"], "--duration"),
        ("nan duration", ["--duration", "nan", "--out", "{d}/s.log"], "--duration"),
        ("huge duration", ["--duration", "1e9", "--out", "{d}/s.log"], "--duration"),
        ("nan speed", ["--scenario", "constant", "--speed", "nan", "--out", "{d}/s.log"], "--speed"),
        ("bad wheel", ["--wheel", "FL:radius=-1", "--out", "{d}/s.log"], "radius = '-1'"),
        ("bad effect value", ["--effect", "sincos.offset_sin=abc", "--out", "{d}/s.log"], "sincos.offset_sin=abc"),
        ("nan effect", ["--effect", "sincos.offset_sin=nan", "--out", "{d}/s.log"], "sincos.offset_sin=nan"),
        ("unknown effect", ["--effect", "sincos.nonsense=1", "--out", "{d}/s.log"], "nonsense"),
        ("bad ecu", ["--ecu", "XX.sincos", "--out", "{d}/s.log"], "XX.sincos"),
        ("no output", [], "--out"),
        ("unknown output format", ["--out", "{d}/s.xyz"], "s.xyz"),
        ("output directory missing", ["--out", "{d}/nodir/s.log"], "nodir"),
        ("unknown interface", ["--interface", "bogus"], "bogus"),
    ],
    "demo": [
        ("unknown scenario", ["--scenario", "brake"], "brake"),
        ("negative duration", ["--duration", "-2"], "--duration"),
        ("bad wheel", ["--wheel", "FL:estimator=nope"], "estimator = 'nope'"),
        ("unknown output format", ["--out", "{d}/demo.xyz"], "demo.xyz"),
        ("output directory missing", ["--out", "{d}/nodir/demo.log"], "nodir"),
    ],
    "run": [
        ("bad wheel", ["--wheel", "RR:sensors=laser"], "sensors = 'laser'"),
        ("config bad key", ["--config", "{d}/bad_key.toml"], "'colour'"),
        ("config bad interface", ["--config", "{d}/bad_bus.toml"], "bogus"),
        ("calibration bad key", ["--calibration", "{d}/bad_cal.toml"], "radius_scael"),
        ("negative duration", ["--duration", "-1"], "--duration"),
        ("unknown scenario", ["--simulate", "brake"], "brake"),
        ("simulate on a real bus", ["--interface", "socketcan", "--channel", "vcan9", "--simulate", "abs"],
         "--simulate"),
        ("unknown interface", ["--interface", "bogus"], "bogus"),
        ("dbc garbage", ["--dbc", "{d}/garbage.dbc"], "garbage.dbc"),
        ("nan record size", ["--record", "{d}/rec", "--record-max-mb", "nan"], "--record-max-mb"),
    ],
    "compile": [
        ("config bad key", ["--config", "{d}/bad_key.toml"], "'colour'"),
        ("bad wheel", ["--wheel", "RR:sensors=laser"], "sensors = 'laser'"),
    ],
    "check-config": [
        ("missing file", ["{d}/nope.toml"], "nope.toml"),
        ("not toml", ["{d}/not_toml.toml"], "not_toml.toml"),
        ("bad key", ["{d}/bad_key.toml"], "'colour'"),
        ("bad value", ["{d}/bad_value.toml"], "ppr = 'zero'"),
        ("bad interface", ["{d}/bad_bus.toml"], "bogus"),
    ],
    "analyze": [
        ("missing file", ["{d}/nope.log", "--report", "{d}/r"], "nope.log"),
        ("garbage text", ["{d}/garbage.log", "--report", "{d}/r"], "garbage.log:1"),
        ("random blf", ["{d}/rand.blf", "--report", "{d}/r"], "rand.blf"),
        ("garbage asc", ["{d}/garbage.asc", "--report", "{d}/r"], "garbage.asc"),
        ("no gateway input", ["{d}/foreign.log", "--report", "{d}/r"], "foreign.log"),
        ("empty log", ["{d}/empty.log", "--report", "{d}/r"], "empty.log: empty log"),
        ("bad map file", ["{d}/foreign.log", "--report", "{d}/r", "--map", "{d}/bad_map.toml",
                          "--dbc", "{d}/foreign.dbc"], "bad_map.toml"),
        ("map missing", ["{d}/foreign.log", "--report", "{d}/r", "--map", "{d}/nomap.toml"], "nomap.toml"),
        ("map binary", ["{d}/foreign.log", "--report", "{d}/r", "--map", "{d}/binary.log", "--dbc", "{d}/foreign.dbc"],
         "binary.log"),
        ("dbc garbage", ["{d}/good.log", "--report", "{d}/r", "--dbc", "{d}/garbage.dbc"], "garbage.dbc"),
        ("bad blocks", ["{d}/good.log", "--report", "{d}/r", "--blocks", "0"], "--blocks"),
        ("bad wheel", ["{d}/good.log", "--report", "{d}/r", "--wheel", "XX"], "'XX'"),
    ],
    "fleet analyze": [
        ("missing log", ["{d}/nope.log", "--out", "{d}/f"], "nope.log"),
        ("bad wheel", ["{d}/fleet", "--out", "{d}/f", "--wheel", "XX"], "'XX'"),
        ("zero workers", ["{d}/good.log", "--out", "{d}/f", "--workers", "0"], "--workers"),
        ("manifest missing", ["{d}/good.log", "--out", "{d}/f", "--manifest", "{d}/nope.csv"], "nope.csv"),
    ],
    "fleet replay": [
        ("missing log", ["{d}/nope.log", "--out", "{d}/f"], "nope.log"),
        ("bad wheel", ["{d}/fleet", "--out", "{d}/f", "--wheel", "FL:ppr=zero"], "ppr = 'zero'"),
        ("config bad value", ["{d}/fleet", "--out", "{d}/f", "--config", "{d}/bad_value.toml"],
         "bad_value.toml"),
    ],
}


def _subcommands() -> set[str]:
    """Every leaf subcommand of the CLI, a group's as "group sub" (click's own tree, as --help lists it)."""
    from gateway.cli import main
    out = set()

    def walk(group, prefix):
        for name, cmd in group.commands.items():
            if isinstance(cmd, click.Group):
                walk(cmd, f"{prefix}{name} ")
            else:
                out.add(prefix + name)
    walk(main, "")
    return out


ALL = [(cmd, case, args, named) for cmd, cases in CASES.items() for case, args, named in cases]


@pytest.fixture(scope="module")
def results(inputs):
    """Every case run once, in parallel: {(command, case): CompletedProcess}."""
    present = _subcommands()

    def run(item):
        cmd, case, args, _ = item
        argv = [CLI, *cmd.split(), *(a.replace("{d}", str(inputs)) for a in args)]
        return (cmd, case), subprocess.run(argv, capture_output=True, text=True, timeout=120 * TIME_SCALE, cwd=inputs,
                                           stdin=subprocess.DEVNULL)
    todo = [it for it in ALL if it[0] in present]
    with ThreadPoolExecutor(max_workers=max(2, min(8, (os.cpu_count() or 2) * 2))) as pool:
        return dict(pool.map(run, todo))


def test_every_subcommand_has_bad_input_cases():
    missing = _subcommands() - set(CASES)
    assert not missing, f"add bad-input cases for {sorted(missing)} to CASES"


@pytest.mark.parametrize("cmd,case,args,named", ALL, ids=[f"{c}: {k}" for c, k, _, _ in ALL])
def test_bad_input_is_one_clear_line_and_exit_2(results, cmd, case, args, named):
    if (cmd, case) not in results:
        pytest.skip(f"no subcommand {cmd!r} in this CLI")   # a table entry for a command not (yet) merged
    p = results[(cmd, case)]
    assert "Traceback" not in p.stderr, p.stderr
    assert p.returncode == 2, f"exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    errors = [line for line in p.stderr.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, p.stderr
    assert named in errors[0], f"{named!r} not named in: {errors[0]}"


def test_check_config_reports_every_error_in_one_run(inputs):
    p = subprocess.run([CLI, "check-config", str(inputs / "many_errors.toml")], capture_output=True, text=True,
                       timeout=60 * TIME_SCALE)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith("Error:")]
    for named in ("'colour'", "bitrate = 5", "ppr = 'zero'", "radius = 9", "lock-speed = 0.9", "[wheels.XX]"):
        assert sum(named in e for e in errors) == 1, (named, errors)
    assert len(errors) == 6 and all("many_errors.toml" in e for e in errors)


def test_unreadable_line_error_says_what_was_expected(results):
    """The log errors name the line number and the format that was expected, not python-can's words alone."""
    err = results[("replay", "bad hex")].stderr
    assert re.search(r"badhex\.log:2: .*expected a candump -L line .*got '\(1\.000500\) can0 080#ZZ", err), err
    err = results[("replay", "garbage csv")].stderr
    assert "expected python-can's CSV" in err and "got '1,2,3'" in err, err


def test_the_cli_knows_python_cans_log_writers():
    from can.io.logger import MESSAGE_WRITERS

    from gateway.cli.common import LOG_WRITERS
    assert set(LOG_WRITERS) <= set(MESSAGE_WRITERS)
