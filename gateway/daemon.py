"""The asyncio shell around ``GatewayCore``: it only moves frames.

python-can's ``Notifier`` runs on the event loop and hands each received frame
to ``FrameQueue``; the loop passes it to the core and sends what comes back.
When the bus is quiet the loop wakes at the next output tick so outputs keep
flowing (flagged stale).

Receive errors: python-can's asyncio notifier delivers a reader error either
to ``Listener.on_error`` (thread reader) or to the event loop's exception
handler (file-descriptor reader), where an awaiting consumer would hang for
ever. Both paths here put a ``BusFailure`` into the same queue, so the loop
wakes, logs it and ``serve`` returns a non-zero exit code for systemd to
restart the service (``Restart=on-failure``).
"""
from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import can

from .config import GatewayConfig
from .core import GRACE, GatewayCore
from .sdnotify import SystemdNotifier, WatchdogPolicy

log = logging.getLogger("gateway.daemon")

EXIT_OK, EXIT_BUS_FAILURE = 0, 75   # 75 = EX_TEMPFAIL: worth a restart
HEALTHY_INPUT_AGE = 1.0             # s: the watchdog is fed only while inputs arrived this recently


@dataclass
class BusFailure:
    exc: BaseException


class FrameQueue(can.Listener):
    """python-can Listener that feeds an asyncio queue (called on the loop's thread)."""

    def __init__(self, queue: asyncio.Queue, loop: asyncio.AbstractEventLoop):
        self.queue = queue
        self.loop = loop

    def on_message_received(self, msg: can.Message) -> None:
        self.queue.put_nowait(msg)

    def on_error(self, exc: Exception) -> None:
        # may run on the notifier's thread
        self.loop.call_soon_threadsafe(self.queue.put_nowait, BusFailure(exc))


def acceptance_filters(db) -> list[dict]:
    """One filter for all gateway inputs (the DBC groups them in 0x080-0x08F)."""
    from .codec import INPUT_ID_BASE, INPUT_ID_MASK
    return [{"can_id": INPUT_ID_BASE, "can_mask": INPUT_ID_MASK, "extended": False}]


def open_bus(config: GatewayConfig, **kwargs) -> can.BusABC:
    b = config.bus
    opts = dict(interface=b.interface, channel=b.channel, **kwargs)
    if b.interface not in ("virtual", "socketcan"):
        opts.setdefault("bitrate", b.bitrate)
    return can.Bus(**opts)


class Sender:
    """Sends without ever blocking the loop; a full transmit queue drops the frame and counts it."""

    def __init__(self, bus: can.BusABC, recorder=None):
        self.bus = bus
        self.recorder = recorder
        self.sent = 0
        self.dropped = 0

    def __call__(self, msgs) -> None:
        for m in msgs:
            try:
                self.bus.send(m, timeout=0)
                self.sent += 1
                if self.recorder is not None:
                    self.recorder(m)
            except can.CanError as exc:
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    log.warning("transmit queue full, %d frames dropped (%s)", self.dropped, exc)


async def serve(core: GatewayCore, bus: can.BusABC, stop: asyncio.Event, *, recorder=None,
                notifier: SystemdNotifier | None = None, on_outputs=None) -> int:
    """Run until ``stop`` is set (exit 0) or the bus fails (non-zero)."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()
    listener = FrameQueue(queue, loop)
    previous_handler = loop.get_exception_handler()

    def loop_errors(lp, context):
        exc = context.get("exception")
        if isinstance(exc, (can.CanError, OSError)):
            queue.put_nowait(BusFailure(exc))
        elif previous_handler is not None:
            previous_handler(lp, context)
        else:
            lp.default_exception_handler(context)

    loop.set_exception_handler(loop_errors)
    from .socketcan import prepare
    kernel_drops = prepare(bus)     # SocketCAN: receive buffer for the worst burst, kernel drop counter
    rx = can.Notifier(bus, [listener], loop=loop)
    send = Sender(bus, recorder)
    sd = notifier or SystemdNotifier()
    wd_interval = sd.watchdog_interval()
    watchdog = WatchdogPolicy(wd_interval) if wd_interval else None
    ready = False
    last_input = None
    next_status = time.monotonic() + 1.0
    stop_wait = asyncio.ensure_future(stop.wait())
    code = EXIT_OK
    core.start_clock(time.time())   # outputs flow from start-up, flagged, even before any input arrives
    flush = getattr(recorder, "flush", None)
    try:
        while not stop.is_set():
            due = core.next_due()
            timeout = 0.1 if due is None else min(0.1, max(0.0, due + GRACE - time.time()))
            get = asyncio.ensure_future(queue.get())
            done, _ = await asyncio.wait({get, stop_wait}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if get not in done:
                get.cancel()
                outs = core.on_time(time.time())
            else:
                item = get.result()
                if isinstance(item, BusFailure):
                    log.error("CAN bus failure: %s; exiting so the service manager can restart", item.exc)
                    code = EXIT_BUS_FAILURE
                    break
                if recorder is not None:
                    recorder(item)
                outs = core.on_message(item)
                if core.stats.accepted:
                    last_input = time.monotonic()
                    if not ready:
                        ready = True
                        sd.ready("inputs flowing")
                        log.info("inputs flowing; ready")
            if outs:
                send(outs)
                if on_outputs is not None:
                    on_outputs(outs)
            if flush is not None:
                flush()
            now = time.monotonic()
            if watchdog is not None and watchdog.should_ping(
                    now, last_input is not None and now - last_input < HEALTHY_INPUT_AGE):
                sd.watchdog()
            if now >= next_status:
                next_status = now + 1.0
                if kernel_drops is not None:
                    dropped = kernel_drops.poll()
                    if dropped:
                        core.report_lost(dropped)
                        log.warning("kernel dropped %d received frames (receive buffer full)", dropped)
                core.report_tx_dropped(send.dropped)
                sd.status(status_line(core, send))
    finally:
        stop_wait.cancel()
        sd.stopping("stopping")
        if flush is not None:
            flush()
        rx.stop()
        loop.set_exception_handler(previous_handler)
        c = core.counters()
        log.info("stopped: received %d, accepted %d, rejected %s, lost %d, sent %d, tx dropped %d",
                 c["received"], c["accepted"], c["rejected"] or "{}", c["lost_input_frames"], send.sent,
                 send.dropped)
    return code


def status_line(core: GatewayCore, send: Sender | None = None) -> str:
    c = core.counters()
    t = core.last_time()
    faults = ",".join(f"{w}:{p.faults.code(t).name}" for w, p in core.wheels.items() if p.faults.active(t)) or "none"
    return (f"rx {c['received']} rejected {sum(c['rejected'].values())} lost {c['lost_input_frames']} "
            f"tx {send.sent if send else sum(c['sent'].values())} faults {faults}")
