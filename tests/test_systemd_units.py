"""The systemd units in systemd/ and the example configuration.

`systemd-analyze verify` and `systemd-analyze security --offline=yes` work on
unit files without a running service manager (they do not need systemd as
PID 1; in the development container PID 1 is not systemd at all).  The unit
verification is the check that matters, so a missing systemd-analyze (or a
missing program a unit runs) fails these tests, it never skips them:
scripts/test installs the Debian packages in scripts/host-packages.txt first.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "systemd"
GATEWAY_UNIT = UNITS / "can-gateway@.service"
VCAN_UNIT = UNITS / "vcan@.service"
EXAMPLE_TOML = UNITS / "can-gateway.example.toml"
INSTALLED_BINARY = "/usr/local/bin/can-gateway"
#: program -> Debian package, for every program the host tests run (scripts/host-packages installs them)
HOST_PACKAGES = REPO / "scripts" / "host-packages.txt"

#: Exposure score `systemd-analyze security` must stay at or below (0..10;
#: systemd calls < 2 "SAFE"/"OK").  The unit scores 0.9 on systemd 252.
SECURITY_THRESHOLD = 1.5

#: Exposures we accept, by their json_field, and why.  Any other item that
#: `security` flags fails the test, so loosening the sandbox is a visible change.
ACCEPTED_EXPOSURES = {
    "PrivateNetwork": "a private network namespace would hide the CAN interface",
    "RestrictAddressFamilies_OTHER": "AF_CAN counts as 'exotic'; it is the bus",
    "RestrictAddressFamilies_AF_UNIX": "sd_notify and the journal",
    "RestrictAddressFamilies_AF_NETLINK": "interface state (rtnetlink)",
    "RootDirectoryOrRootImage": "runs from the host's Python installation",
    "DeviceAllow": "ProtectClock= itself adds char-rtc:r",
    "UMask": "0027 on purpose: recordings are group-readable",
    "MemoryDenyWriteExecute": "numba's JIT (the compiled engine) needs writable-then-executable memory",
}

#: Lines of `systemd-analyze verify` stderr that are environment-only and
#: therefore ignored.  Deliberately empty: on systemd 252 both units verify
#: with no output at all, and verify exits 0 on many problems (unknown keys,
#: unparsable values) that only show up on stderr.
VERIFY_STDERR_IGNORE: list[re.Pattern[str]] = []

def host_packages() -> dict[str, str]:
    """scripts/host-packages.txt as {program path: Debian package}."""
    table = {}
    for line in HOST_PACKAGES.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            path, package = line.split()[:2]
            table[path] = package
    return table


@pytest.fixture(scope="session")
def systemd_analyze() -> str:
    """The path of systemd-analyze; the test fails (not skips) without it."""
    found = shutil.which("systemd-analyze")
    if found is None:
        pytest.fail("systemd-analyze is not installed (Debian package systemd; as root scripts/test installs it"
                    " with scripts/host-packages)", pytrace=False)
    return found


def analyze(tool: str, *args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, SYSTEMD_PAGER="cat", SYSTEMD_COLORS="0", LC_ALL="C.UTF-8")
    return subprocess.run([tool, "--no-pager", *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=120)


def real_console_script() -> str:
    """The installed `can-gateway` script if there is one, else /bin/true."""
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    return shutil.which("can-gateway", path=path) or "/bin/true"


def man_check_args() -> list[str]:
    """Check Documentation=man:... only where man pages are installed.

    Whether e.g. systemd.exec(5) is installed is a property of the machine
    (slim images drop /usr/share/man), not of the unit.
    """
    man = shutil.which("man")
    if man and subprocess.run([man, "-w", "systemd.exec.5"], capture_output=True).returncode == 0:
        return []
    return ["--man=no"]


@pytest.fixture
def unit_dir(tmp_path: Path) -> Path:
    """Copies of the units, ExecStart's /usr/local/bin/can-gateway replaced.

    `verify` insists that ExecStart's binary is executable and `--root=`
    does not help (it then also wants the whole unit tree, sysinit.target
    etc., under that root), so the test points it at a binary that exists.
    """
    text = GATEWAY_UNIT.read_text()
    assert text.count(f"ExecStart={INSTALLED_BINARY} ") == 1
    (tmp_path / GATEWAY_UNIT.name).write_text(text.replace(f"ExecStart={INSTALLED_BINARY} ", f"ExecStart={real_console_script()} "))
    shutil.copy(VCAN_UNIT, tmp_path / VCAN_UNIT.name)
    return tmp_path


def parse_unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """Minimal unit-file reader: {section: {key: [values in order]}}."""
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        assert current is not None, f"{path.name}: {raw!r} outside a section"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def verify_problems(result: subprocess.CompletedProcess[str]) -> list[str]:
    return [
        line for line in result.stderr.splitlines() if line.strip() and not any(p.search(line) for p in VERIFY_STDERR_IGNORE)
    ]


# -- systemd-analyze verify -------------------------------------------------------


@pytest.mark.parametrize("instance", ["can-gateway@can0.service", "can-gateway@vcan0.service", "vcan@vcan0.service"])
def test_verify_clean(systemd_analyze: str, unit_dir: Path, instance: str):
    # A path to "<template>@<instance>.service" makes verify instantiate the
    # template found in the same directory.
    result = analyze(systemd_analyze, "verify", *man_check_args(), str(unit_dir / instance))
    print(result.stdout, result.stderr, sep="\n")
    assert result.returncode == 0, result.stderr
    assert verify_problems(result) == []


def test_verify_catches_what_exit_status_does_not(systemd_analyze: str, tmp_path: Path):
    """Control: a typo'd key still exits 0, so stderr is what the test must read."""
    text = GATEWAY_UNIT.read_text().replace("WatchdogSec=5s", "WatchdogSecs=5s")
    text = text.replace(f"ExecStart={INSTALLED_BINARY} ", "ExecStart=/bin/true ")
    (tmp_path / GATEWAY_UNIT.name).write_text(text)
    result = analyze(systemd_analyze, "verify", "--man=no", str(tmp_path / "can-gateway@can0.service"))
    assert result.returncode == 0
    assert any("WatchdogSecs" in line for line in verify_problems(result))


