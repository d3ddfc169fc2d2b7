"""The asyncio shell around ``GatewayCore``: it only moves frames.

python-can's ``Notifier`` runs on the event loop and hands each received frame
to ``GatewayListener``, which passes it to the core and sends what comes back
at once (no queue: the output carries the freshest data, latency is processing
only). When the bus is quiet the loop wakes at the next output tick so outputs
keep flowing (flagged stale).

Receive errors: python-can's asyncio notifier delivers a reader error either
to ``Listener.on_error`` (thread reader) or to the event loop's exception
handler (file-descriptor reader), where an awaiting consumer would hang for
ever. Both paths here set the same failure event, so the loop wakes, logs it
and ``serve`` returns a non-zero exit code for systemd to restart the service
(``Restart=on-failure``).
"""
from __future__ import annotations

import asyncio
import errno
import logging
import select
import time
from dataclasses import dataclass

import can

from .config import GatewayConfig
from .core import GRACE, GatewayCore
from .sdnotify import SystemdNotifier, WatchdogPolicy

log = logging.getLogger("gateway.daemon")

EXIT_OK, EXIT_BUS_FAILURE = 0, 75   # 75 = EX_TEMPFAIL: worth a restart
HEALTHY_INPUT_AGE = 1.0             # s: the watchdog is fed only while inputs arrived this recently


