"""The asyncio shell around ``GatewayCore``: it only moves frames, in batches.

The loop does not wake per frame. It sleeps until the core's next output tick
(``core.next_due()``: 100 Hz speed/accel ticks, the WHEEL_DIAG ticks 2-8 ms
after them, the 1 Hz status), then drains every frame queued since the last
drain and hands the batch to ``core.on_frames``; if the tick still has no frame
at or after it, it waits for the socket to become readable (that frame decides
the tick) and drains again. On SocketCAN the drain reads the kernel socket
itself (``gateway.socketcan.FrameReader``: ``recvmsg`` until empty, the
kernel's SO_TIMESTAMPNS stamps, one ``FrameTable`` per drain); on any other
python-can interface it calls ``recv(timeout=0)`` until empty. The loop never
sleeps longer than ``DRAIN_PERIOD`` (10 ms), whatever the output rates.

What it costs: a frame waits in the socket until the next drain. A periodic
output goes out on the frame that decides it, as before (plus the wake-up);
an event decided by a frame between ticks - a WHEEL_LOCK change - goes out at
the next drain: at most ``DRAIN_PERIOD`` after that frame's arrival, plus
the batch's processing (its stamp is still the deciding frame's arrival).

Decisions are functions of frame time stamps only: ``on_frames`` applies the
timer rule before each frame exactly as a replay does, and the quiet-bus timer
(``core.on_time(now)``) speaks only after a drain that emptied the queue and
``GRACE`` without frames - so a live run and the replay of its record give the
same outputs, however the frames were batched.

Receive errors (from the drain): ENETDOWN (link down) is counted and ridden
out; anything else - the interface gone - makes ``serve`` return
``EXIT_BUS_FAILURE`` for systemd to restart the service (``Restart=on-failure``).
"""
from __future__ import annotations

import asyncio
import errno
import gc
import logging
import time

import can
import numpy as np

from .config import GatewayConfig
from .core import GRACE, GatewayCore
from .engine.api import OutputFrames
from .sdnotify import SystemdNotifier, WatchdogPolicy
from .socketcan import DRAIN_LIMIT, ReceiveError, frame_reader, frame_writer, prepare, watch
from .timerfd import realtime_timer

log = logging.getLogger("gateway.daemon")

EXIT_OK, EXIT_BUS_FAILURE = 0, 75   # 75 = EX_TEMPFAIL: worth a restart
HEALTHY_INPUT_AGE = 1.0             # s: the watchdog is fed only while inputs arrived this recently
DRAIN_PERIOD = 0.010                # s: the longest sleep while no tick is pending (the output cadence)
HOUSEKEEPING = 0.1                  # s: watchdog, status and interface checks at least this often
TICK_SETTLE = 0.0003                # s: the loop wakes this much past a tick (the mean frame gap at full load, 2,900/s)
POLL = 0.001                        # s: re-drain step for a tick waiting for its frame on a bus without a file
POLL_SPAN = 0.005                   #    descriptor (python-can's virtual bus), for the first POLL_SPAN after it


def is_link_down(exc: BaseException) -> bool:
    """A receive error that only says the link is down (ENETDOWN: ``ip link set ... down``, a bus-off
    restart): the socket stays bound and delivers again when the link is up, so the daemon carries on
    (the interface watch reports the state). Anything else - the interface gone - is a bus failure."""
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    return code == errno.ENETDOWN


def acceptance_filters(db) -> list[dict]:
    """The kernel filters: one for all gateway inputs (the DBC groups them in 0x080-0x08F), then the
    gateway's own output ids (``output_filters``), so that another node sending one of them is seen
    (GATEWAY_STATUS.ForeignSender). The gateway's own frames do not come back to it: SocketCAN delivers a
    socket's sends to the other sockets only (CAN_RAW_RECV_OWN_MSGS off, python-can's default), python-can's
    virtual bus to the other buses on the channel only (``receive_own_messages`` off); an interface that
    loops them back marks them ``is_rx=False``, which the engine takes as its own (``decode.FLAG_TX``).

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
    return [{"can_id": INPUT_ID_BASE, "can_mask": INPUT_ID_MASK, "extended": False}] + output_filters(db)


def output_filters(db) -> list[dict]:
    """Filters admitting the gateway's own output ids: one per block of 16 ids that holds any (the default DBC:
    0x090/0x7F0 for the real-time outputs 0x090-0x09B, 0x0C0/0x7F0 for the diagnostics 0x0C0-0x0C8). The
    few other ids of a block that come through are ignored by the engine's id map."""
    from .codec import INPUT_ID_BASE, INPUT_ID_MASK
    from .engine.decode import OWN_OUTPUTS
    names = [f"{k}_{w}" for k in OWN_OUTPUTS for w in ("FL", "FR", "RL", "RR")] + ["GATEWAY_STATUS"]
    blocks = set()
    for name in names:
        try:
            m = db.get_message_by_name(name)
        except KeyError:
            continue
        if not m.is_extended_frame and (m.frame_id & INPUT_ID_MASK) != INPUT_ID_BASE:
            blocks.add(m.frame_id & 0x7F0)
    return [{"can_id": b, "can_mask": 0x7F0, "extended": False} for b in sorted(blocks)]


