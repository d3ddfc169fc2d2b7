"""gateway.sdnotify against a real AF_UNIX/SOCK_DGRAM socket standing in for systemd.

See man sd_notify(3): the service manager binds a datagram socket and passes
its address in $NOTIFY_SOCKET ("/path" or "@abstract").
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import tempfile
import uuid

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from gateway import sdnotify
from gateway.sdnotify import SystemdNotifier, WatchdogPolicy, sanitize_value


@contextlib.contextmanager
def fake_systemd(abstract: bool = False):
    """Yield (NOTIFY_SOCKET value, receiving socket) like the service manager's."""
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.settimeout(2.0)
    try:
        if abstract:
            name = f"can-gateway-test-{uuid.uuid4().hex}"
            rx.bind("\0" + name)
            yield "@" + name, rx
        else:
            # Own short directory: sun_path is limited to 108 bytes, which
            # pytest's tmp_path (long test names) can exceed.
            with tempfile.TemporaryDirectory(prefix="sdnotify-") as d:
                path = os.path.join(d, "notify")
                rx.bind(path)
                yield path, rx
    finally:
        rx.close()


def recv_text(rx: socket.socket) -> str:
    return rx.recv(65536).decode("utf-8")


@pytest.fixture(params=[False, True], ids=["path", "abstract"])
def systemd(request):
    with fake_systemd(abstract=request.param) as pair:
        yield pair


# -- messages arrive with the exact text ---------------------------------------


def test_messages_arrive_verbatim(systemd):
    address, rx = systemd
    with SystemdNotifier(environ={"NOTIFY_SOCKET": address}) as n:
        assert n.enabled
        assert n.ready("listening on vcan0")
        assert recv_text(rx) == "READY=1\nSTATUS=listening on vcan0"
        assert n.status("4 wheels, 100 Hz")
        assert recv_text(rx) == "STATUS=4 wheels, 100 Hz"
        assert n.watchdog()
        assert recv_text(rx) == "WATCHDOG=1"
        assert n.stopping("SIGTERM received")
        assert recv_text(rx) == "STOPPING=1\nSTATUS=SIGTERM received"
        assert n.send("RELOADING=1")
        assert recv_text(rx) == "RELOADING=1"
        assert n.errors == 0 and n.last_error is None


def test_notify_fields(systemd):
    address, rx = systemd
    n = SystemdNotifier(address)
    assert n.notify(status="bus error\nretrying", errno=105, ready=True)
    assert recv_text(rx) == "STATUS=bus error retrying\nERRNO=105\nREADY=1"
    assert not n.notify()  # nothing to say: nothing sent
    n.close()


def test_multiline_status_is_one_line(systemd):
    address, rx = systemd
    n = SystemdNotifier(address)
    n.ready("line one\r\nline two\n\0")
    assert recv_text(rx) == "READY=1\nSTATUS=line one line two"
    n.close()


def test_explicit_address_wins_over_environment(systemd):
    address, rx = systemd
    n = SystemdNotifier(address, environ={"NOTIFY_SOCKET": "/nonexistent/notify"})
    assert n.watchdog()
    assert recv_text(rx) == "WATCHDOG=1"
    n.close()


def test_reads_os_environ_by_default(monkeypatch):
    with fake_systemd() as (address, rx):
        monkeypatch.setenv("NOTIFY_SOCKET", address)
        n = SystemdNotifier()
        assert n.enabled and n.address == address
        n.status("hello")
        assert recv_text(rx) == "STATUS=hello"
        n.close()


# -- disabled notifier ------------------------------------------------------------


def test_disabled_without_notify_socket_is_a_noop(monkeypatch):
    def no_sockets(*a, **k):
        raise AssertionError("disabled notifier must not create sockets")

    monkeypatch.setattr(sdnotify.socket, "socket", no_sockets)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    for n in (SystemdNotifier(), SystemdNotifier(environ={}), SystemdNotifier(environ={"NOTIFY_SOCKET": ""})):
        assert not n.enabled
        assert n.ready("x") is False
        assert n.status("x") is False
        assert n.watchdog() is False
        assert n.stopping("x") is False
        assert n.notify(status="x") is False
        assert n.send("READY=1") is False
        assert n.errors == 0
        n.close()


def test_disabled_ignores_watchdog_env():
    n = SystemdNotifier(environ={"WATCHDOG_USEC": "5000000"})
    assert n.watchdog_interval() is None


@pytest.mark.parametrize("address", ["relative/notify", "@", "/", "vsock:2:1234"])
def test_unsupported_address_disables_and_counts(address):
    n = SystemdNotifier(address)
    assert not n.enabled
    assert n.errors == 1
    assert n.ready("x") is False
    assert n.errors == 1


# -- failures never raise ---------------------------------------------------------