# -- systemd-analyze security -----------------------------------------------------


def test_security_exposure(systemd_analyze: str):
    unit = str(UNITS / "can-gateway@vcan0.service")  # instantiated from the template
    result = analyze(systemd_analyze, "security", "--offline=yes", unit)
    print(result.stdout)
    assert result.returncode == 0, result.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?) (\w+)", result.stdout)
    assert m, result.stdout
    score = float(m.group(1))
    print(f"systemd-analyze security exposure: {score} {m.group(2)} (threshold {SECURITY_THRESHOLD})")
    assert score <= SECURITY_THRESHOLD

    items = json.loads(analyze(systemd_analyze, "security", "--offline=yes", "--json=short", unit).stdout)
    exposed = {i["json_field"]: i["description"] for i in items if not i["set"] and float(i["exposure"] or 0) > 0}
    unexpected = {k: v for k, v in exposed.items() if k not in ACCEPTED_EXPOSURES}
    assert unexpected == {}


# -- the unit's contract ------------------------------------------------------------

REQUIRED_SERVICE = {
    "Type": "notify",
    "NotifyAccess": "main",
    "WatchdogSec": "5s",
    "Restart": "on-failure",
    "RestartSec": "1s",
    "DynamicUser": "yes",
    "RestrictAddressFamilies": "AF_CAN AF_UNIX AF_NETLINK",
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "PrivateDevices": "yes",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectKernelLogs": "yes",
    "ProtectControlGroups": "yes",
    "ProtectClock": "yes",
    "ProtectHostname": "yes",
    "RestrictNamespaces": "yes",
    "LockPersonality": "yes",
    "RestrictRealtime": "yes",
    "RestrictSUIDSGID": "yes",
    "SystemCallArchitectures": "native",
    "CapabilityBoundingSet": "",
    "UMask": "0027",
}