def open_bus(config: GatewayConfig, **kwargs) -> can.BusABC:
    b = config.bus
    opts = dict(interface=b.interface, channel=b.channel, **kwargs)
    if b.interface not in ("virtual", "socketcan"):
        opts.setdefault("bitrate", b.bitrate)
    else:
        opts.setdefault("receive_own_messages", False)   # a frame with our id that arrives is another node's
    return can.Bus(**opts)


class Sender:
    """Sends without ever blocking the loop; a refused frame (transmit queue full, link down) is dropped and
    counted. The first refusal after a frame went out is logged with its cause, then every 1000th.

    On a kernel socket the engine's output arrays are written as ``struct can_frame`` records
    (``socketcan.FrameWriter``); elsewhere each frame goes through python-can's ``send``."""

    def __init__(self, bus: can.BusABC, recorder=None):
        self.bus = bus
        self.recorder = recorder
        self.writer = frame_writer(bus)
        self.sent = 0
        self.dropped = 0
        self._streak = 0

    def __call__(self, outs) -> None:
        if self.writer is not None and isinstance(outs, OutputFrames):
            taken, errors = self.writer.write(outs)
            self.sent += len(outs) - len(errors)
            if not errors:
                self._streak = 0
            else:                                  # in order: a frame that went out ends a streak of refusals
                refused = iter(errors)
                for ok in taken.tolist():
                    if ok:
                        self._streak = 0
                    else:
                        self._refused(next(refused))
            if self.recorder is not None:
                msgs = outs.messages()
                for k in np.flatnonzero(taken).tolist():
                    self.recorder(msgs[k])
            return
        for m in outs:
            try:
                self.bus.send(m, timeout=0)
                self.sent += 1
                self._streak = 0
                if self.recorder is not None:
                    self.recorder(m)
            except can.CanError as exc:
                self._refused(exc)

    def _refused(self, exc: BaseException) -> None:
        self.dropped += 1
        self._streak += 1
        if self._streak == 1 or self.dropped % 1000 == 0:
            cause = "link down" if is_link_down(exc) else "transmit queue full"
            log.warning("transmit refused (%s), %d frames dropped so far (%s)", cause, self.dropped, exc)


class Receiver:
    """Drains a bus: every frame queued since the last drain, at most ``limit`` (a backlog goes in bounded
    batches). On SocketCAN (and its SeqpacketBus stand-in) from the kernel socket as a ``FrameTable``,
    elsewhere with python-can's ``recv(timeout=0)``; ``fd`` is what to wait on for the next frame (-1: none)."""

    def __init__(self, bus: can.BusABC, limit: int | None = None):
        self.bus = bus
        self.limit = limit or DRAIN_LIMIT
        self.reader = frame_reader(bus)
        if self.reader is not None:
            self.fd = self.reader.fileno()
        else:
            try:
                self.fd = bus.fileno()
            except (NotImplementedError, AttributeError, OSError, ValueError):
                self.fd = -1
        self.path = "kernel socket, batched recvmsg" if self.reader is not None else "python-can recv(timeout=0)"

    def drain(self):
        """(FrameTable or None, messages or None, emptied, error): from the kernel socket a FrameTable (messages
        None: built only if needed), else messages; error is the exception that ended the drain early."""
        if self.reader is not None:
            try:
                table, empty = self.reader.drain(self.limit)
                return table, None, empty, None
            except ReceiveError as exc:
                return exc.table, None, True, exc.error
        msgs: list[can.Message] = []
        recv = self.bus.recv
        try:
            while len(msgs) < self.limit:
                m = recv(timeout=0)
                if m is None:
                    return None, msgs, True, None
                msgs.append(m)
        except (can.CanError, OSError) as exc:
            return None, msgs, True, exc
        return None, msgs, False, None