def test_vanished_socket_counts_errors():
    with fake_systemd() as (address, rx):
        n = SystemdNotifier(address)
        assert n.ready("up")
        assert recv_text(rx) == "READY=1\nSTATUS=up"
    # the "service manager" is gone (socket closed, file and directory removed)
    assert not os.path.exists(address)
    assert n.watchdog() is False
    assert n.errors == 1
    assert isinstance(n.last_error, OSError)
    assert n.stopping("bye") is False
    assert n.errors == 2
    n.close()


def test_socket_that_never_existed():
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": "@can-gateway-test-nobody-" + uuid.uuid4().hex})
    assert n.enabled
    assert n.watchdog() is False
    assert n.errors == 1 and isinstance(n.last_error, ConnectionRefusedError)
    n.close()


def test_full_queue_does_not_block():
    """Nobody reads: a blocking sendto would hang; non-blocking counts EAGAIN."""
    with fake_systemd() as (address, _rx):
        n = SystemdNotifier(address)
        old = signal.signal(signal.SIGALRM, signal.default_int_handler)
        signal.alarm(10)
        try:
            for _ in range(5000):
                n.status("x" * 200)
                if n.errors:
                    break
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        assert n.errors >= 1
        assert isinstance(n.last_error, BlockingIOError)
        n.close()


# -- watchdog_interval (sd_watchdog_enabled(3) semantics) --------------------------


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
        ({"WATCHDOG_USEC": "200000"}, 0.1),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "abc"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
        ({"WATCHDOG_USEC": "5s"}, None),
        ({"WATCHDOG_USEC": ""}, None),
        ({"WATCHDOG_PID": str(os.getpid())}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(env, expected):
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": "/run/systemd/notify", **env})
    got = n.watchdog_interval()
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected)


# -- WatchdogPolicy ---------------------------------------------------------------


def test_policy_once_per_interval():
    p = WatchdogPolicy(2.5)
    assert p.should_ping(100.0, True)
    assert not p.should_ping(100.0, True)
    assert not p.should_ping(102.4, True)
    assert p.should_ping(102.5, True)
    assert not p.should_ping(103.0, True)


def test_policy_never_while_unhealthy():
    p = WatchdogPolicy(1.0)
    assert not p.should_ping(0.0, False)
    assert not p.should_ping(10.0, False)
    assert p.should_ping(10.5, True)  # healthy again: ping at once
    assert not p.should_ping(20.0, False)
    assert p.should_ping(20.0, True)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan")])
def test_policy_rejects_bad_interval(bad):
    with pytest.raises(ValueError):
        WatchdogPolicy(bad)


@given(
    interval=st.floats(min_value=1e-3, max_value=10.0),
    steps=st.lists(st.tuples(st.floats(min_value=0.0, max_value=5.0), st.booleans()), max_size=200),
)
def test_policy_properties(interval, steps):
    p = WatchdogPolicy(interval)
    now, last = 0.0, None
    for dt, healthy in steps:
        now += dt
        pinged = p.should_ping(now, healthy)
        if not healthy:
            assert not pinged
            continue
        due = last is None or now - last >= interval
        # pings exactly when due: never more often than once per interval,
        # and never skipped while healthy
        assert pinged == due
        if pinged:
            last = now


# -- status text sanitising -------------------------------------------------------

line_breaks = st.sampled_from(["\n", "\r", "\r\n", "\x00", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x85", "\u2028", "\u2029"])
nasty_text = st.lists(st.one_of(st.text(max_size=40), line_breaks), max_size=30).map("".join)


@given(nasty_text)
def test_sanitize_any_text_is_one_line(text):
    s = sanitize_value(text)
    assert "\n" not in s and "\r" not in s and "\x00" not in s
    assert len(s.splitlines()) <= 1
    assert s == s.strip()
    assert len(s) <= sdnotify.MAX_VALUE_CHARS
    assert sanitize_value(s) == s  # idempotent


@given(st.text(st.characters(blacklist_characters="\x00"), max_size=200))
def test_sanitize_keeps_plain_lines(text):
    # already one stripped line without line-break characters: unchanged
    assume(len(f"a{text}a".splitlines()) == 1 and text == text.strip())
    assert sanitize_value(text) == text


def test_sanitize_truncates():
    s = sanitize_value("x" * 10_000)
    assert len(s) == sdnotify.MAX_VALUE_CHARS and s.endswith("...")


@settings(max_examples=50, deadline=None)
@given(nasty_text)
def test_status_datagram_is_two_lines_on_the_wire(text):
    with fake_systemd(abstract=True) as (address, rx):
        with SystemdNotifier(address) as n:
            assert n.ready(text)
            lines = recv_text(rx).split("\n")
    assert lines[0] == "READY=1"
    assert len(lines) == 2 and lines[1].startswith("STATUS=")
    assert "\x00" not in lines[1]