def is_link_down(exc: BaseException) -> bool:
    """A receive error that only says the link is down (ENETDOWN: ``ip link set ... down``, a bus-off
    restart): the socket stays bound and delivers again when the link is up, so the daemon carries on
    (the interface watch reports the state). Anything else - the interface gone - is a bus failure."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    return code == errno.ENETDOWN


class GatewayListener(can.Listener):
    """python-can Listener that hands each frame straight to the daemon's handler on the loop's thread
    (the Notifier runs on the event loop), and turns a receive error into a wake-up of the loop."""

    def __init__(self, handle, fail, loop: asyncio.AbstractEventLoop):
        self.handle = handle
        self.fail = fail
        self.loop = loop

    def on_message_received(self, msg: can.Message) -> None:
        self.handle(msg)

    def on_error(self, exc: Exception) -> None:
        # may run on the notifier's reader thread
        if is_link_down(exc):
            log.warning("receive: %s (link down; waiting for it to come back)", exc)
            return
        self.loop.call_soon_threadsafe(self.fail, exc)


def acceptance_filters(db) -> list[dict]:
    """One kernel filter for all gateway inputs (the DBC groups them in 0x080-0x08F).

    A DBC (``--dbc``) that puts an input outside that range would have the kernel drop its frames
    silently: that is refused here, naming the message."""
    from .codec import INPUT_ID_BASE, INPUT_ID_MASK
    names = [f"{k}_{w}" for k in ("SINCOS", "ENC") for w in ("FL", "FR", "RL", "RR")] + ["VEHICLE_REF"]
    for name in names:
        try:
            m = db.get_message_by_name(name)
        except KeyError:
            continue
        if m.is_extended_frame or (m.frame_id & INPUT_ID_MASK) != INPUT_ID_BASE:
            raise ValueError(f"DBC input {name} has id 0x{m.frame_id:X}, outside the gateway's input filter "
                             f"0x{INPUT_ID_BASE:03X}/0x{INPUT_ID_MASK:03X}")
    return [{"can_id": INPUT_ID_BASE, "can_mask": INPUT_ID_MASK, "extended": False}]


def open_bus(config: GatewayConfig, **kwargs) -> can.BusABC:
    b = config.bus
    opts = dict(interface=b.interface, channel=b.channel, **kwargs)
    if b.interface not in ("virtual", "socketcan"):
        opts.setdefault("bitrate", b.bitrate)
    return can.Bus(**opts)


class Sender:
    """Sends without ever blocking the loop; a refused frame (transmit queue full, link down) is dropped and
    counted. The first refusal after a frame went out is logged with its cause, then every 1000th."""

    def __init__(self, bus: can.BusABC, recorder=None):
        self.bus = bus
        self.recorder = recorder
        self.sent = 0
        self.dropped = 0
        self._streak = 0

    def __call__(self, msgs) -> None:
        for m in msgs:
            try:
                self.bus.send(m, timeout=0)
                self.sent += 1
                self._streak = 0
                if self.recorder is not None:
                    self.recorder(m)
            except can.CanError as exc:
                self.dropped += 1
                self._streak += 1
                if self._streak == 1 or self.dropped % 1000 == 0:
                    cause = "link down" if is_link_down(exc) else "transmit queue full"
                    log.warning("transmit refused (%s), %d frames dropped so far (%s)", cause, self.dropped, exc)


async def serve(core: GatewayCore, bus: can.BusABC, stop: asyncio.Event, *, recorder=None,
                notifier: SystemdNotifier | None = None, on_outputs=None, rcvbuf: int | None = None) -> int:
    """Run until ``stop`` is set (exit 0) or the bus fails (non-zero)."""
    loop = asyncio.get_running_loop()
    failure: list[BaseException] = []
    failed = asyncio.Event()
    send = Sender(bus, recorder)
    sd = notifier or SystemdNotifier()
    state = {"ready": False, "last_input": None, "internal_errors": 0, "closed": False, "last_handled": None,
             "link_down_errors": 0}
    flush = getattr(recorder, "flush", None)

    def fail(exc: BaseException) -> None:
        if not failure:
            failure.append(exc)
        failed.set()

    def handle(msg: can.Message) -> None:
        """One received frame: record, process, send. Runs on the loop's thread, never raises."""
        if state["closed"]:
            return  # delivered after shutdown began: neither processed nor recorded, so counts agree
        try:
            if recorder is not None:
                recorder(msg)
            # the timer's rule in arrival time first, exactly as a replay applies it (gateway.replay), so a
            # daemon working off a backlog takes the same decisions as the replay of its record
            outs = core.on_time(msg.timestamp) + core.on_message(msg)
            if outs:
                send(outs)
                if on_outputs is not None:
                    on_outputs(outs)
            if flush is not None:
                flush()
            if core.stats.accepted and not state["ready"]:
                state["ready"] = True
                sd.ready("inputs flowing")
                log.info("inputs flowing; ready")
            state["last_input"] = time.monotonic() if core.stats.accepted else None
            state["last_handled"] = time.monotonic()
        except Exception:  # a bug must not stop the other wheels: count it, log it, go on
            state["internal_errors"] += 1
            if state["internal_errors"] <= 10 or state["internal_errors"] % 1000 == 0:
                log.exception("internal error handling %s (%d so far)", msg, state["internal_errors"])

    previous_handler = loop.get_exception_handler()

    def loop_errors(lp, context):
        # python-can's file-descriptor reader raises here, not in on_error: without this an awaiting
        # daemon would never learn that the interface has gone
        exc = context.get("exception")
        if isinstance(exc, (can.CanError, OSError)) and is_link_down(exc):
            state["link_down_errors"] += 1
            log.warning("receive: %s (link down; waiting for it to come back)", exc)
        elif isinstance(exc, (can.CanError, OSError)):
            fail(exc)
        elif previous_handler is not None:
            previous_handler(lp, context)
        else:
            lp.default_exception_handler(context)

    loop.set_exception_handler(loop_errors)
    from .socketcan import prepare, watch
    kernel_drops = prepare(bus, rcvbuf)  # SocketCAN: receive buffer for the worst burst, kernel drops
    iface = watch(bus)                   # SocketCAN: link down (resume by itself) or gone (exit, restart)
    link = "up"
    next_link_check = time.monotonic() + 0.2
    core.start_clock(time.time())   # outputs flow from start-up, flagged, even before any input arrives
    rx = can.Notifier(bus, [GatewayListener(handle, fail, loop)], loop=loop)
    wd_interval = sd.watchdog_interval()
    watchdog = WatchdogPolicy(wd_interval) if wd_interval else None
    next_status = time.monotonic() + 1.0
    try:
        fd = bus.fileno()
    except (NotImplementedError, AttributeError, OSError):
        fd = -1

    def pending() -> bool:
        """Frames waiting in the kernel socket: then the bus is not quiet, however late we got here
        (a descheduled daemon must not let its timer overtake frames it has not read yet)."""
        if fd < 0:
            return False
        try:
            return bool(select.select([fd], [], [], 0)[0])
        except (OSError, ValueError):
            return False

    waits = {asyncio.ensure_future(stop.wait()), asyncio.ensure_future(failed.wait())}
    code = EXIT_OK
    try:
        while not stop.is_set():
            # Frames are handled as they arrive (``handle``); this loop only wakes for the timer of a
            # quiet bus, the watchdog and the status line.
            due = core.next_due()
            timeout = 0.1 if due is None else min(0.1, max(0.001, due + GRACE - time.time()))
            await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if failure:
                log.error("CAN bus failure: %s; exiting so the service manager can restart", failure[0])
                code = EXIT_BUS_FAILURE
                break
            # The timer speaks only for a quiet bus: while frames are being handled (even late, from a
            # backlog in the socket buffer) they emit the ticks themselves, with their own timestamps.
            handled = state["last_handled"]
            quiet = (handled is None or time.monotonic() - handled >= GRACE) and not pending()
            outs = core.on_time(time.time()) if quiet else None
            if outs:
                send(outs)
                if on_outputs is not None:
                    on_outputs(outs)
                if flush is not None:
                    flush()
            now = time.monotonic()
            if iface is not None and now >= next_link_check:
                next_link_check = now + 0.2
                state_now = iface.poll()
                if state_now == "gone":
                    fail(OSError(f"interface {iface.name} is gone (removed or re-created)"))
                    continue
                if state_now != link:
                    (log.warning if state_now == "down" else log.info)("interface %s is %s", iface.name, state_now)
                    link = state_now
            last = state["last_input"]
            if watchdog is not None and watchdog.should_ping(now, last is not None and now - last < HEALTHY_INPUT_AGE):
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
        state["closed"] = True
        for w in waits:
            w.cancel()
        sd.stopping("stopping")
        rx.stop()
        if flush is not None:
            flush()
        loop.set_exception_handler(previous_handler)
        c = core.counters()
        log.info("stopped: received %d, accepted %d, rejected %s, lost %d, sent %d, tx dropped %d, "
                 "internal errors %d, link-down receive errors %d", c["received"], c["accepted"],
                 c["rejected"] or "{}", c["lost_input_frames"], send.sent, send.dropped, state["internal_errors"],
                 state["link_down_errors"])
    return code


def status_line(core: GatewayCore, send: Sender | None = None) -> str:
    c = core.counters()
    t = core.last_time()
    faults = ",".join(f"{w}:{p.faults.code(t).name}" for w, p in core.wheels.items() if p.faults.active(t)) or "none"
    return (f"rx {c['received']} rejected {sum(c['rejected'].values())} lost {c['lost_input_frames']} "
            f"tx {send.sent if send else sum(c['sent'].values())} faults {faults}"
            + (f" late {c['late_frames']}" if c.get("late_frames") else ""))