class Wakeup:
    """One awaitable wake-up of the loop: at an instant of the bus clock, when the receive socket becomes
    readable (only while ``readable`` is asked for: a level-triggered reader left registered would spin while
    frames wait for the next drain), or when ``poke`` is called (stop).

    The instant is kept by a timerfd (``gateway.timerfd``: one wake-up, on time to the tens of microseconds)
    registered with the loop once; where there is none, by the loop's own timer (``epoll_wait`` rounds its
    time-out up to the next millisecond, so a tick's drain may then come up to 1 ms late)."""

    def __init__(self, loop: asyncio.AbstractEventLoop, fd: int):
        self.loop = loop
        self.fd = fd
        self._fut: asyncio.Future | None = None
        self.timer = realtime_timer()
        if self.timer is not None:
            loop.add_reader(self.timer.fileno(), self._expired)

    def _expired(self) -> None:
        self.timer.clear()
        self.poke()

    def poke(self) -> None:
        if self._fut is not None and not self._fut.done():
            self._fut.set_result(None)

    async def until(self, at: float, readable: bool) -> None:
        """Wait until bus time ``at`` (``time.time()``'s clock), or a readable socket when ``readable``."""
        if at <= time.time() and not readable:
            await asyncio.sleep(0)
            return
        self._fut = self.loop.create_future()
        if self.timer is not None:
            self.timer.arm(at)
            handle = None
        else:
            handle = self.loop.call_later(max(at - time.time(), 0.0), self.poke)
        watching = readable and self.fd >= 0
        if watching:
            self.loop.add_reader(self.fd, self.poke)
        try:
            await self._fut
        finally:
            if handle is not None:
                handle.cancel()
            elif self.timer.armed_at > time.time():
                self.timer.disarm()          # woken early (a frame, stop): no stray wake-up later
            if watching:
                self.loop.remove_reader(self.fd)
            self._fut = None

    def close(self) -> None:
        if self.timer is not None:
            self.loop.remove_reader(self.timer.fileno())
            self.timer.close()