def test_gateway_unit_contract():
    unit = parse_unit(GATEWAY_UNIT)
    service = unit["Service"]
    for key, value in REQUIRED_SERVICE.items():
        assert service.get(key) == [value], key
    assert "@system-service" in service["SystemCallFilter"]
    assert "PrivateNetwork" not in service  # would hide the CAN interface
    assert "MemoryDenyWriteExecute" not in service  # numba's JIT: test_memory_deny_write_execute_stops_the_jit
    assert service["ExecStart"] == [
        f"{INSTALLED_BINARY} run --interface socketcan --channel %i --config /etc/can-gateway/%i.toml"
    ]
    assert service["StateDirectory"][0].split("/")[0] == "can-gateway"
    assert service["LogsDirectory"][0].split("/")[0] == "can-gateway"
    assert unit["Unit"]["BindsTo"] == ["sys-subsystem-net-devices-%i.device"]
    assert "sys-subsystem-net-devices-%i.device" in unit["Unit"]["After"]


def test_vcan_unit_contract():
    unit = parse_unit(VCAN_UNIT)
    service = unit["Service"]
    assert service["Type"] == ["oneshot"]
    assert service["RemainAfterExit"] == ["yes"]
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    for line in service["ExecStart"] + service["ExecStop"]:
        binary = shlex.split(line.lstrip("-"))[0]
        assert binary in ("/usr/sbin/ip", "/usr/sbin/modprobe", "/bin/sh"), line
    for binary in ("/usr/sbin/ip", "/usr/sbin/modprobe", "/bin/sh"):
        if Path("/etc/debian_version").exists():
            assert os.access(binary, os.X_OK), f"{binary} is not installed (scripts/host-packages installs it)"


def unit_programs() -> set[str]:
    """Every program a unit in systemd/ runs, except the gateway itself."""
    programs = set()
    for unit in (GATEWAY_UNIT, VCAN_UNIT):
        service = parse_unit(unit)["Service"]
        for key in ("ExecStartPre", "ExecStart", "ExecStartPost", "ExecReload", "ExecStop", "ExecStopPost"):
            for line in service.get(key, []):
                programs.add(shlex.split(line.lstrip("-@:+!"))[0])
    return programs - {INSTALLED_BINARY}


def test_host_packages_cover_every_program_the_units_run():
    """What verify needs executable, scripts/host-packages installs; a unit that runs a new program
    fails here until the program's package is in the table (as kmod was missing on a fresh machine)."""
    table = host_packages()
    assert unit_programs() <= set(table), unit_programs() - set(table)
    assert "/usr/bin/systemd-analyze" in table


def test_host_packages_are_installed_and_ship_the_programs():
    """Each program in the table is there, and (where dpkg is) comes from the package named for it."""
    dpkg_query = shutil.which("dpkg-query")
    for path, package in host_packages().items():
        assert os.access(path, os.X_OK), f"{path} is not installed (Debian package {package}: scripts/host-packages)"
        if dpkg_query is None:
            continue
        # merged /usr: dpkg records /sbin/ip, the units name /usr/sbin/ip
        owners = [subprocess.run([dpkg_query, "-S", p], capture_output=True, text=True).stdout
                  for p in (path, path.removeprefix("/usr"))]
        assert any(re.search(rf"^{re.escape(package)}(:\S+)?: ", out, re.M) for out in owners), (path, package, owners)


@pytest.mark.parametrize("exists", [False, True], ids=["missing", "exists"])
def test_vcan_adds_interface_only_if_missing(tmp_path: Path, exists: bool):
    """Run the unit's `ip link add` line with `ip` replaced by a recording stub."""
    log = tmp_path / "ip.log"
    stub = tmp_path / "ip"
    stub.write_text(
        textwrap.dedent(
            f"""\
            #!/bin/sh
            echo "$*" >> {log}
            [ "$1 $2" = "link show" ] && exit {0 if exists else 1}
            exit 0
            """
        )
    )
    stub.chmod(0o755)
    (line,) = [line for line in parse_unit(VCAN_UNIT)["Service"]["ExecStart"] if "type vcan" in line]
    # what systemd does before exec: %i specifier, "$$" -> "$", then split
    line = line.replace("%i", "vcan0").replace("$$", "$").replace("/usr/sbin/ip", str(stub))
    subprocess.run(shlex.split(line), check=True, timeout=10)
    calls = log.read_text().splitlines()
    assert calls[0] == "link show dev vcan0"
    assert calls[1:] == ([] if exists else ["link add dev vcan0 type vcan"])


# -- the sandbox's syscall filters with numpy/scipy/numba ------------------------------

