"""A Linux timerfd on the bus clock: wakes the daemon's loop at an absolute instant, to the microsecond.

Why: the output ticks are instants of the bus clock (the kernel's CLOCK_REALTIME receive stamps), and the
loop must wake just after one to drain the frame that decides it. asyncio's own timers go through
``epoll_wait``, whose time-out is whole milliseconds rounded up, so a tick would wait up to 1 ms more; a
second, precise ``time.sleep`` after an early epoll wake costs a second wake-up per tick (about 50-150 us of
CPU each on a virtual machine). A timerfd armed at the absolute tick instant (``TFD_TIMER_ABSTIME``) is one
readable file descriptor for the loop's selector: one wake-up, on time. Python has ``os.timerfd_create`` only
from 3.13, so this calls libc through ctypes (``timerfd_create(2)``, ``timerfd_settime(2)``).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys

CLOCK_REALTIME = 0
TFD_NONBLOCK = os.O_NONBLOCK
TFD_CLOEXEC = os.O_CLOEXEC
TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.timerfd_create.argtypes = (ctypes.c_int, ctypes.c_int)
        libc.timerfd_settime.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec),
                                         ctypes.POINTER(_Itimerspec))
        return libc
    except (OSError, AttributeError):
        return None


class RealtimeTimer:
    """One-shot timer on CLOCK_REALTIME as a non-blocking file descriptor: ``arm(t)`` makes it readable at the
    absolute instant ``t`` (seconds since the epoch, as ``time.time()`` and frame time stamps); ``clear()``
    consumes an expiry. Raises OSError where the kernel or libc has no timerfd (then the loop uses its own
    timers)."""

    def __init__(self):
        self._lib = _libc()
        if self._lib is None:
            raise OSError("timerfd is not available on this platform")
        fd = self._lib.timerfd_create(CLOCK_REALTIME, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        self.fd = fd
        self._spec = _Itimerspec()
        self._ref = ctypes.byref(self._spec)
        self.armed_at = math.nan

    def fileno(self) -> int:
        return self.fd

    def arm(self, t: float) -> None:
        """Expire once at absolute time ``t`` (an instant already past expires at once)."""
        sec = max(math.floor(t), 0)
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = min(max(int((t - sec) * 1e9), 0 if sec else 1), 999_999_999)  # 0.0 disarms
        if self._lib.timerfd_settime(self.fd, TFD_TIMER_ABSTIME, self._ref, None) < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")
        self.armed_at = t

    def disarm(self) -> None:
        self._spec.it_value.tv_sec = self._spec.it_value.tv_nsec = 0
        self._lib.timerfd_settime(self.fd, 0, self._ref, None)
        self.armed_at = math.nan

    def clear(self) -> int:
        """Consume the expiry count (0 when it has not expired): leaves the descriptor unreadable."""
        try:
            return int.from_bytes(os.read(self.fd, 8), sys.byteorder)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def realtime_timer() -> RealtimeTimer | None:
    """A RealtimeTimer, or None where timerfd is missing (not Linux)."""
    try:
        return RealtimeTimer()
    except OSError:
        return None