async def serve(core: GatewayCore, bus: can.BusABC, stop: asyncio.Event, *, recorder=None,
                notifier: SystemdNotifier | None = None, on_outputs=None, rcvbuf: int | None = None) -> int:
    """Run until ``stop`` is set (exit 0) or the bus fails (non-zero)."""
    loop = asyncio.get_running_loop()
    send = Sender(bus, recorder)
    sd = notifier or SystemdNotifier()
    flush = getattr(recorder, "flush", None)
    report_recording = getattr(core, "report_recording", None)
    kernel_drops = prepare(bus, rcvbuf)  # SocketCAN: receive buffer for the worst burst, kernel drops
    iface = watch(bus)                   # SocketCAN: link down (resume by itself) or gone (exit, restart)
    rx = Receiver(bus)
    log.info("receive path: %s", rx.path)
    on_table = getattr(core, "outputs_of_table", None) or getattr(core, "on_table", None)
    on_time = getattr(core, "outputs_of_time", None) or core.on_time
    link = "up"
    ready = False
    last_input = last_handled = None     # monotonic instants: a frame once inputs flowed / any frame
    internal_errors = link_down_errors = 0
    link_errors_streak = 0
    # Everything built so far (numba, scipy, cantools, the engine: ~10^6 objects) lives as long as the daemon:
    # out of the cyclic collector's sight, whose full passes over it were 5-16 % of the loop's CPU and
    # multi-millisecond stalls of a tick; what the loop allocates later is still collected.
    gc.collect()
    gc.freeze()
    core.start_clock(time.time())   # outputs flow from start-up, flagged, even before any input arrives
    wd_interval = sd.watchdog_interval()
    watchdog = WatchdogPolicy(wd_interval) if wd_interval else None
    mono = time.monotonic()
    next_status = mono + 1.0
    next_link_check = mono + 0.2
    wake = Wakeup(loop, rx.fd)
    stop_watch = asyncio.ensure_future(stop.wait())
    stop_watch.add_done_callback(lambda _: wake.poke())
    backlog = False
    pause_fd = False
    code = EXIT_OK

    def emit(outs) -> None:
        send(outs)
        if on_outputs is not None:
            on_outputs(outs)

    try:
        while not stop.is_set():
            # ---- when to drain: just after the next tick; past it, on the frame that decides it (or the timer's)
            now = time.time()
            due = core.next_due()
            readable = False
            if backlog:
                at = now
            elif due is None:
                at = now + DRAIN_PERIOD
            elif now < due + TICK_SETTLE:
                # one mean frame gap past the tick: at full load the tick's deciding frame is then mostly there
                # already; slow output rates still drain at the cadence (locks)
                at = min(due + TICK_SETTLE, now + DRAIN_PERIOD)
            else:
                # the tick waits for its first frame; without one the quiet-bus timer speaks at due + GRACE
                quiet_at = due + GRACE
                if last_handled is not None:
                    quiet_at = max(quiet_at, now + last_handled + GRACE - time.monotonic())
                if rx.fd >= 0 and not pause_fd:
                    at, readable = max(now + 0.001, quiet_at), True
                else:
                    at = now + max(0.001, min(quiet_at - now, POLL if now - due < POLL_SPAN else DRAIN_PERIOD))
            await wake.until(min(at, now + HOUSEKEEPING), readable)
            if stop.is_set():
                break
            pause_fd = False
            # ---- drain, record, process the batch, send
            table, msgs, empty, error = rx.drain()
            backlog = not empty
            n = len(table) if table is not None else len(msgs)
            if n:
                try:
                    if msgs is None and (recorder is not None or on_table is None):
                        msgs = table.to_messages()
                    if recorder is not None:
                        for m in msgs:
                            recorder(m)
                    outs = on_table(table) if on_table is not None and table is not None else core.on_frames(msgs)
                    if outs:
                        emit(outs)
                except Exception:  # a bug must not stop the other wheels: count it, log it, go on
                    internal_errors += 1
                    if internal_errors <= 10 or internal_errors % 1000 == 0:
                        log.exception("internal error handling a batch of %d frames (%d so far)", n, internal_errors)
                last_handled = time.monotonic()
                # READY and the watchdog: once an input was accepted, any frame is a sign of life (as before)
                if ready:
                    last_input = last_handled
                elif core.stats.accepted:
                    last_input = last_handled
                    ready = True
                    sd.ready("inputs flowing")
                    log.info("inputs flowing; ready")
            if error is not None:
                if is_link_down(error):
                    link_down_errors += 1
                    link_errors_streak += 1
                    pause_fd = True      # the next wait is on the clock alone: a socket failing again must not spin
                    if link_errors_streak == 1 or link_down_errors % 1000 == 0:
                        log.warning("receive: %s (link down; waiting for it to come back)", error)
                else:
                    log.error("CAN bus failure: %s; exiting so the service manager can restart", error)
                    code = EXIT_BUS_FAILURE
                    break
            elif n:
                link_errors_streak = 0
            # ---- the quiet-bus timer: only once the queue is empty and no frame came for GRACE, so that a
            # daemon working off a backlog lets the frames emit their ticks with their own time stamps
            if empty and (last_handled is None or time.monotonic() - last_handled >= GRACE):
                outs = on_time(time.time())
                if outs:
                    emit(outs)
            if flush is not None:
                flush()
                if report_recording is not None:
                    report_recording(bool(getattr(recorder, "failing", False)))
            # ---- housekeeping
            mono = time.monotonic()
            if iface is not None and mono >= next_link_check:
                next_link_check = mono + 0.2
                state_now = iface.poll()
                if state_now == "gone":
                    log.error("CAN bus failure: interface %s is gone (removed or re-created); exiting so the "
                              "service manager can restart", iface.name)
                    code = EXIT_BUS_FAILURE
                    break
                if state_now != link:
                    (log.warning if state_now == "down" else log.info)("interface %s is %s", iface.name, state_now)
                    link = state_now
            if watchdog is not None and watchdog.should_ping(mono, last_input is not None
                                                             and mono - last_input < HEALTHY_INPUT_AGE):
                sd.watchdog()
            if mono >= next_status:
                next_status = mono + 1.0
                if kernel_drops is not None:
                    dropped = kernel_drops.poll()
                    if dropped:
                        core.report_lost(dropped)
                        log.warning("kernel dropped %d received frames (receive buffer full)", dropped)
                core.report_tx_dropped(send.dropped)
                sd.status(status_line(core, send))
    finally:
        gc.unfreeze()                   # an embedding process (the tests) gets its collector back as it was
        stop_watch.cancel()
        wake.close()
        sd.stopping("stopping")
        if flush is not None:
            flush()
        c = core.counters()
        log.info("stopped: received %d, accepted %d, rejected %s, lost %d, sent %d, tx dropped %d, "
                 "internal errors %d, link-down receive errors %d", c["received"], c["accepted"],
                 c["rejected"] or "{}", c["lost_input_frames"], send.sent, send.dropped, internal_errors,
                 link_down_errors)
        if c.get("foreign_frames"):
            log.warning("frames with the gateway's own output ids from other nodes: %d", c["foreign_frames"])
        if getattr(recorder, "dropped", 0) or getattr(recorder, "failures", 0):
            log.warning("recording: %d frames recorded, %d not recorded in %d failing episodes", recorder.frames,
                        recorder.dropped, recorder.failures)
    return code


def status_line(core: GatewayCore, send: Sender | None = None) -> str:
    c = core.counters()
    t = core.last_time()
    faults = ",".join(f"{w}:{p.faults.code(t).name}" for w, p in core.wheels.items() if p.faults.active(t)) or "none"
    return (f"rx {c['received']} rejected {sum(c['rejected'].values())} lost {c['lost_input_frames']} "
            f"tx {send.sent if send else sum(c['sent'].values())} faults {faults}"
            + (f" late {c['late_frames']}" if c.get("late_frames") else "")
            + (f" foreign {c['foreign_frames']}" if c.get("foreign_frames") else ""))