# seccomp filter equivalent to the unit's SystemCallFilter=~@resources with
# SystemCallErrorNumber=EPERM, and with argv[1] == "mdwe" also to
# MemoryDenyWriteExecute=yes (x86-64: EPERM for mmap(PROT_WRITE|PROT_EXEC),
# mprotect/pkey_mprotect(PROT_EXEC), shmat(SHM_EXEC), as systemd 252 does it).
# Then import and exercise the daemon's dependencies under it.
MDWE_SCRIPT = r"""
import ctypes, mmap, struct, sys
MDWE = sys.argv[1] == "mdwe"
libc = ctypes.CDLL(None, use_errno=True)
ALLOW, EPERM = 0x7FFF0000, 0x00050001
LD, JEQ, JSET, AND, RET = 0x20, 0x15, 0x45, 0x54, 0x06
MMAP, MPROTECT, PKEY_MPROTECT, SHMAT = 9, 10, 329, 30
# @resources on x86-64: setpriority setrlimit sched_setparam sched_setscheduler
# sched_setaffinity mbind set_mempolicy ioprio_set migrate_pages move_pages
# sched_setattr set_mempolicy_home_node
RESOURCES = [141, 160, 142, 144, 203, 237, 238, 251, 256, 279, 314, 450]
# (code, jump-if-true label, jump-if-false label, k); labels resolved below
asm = [("arch", LD, None, None, 4), (None, JEQ, None, "allow", 0xC000003E), (None, LD, None, None, 0)]
if MDWE:
    asm += [(None, JEQ, "mmap", None, MMAP), (None, JEQ, "mprot", None, MPROTECT),
            (None, JEQ, "mprot", None, PKEY_MPROTECT), (None, JEQ, "shmat", None, SHMAT)]
asm += [(None, JEQ, "deny", None, nr) for nr in RESOURCES]
asm += [(None, RET, None, None, ALLOW),
        ("mmap", LD, None, None, 32), (None, AND, None, None, 6), (None, JEQ, "deny", "allow", 6),
        ("mprot", LD, None, None, 32), (None, JSET, "deny", "allow", 4),
        ("shmat", LD, None, None, 32), (None, JSET, "deny", "allow", 0o100000),
        ("allow", RET, None, None, ALLOW), ("deny", RET, None, None, EPERM)]
where = {a[0]: n for n, a in enumerate(asm) if a[0]}
rel = lambda n, label: 0 if label is None else where[label] - n - 1
prog = b"".join(struct.pack("HBBI", c, rel(n, t), rel(n, f), k) for n, (_, c, t, f, k) in enumerate(asm))
buf = ctypes.create_string_buffer(prog)
class Fprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.c_void_p)]
fprog = Fprog(len(asm), ctypes.cast(buf, ctypes.c_void_p))
if libc.prctl(38, 1, 0, 0, 0) != 0 or libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:
    print("SKIP seccomp unavailable, errno", ctypes.get_errno()); sys.exit(0)
if MDWE:
    try:
        mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
        sys.exit("filter not active: W+X mmap allowed")
    except OSError:
        pass
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    page = libc.mmap(None, 4096, 3, 0x22, -1, 0)
    if libc.mprotect(ctypes.c_void_p(page), 4096, 5) == 0:
        sys.exit("filter not active: mprotect(PROT_EXEC) allowed")
try:
    import os; os.sched_setaffinity(0, os.sched_getaffinity(0))
    sys.exit("filter not active: sched_setaffinity allowed")
except PermissionError:
    pass

import asyncio, tomllib
import numpy as np
import scipy, scipy.signal, scipy.linalg, scipy.optimize, scipy.interpolate, scipy.integrate, scipy.stats
import can, can.interfaces.socketcan, cantools
import gateway.sdnotify
a = np.random.default_rng(0).standard_normal((200, 200))
np.linalg.eigvals(a); scipy.linalg.solve(a, np.ones(200)); np.fft.rfft(np.ones(4096))
b, c = scipy.signal.butter(4, 0.1); scipy.signal.lfilter(b, c, np.ones(1000)); scipy.signal.sosfilt(scipy.signal.butter(4, 0.1, output="sos"), np.ones(100))
scipy.integrate.quad(lambda x: x * x, 0, 1); scipy.optimize.minimize(lambda x: (x ** 2).sum(), np.ones(3))
scipy.interpolate.CubicSpline(np.arange(10), np.arange(10) ** 2)(2.5)
assert ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)(lambda x: x + 1)(1) == 2
import numba
assert numba.njit(lambda x: x + 1)(1) == 2  # a fresh JIT compile, not only the cache
cantools.database.load_file(sys.argv[2]) if len(sys.argv) > 2 else None
print("OK")
"""


