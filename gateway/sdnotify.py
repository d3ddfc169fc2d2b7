"""The systemd ``sd_notify`` protocol, standard library only.

See ``man sd_notify(3)`` (and ``man systemd.service(5)`` for ``Type=notify``,
``NotifyAccess=`` and ``WatchdogSec=``).  The protocol is tiny: the service
manager passes the address of an ``AF_UNIX`` ``SOCK_DGRAM`` socket in
``$NOTIFY_SOCKET``; the service sends it datagrams made of newline-separated
``VARIABLE=value`` assignments such as ``READY=1``, ``STATUS=...``,
``WATCHDOG=1`` and ``STOPPING=1``.  The address is either a filesystem path
(starting with ``/``) or a Linux abstract-namespace name (starting with ``@``,
which stands for the leading NUL byte).

No dependency on the ``systemd`` Python package, and nothing here can raise
into the daemon: a missing ``$NOTIFY_SOCKET`` turns the notifier into a silent
no-op (:attr:`SystemdNotifier.enabled` is False) and a failed send is counted
in :attr:`SystemdNotifier.errors`.

:class:`WatchdogPolicy` is the pure decision "send ``WATCHDOG=1`` now?", kept
apart from the I/O so the daemon (which knows whether inputs are flowing and
the loop is not stalled) can be tested without a socket.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["SystemdNotifier", "WatchdogPolicy", "sanitize_value"]

log = logging.getLogger(__name__)

#: systemd drops notification datagrams of PIPE_BUF (4096) bytes or more
#: (``NOTIFY_BUFFER_MAX`` in the service manager); keep values well below.
MAX_VALUE_CHARS = 512


def sanitize_value(text: object, limit: int = MAX_VALUE_CHARS) -> str:
    """Make *text* safe as one ``VARIABLE=value`` assignment of sd_notify(3).

    An assignment ends at the newline, so the value must be a single line:
    every line break (``\\n``, ``\\r``, and the other separators
    :meth:`str.splitlines` knows) becomes one space, NUL bytes are dropped,
    surrounding whitespace is stripped and the result is capped at *limit*
    characters.
    """
    s = str(text).replace("\x00", "")
    s = " ".join(part.strip() for part in s.splitlines() if part.strip())
    s = s.strip()
    if len(s) > limit:
        s = s[: max(limit - 3, 0)].rstrip() + "..."
    return s


def _parse_address(address: str) -> bytes | None:
    """``$NOTIFY_SOCKET`` -> ``sockaddr_un`` path bytes, None if unsupported.

    sd_notify(3): "/path" is a filesystem socket, "@name" an abstract one.
    """
    if len(address) < 2:
        return None
    if address[0] == "@":
        return b"\x00" + os.fsencode(address[1:])
    if address[0] == "/":
        return os.fsencode(address)
    return None  # e.g. vsock: addresses (systemd >= 254) are not supported


class SystemdNotifier:
    """Send sd_notify(3) messages to the service manager.

    ``address`` defaults to ``environ["NOTIFY_SOCKET"]``.  Without an address
    (not started by systemd, or ``Type=`` other than notify) every method is a
    silent no-op and :attr:`enabled` is False.  An address that is neither a
    path nor ``@abstract`` also disables the notifier, logs a warning and
    counts one error.

    Sends are single non-blocking datagrams on one ``AF_UNIX``/``SOCK_DGRAM``
    socket kept open for the notifier's lifetime; any ``OSError`` (socket gone,
    manager's queue full, ...) increments :attr:`errors`, is remembered in
    :attr:`last_error` and is never raised.  Methods return True when the
    datagram was handed to the kernel.
    """

    def __init__(self, address: str | None = None, environ: Mapping[str, str] = os.environ) -> None:
        self._environ = environ
        self.errors = 0
        self.last_error: OSError | None = None
        self._sock: socket.socket | None = None
        if address is None:
            address = environ.get("NOTIFY_SOCKET") or None
        self.address = address
        self._sockaddr = _parse_address(address) if address else None
        if address and self._sockaddr is None:
            self.errors += 1
            log.warning("NOTIFY_SOCKET=%r is not a path or @abstract address; sd_notify disabled", address)

    @property
    def enabled(self) -> bool:
        return self._sockaddr is not None

    # -- transport ---------------------------------------------------------

    def send(self, text: str) -> bool:
        """Send *text* verbatim as one datagram (sd_notify(3) message)."""
        if self._sockaddr is None:
            return False
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
                self._sock = sock
            self._sock.sendto(text.encode("utf-8", "replace"), self._sockaddr)
            return True
        except OSError as exc:
            self.errors += 1
            self.last_error = exc
            log.debug("sd_notify send failed: %s", exc)
            return False

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=value`` lines, one per keyword (``status="x"`` -> ``STATUS=x``).

        Values are made single-line with :func:`sanitize_value`; booleans are
        sent as ``1``/``0``.
        """
        if not fields:
            return False
        lines = []
        for key, value in fields.items():
            if isinstance(value, bool):
                value = int(value)
            lines.append(f"{key.upper()}={sanitize_value(value)}")
        return self.send("\n".join(lines))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> SystemdNotifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the messages the gateway uses ---------------------------------------

    def ready(self, status: str) -> bool:
        """``READY=1`` + ``STATUS=``: start-up finished (``Type=notify``)."""
        return self.send(f"READY=1\nSTATUS={sanitize_value(status)}")

    def status(self, text: str) -> bool:
        """``STATUS=``: free-form one-line state shown by ``systemctl status``."""
        return self.send(f"STATUS={sanitize_value(text)}")

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: keep-alive ping for ``WatchdogSec=``."""
        return self.send("WATCHDOG=1")

    def stopping(self, status: str) -> bool:
        """``STOPPING=1`` + ``STATUS=``: shutdown has begun."""
        return self.send(f"STOPPING=1\nSTATUS={sanitize_value(status)}")

    def watchdog_interval(self) -> float | None:
        """Seconds between ``WATCHDOG=1`` pings, or None if no watchdog.

        Like ``sd_watchdog_enabled(3)``: ``$WATCHDOG_USEC`` must be a positive
        integer and ``$WATCHDOG_PID``, if set, must be our PID.  Returns half
        the timeout, as sd_watchdog_enabled(3) recommends.  Also None when the
        notifier is disabled, since pings would go nowhere.
        """
        if not self.enabled:
            return None
        try:
            usec = int(self._environ.get("WATCHDOG_USEC", ""))
        except ValueError:
            return None
        if usec <= 0:
            return None
        pid = self._environ.get("WATCHDOG_PID")
        if pid is not None:
            try:
                if int(pid) != os.getpid():
                    return None
            except ValueError:
                return None
        return usec / 2 / 1e6


class WatchdogPolicy:
    """Decide when to send ``WATCHDOG=1`` (sd_notify(3)); no I/O, no clock.

    :meth:`should_ping` returns True at most once per *interval_s* and only
    while the caller reports healthy, so a stalled or starved daemon stops
    pinging and systemd's ``WatchdogSec=`` restarts it.  *now* must come from
    a monotonic clock.
    """

    def __init__(self, interval_s: float) -> None:
        if not interval_s > 0:
            raise ValueError(f"watchdog interval must be > 0, got {interval_s!r}")
        self.interval_s = float(interval_s)
        self._last: float | None = None

    def should_ping(self, now: float, healthy: bool) -> bool:
        if not healthy:
            return False
        if self._last is not None and now - self._last < self.interval_s:
            return False
        self._last = now
        return True
