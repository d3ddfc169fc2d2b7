"""Fixtures for tests that need a real SocketCAN ``vcan`` interface.

These tests are marked ``vcan`` and deselected by the normal run (pyproject's
``addopts = "-m 'not vcan'"``).  Run them with ``tools/vcan-harness``, which
finds or boots a kernel with vcan, creates the interface and exports
``GATEWAY_VCAN=<ifname>`` (and ``GATEWAY_VCAN2`` for a second one when it could
create it).
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
from pathlib import Path

import pytest

# Make the sibling helper module ``rxq`` importable whatever pytest's
# import mode is (tests/ has no __init__.py).
_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)

_REPORT_KEY = pytest.StashKey[list]()


def _check_interface(name: str) -> None:
    """Fail (not skip) when the harness promised an interface that is not usable."""
    if not os.path.exists(f"/sys/class/net/{name}"):
        pytest.fail(f"GATEWAY_VCAN={name} but /sys/class/net/{name} does not exist")
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        pytest.fail(f"GATEWAY_VCAN={name} but this kernel cannot open a CAN socket: {exc}")
    with s:
        s.bind((name,))


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """Name of the vcan interface to use (from $GATEWAY_VCAN)."""
    name = os.environ.get("GATEWAY_VCAN")
    if not name:
        pytest.skip("GATEWAY_VCAN is not set (run the vcan tests through tools/vcan-harness)")
    _check_interface(name)
    return name


@pytest.fixture(scope="session")
def vcan_channel2() -> str:
    """A second vcan interface (from $GATEWAY_VCAN2), for gateway in/out tests."""
    name = os.environ.get("GATEWAY_VCAN2")
    if not name:
        pytest.skip("GATEWAY_VCAN2 is not set (the harness could not create a second vcan)")
    _check_interface(name)
    return name


@pytest.fixture
def can_bus(vcan_channel):
    """Factory for python-can socketcan buses on the vcan; all closed after the test."""
    import can

    buses = []

    def make(**kwargs):
        bus = can.Bus(interface="socketcan", channel=kwargs.pop("channel", vcan_channel), **kwargs)
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


@pytest.fixture
def require_tool():
    """``require_tool("candump")`` -> absolute path, or skip if not installed."""

    def find(name: str) -> str:
        path = shutil.which(name)
        if path is None:
            pytest.skip(f"{name} not found (install Debian's can-utils; tools/setup-vcan-vm does)")
        return path

    return find


@pytest.fixture
def vcan_report(request):
    """Record a measurement line; all of them are printed in the terminal summary."""
    lines = request.config.stash.setdefault(_REPORT_KEY, [])

    def record(text: str) -> None:
        lines.append(f"{request.node.name}: {text}")

    return record


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    lines = config.stash.get(_REPORT_KEY, [])
    if lines:
        terminalreporter.section("vcan measurements")
        for line in lines:
            terminalreporter.write_line(line)