X86_64_LINUX = pytest.mark.skipif(
    not (sys.platform == "linux" and platform.machine() == "x86_64"), reason="seccomp filter written for x86-64 Linux"
)


def run_under_filter(mode: str) -> subprocess.CompletedProcess[str]:
    dbc = REPO / "dbc" / "wheel_gateway.dbc"
    args = [sys.executable, "-c", MDWE_SCRIPT, mode] + ([str(dbc)] if dbc.exists() else [])
    result = subprocess.run(args, capture_output=True, text=True, cwd=REPO, timeout=300)
    print(result.stdout, result.stderr)
    assert not result.stdout.startswith("SKIP"), result.stdout  # seccomp is there on any Linux the unit runs on
    return result


@X86_64_LINUX
def test_resources_filter_numpy_scipy_numba():
    """The daemon's dependencies, the compiled engine included, work under the unit's ~@resources filter."""
    result = run_under_filter("resources")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().endswith("OK")


@X86_64_LINUX
def test_memory_deny_write_execute_stops_the_jit():
    """Why the unit has no MemoryDenyWriteExecute=yes: under it the gateway cannot even be imported.
    Should this pass one day (the JIT gone), put MemoryDenyWriteExecute=yes back in the unit."""
    result = run_under_filter("mdwe")
    assert result.returncode != 0
    assert "cannot allocate executable memory" in result.stderr, result.stderr


# -- example configuration ------------------------------------------------------------

def _schema():
    """The keys the gateway accepts (gateway.config), so the example cannot fall behind them."""
    from gateway.config import BUS_KEYS, KEYS
    return set(BUS_KEYS), set(KEYS)


BUS_KEYS, WHEEL_KEYS = _schema()


def test_example_toml():
    with EXAMPLE_TOML.open("rb") as f:
        config = tomllib.load(f)
    assert set(config) == {"bus", "wheels"}
    bus = config["bus"]
    assert {"interface", "channel"} <= set(bus) <= BUS_KEYS
    assert bus["interface"] == "socketcan" and isinstance(bus["channel"], str)
    assert set(config["wheels"]) == {"FL", "FR", "RL", "RR"}
    assert set(config["wheels"]["FL"]) == WHEEL_KEYS     # the documented wheel sets every key
    for name, wheel in config["wheels"].items():
        assert set(wheel) <= WHEEL_KEYS, name
        assert wheel["sensors"] in ("sincos", "encoder", "sincos+encoder")
        assert isinstance(wheel["periods"], int) and wheel["periods"] >= 1
        assert isinstance(wheel["ppr"], int) and wheel["ppr"] >= 1
        assert isinstance(wheel["radius"], float) and 0.05 < wheel["radius"] < 2.0
        assert isinstance(wheel["estimator"], str) and wheel["estimator"]
        assert 1 <= wheel["output-rate"] <= 500


def test_example_toml_documents_every_key():
    """Every key (commented-out dbc included) has a comment line above it in [bus]/[wheels.FL]."""
    text = EXAMPLE_TOML.read_text()
    for key in [*sorted(BUS_KEYS), *sorted(WHEEL_KEYS)]:
        # a comment right above it, or above the group of related keys it belongs to
        m = re.search(rf"^#[^\n]*\n(?:[a-z-]+ = [^\n]*\n)*(# )?{re.escape(key)} = ", text, re.M)
        assert m, f"{key} has no comment"
    from gateway.estimators import ESTIMATORS
    for name in ESTIMATORS:
        assert f'"{name}"' in text, f"estimator {name} not named in the example"


def test_example_toml_accepted_by_gateway_config():
    """The example must also pass the daemon's own validation (gateway.config)."""
    from gateway.config import load_config_file

    cfg = load_config_file(EXAMPLE_TOML)
    assert set(cfg.wheels) == {"FL", "FR", "RL", "RR"}
    assert cfg.bus.interface == "socketcan"
