"""Real-time benchmark: the daemon at full load, fed by simulated ECUs in another process.

    .venv/bin/python benchmarks/realtime.py --json PATH [--seconds S] [--quick]
        [--interface socketpair|socketcan|virtual] [--second-row virtual|socketpair|socketcan|none]

Set-up (per measured daemon - gateway, naive baseline, floor - in the same run, each in a fresh process):

    ECU process                         daemon process
    -----------                         --------------
    generate_frames (4 wheels, both     gateway.daemon.serve(core, bus, ...), exactly as ``run``:
    sensors, VEHICLE_REF: ~2,900/s)     the asyncio loop drains the bus at the output ticks and
    paced in real time  --frames-->     hands each batch to ``core.on_frames``

``--interface socketpair`` (the default; this kernel has no AF_CAN): each frame is a kernel
``struct can_frame`` sent on its own AF_UNIX SOCK_SEQPACKET pair; the daemon's end is a
``gateway.socketcan.SeqpacketBus`` with SO_TIMESTAMPNS, so the kernel stamps each frame as it is
queued and the daemon reads it with the very reader it uses on SocketCAN (``FrameReader``:
``recvmsg`` until empty, one ``FrameTable`` per drain). The daemon's outputs go back on the pair
and the ECU process reads them (another node). This is the in-process route: ``serve`` itself on a
stand-in bus, not the ``run`` command (which cannot open a socketpair).
``--interface socketcan`` (channel from ``$GATEWAY_VCAN``, e.g. vcan0): the ECU process sends on
the kernel interface, the daemon opens python-can's SocketcanBus with the acceptance filter - the
same reader on the real AF_CAN socket.
``--interface virtual``: python-can's virtual bus only connects handles inside one process, so a
bridge thread in the daemon process reads a socketpair and puts each frame on the virtual bus as
its own node (the arrival stamp is set there, by python-can); the daemon drains with
``recv(timeout=0)``. ``--second-row`` measures the gateway and the floor again on a second
interface in the same run (default: virtual).

The core is ``GatewayCore(GatewayConfig())`` (defaults: Sin-Cos + encoder on four wheels,
all outputs at default rates); the baseline is ``naive_gateway.NaiveGateway`` and the floor
``naive_gateway.FloorGateway`` (counts frames, keeps the gateway's tick schedule so the shell wakes
as often) under the same ``serve``; ``gateway-no-learning`` is the gateway again with its
online calibration off (``--no-learning``), so the cost of learning is measured in the same run.
Each runs after a warm-up of ``WARMUP`` s of traffic, over ``--seconds`` (default 60, ``--quick``
10) of traffic.

What is counted
---------------
cpu_fraction        CPU seconds per second of traffic of the daemon's own threads: the
                    asyncio loop thread (receive, decode, pipeline, outputs, send) plus any
                    python-can Notifier thread (none since the batched receive), from per-thread
                    CPU clocks (``pthread_getcpuclockid``). Not counted: the bridge thread (test
                    harness standing in for the kernel, virtual bus only), the ECU process.
cpu_fraction_core   only the time inside ``core.on_frames`` / ``core.on_time``
                    (``time.thread_time`` around each call).
engine_us_per_frame median over the drains of (CPU time of ``core.on_frames`` / frames in the
                    batch): what the engine costs per input frame, its outputs included
                    (``engine_us_per_frame_mean``: total over frames; ``batches_per_s``,
                    ``frames_per_batch_median``: how the daemon batched).
cpu_fraction_process  getrusage of the whole daemon process (incl. the bridge thread).
latency_*_ms        per output frame, in ``on_outputs`` (called right after the batch was sent):
                    ``time.time() - msg.timestamp``; msg.timestamp is the arrival time (the
                    kernel's receive stamp; on the virtual bus python-can's) of the input frame
                    that decided the output, or tick + GRACE for the quiet-bus timer's, so this is
                    deciding frame -> socket queue -> drain -> core -> handed to the bus.
processing_latency_*_ms  from entering ``core.on_frames`` to ``on_outputs`` (the gateway's
                    processing and sending alone, without the hand-off between threads), wall clock:
                    on a loaded machine it includes the time the thread was preempted.
processing_cpu_*_ms  CPU time (``time.thread_time``) of the core call (batch) that produced the output:
                    the processing cost itself, immune to preemption by other processes.
frames_lost         sent by the ECU process - received by the daemon's core (``stats.received``).
rss_mb              the daemon process's resident set at the end (rss_peak_mb: VmHWM).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import resource
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

WARMUP = 2.0
REC = struct.Struct("<BBHI8sd")      # kind, dlc, pad, id (or count), data, value
FRAME, HEADER, END = 1, 2, 3


# ================================================================ ECU process
def ecu_main(fd: int, seconds: float, interface: str, channel: str | None, seed: int,
             frames_fd: int | None = None) -> None:
    import select

    import benchlogs
    import can
    sock = socket.socket(fileno=fd)
    frames = benchlogs.frames_for(seconds + WARMUP, seed=seed)
    rel = np.array([m.timestamp for m in frames]) - frames[0].timestamp
    n = len(frames)
    n_warm = int(np.searchsorted(rel, WARMUP))
    bus = pair = None
    if interface == "socketcan":
        bus = can.Bus(interface="socketcan", channel=channel)
    elif interface == "socketpair":
        from gateway.socketcan import can_frame_struct
        pair = socket.socket(fileno=frames_fd)
        pair.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        recs = [can_frame_struct(m.arbitration_id, bytes(m.data)) for m in frames]
    else:
        recs = [REC.pack(FRAME, len(m.data), 0, m.arbitration_id, bytes(m.data), 0.0) for m in frames]
    outputs = [0]

    def read_outputs() -> bool:   # the daemon's outputs come back on the pair: another node reads them
        while True:
            try:
                if not pair.recv(72, socket.MSG_DONTWAIT):
                    return False      # the daemon's end closed
                outputs[0] += 1
            except BlockingIOError:
                return True

    if sock.recv(1) != b"G":          # the daemon is serving
        raise SystemExit("daemon did not start")
    start = time.time() + 0.2
    sock.sendall(REC.pack(HEADER, 0, 0, n, struct.pack("<d", rel[n_warm] if n_warm < n else rel[-1]), start))
    t_mono0 = time.monotonic() + (start - time.time())
    i = 0
    sent = 0
    GROUP = 0.00025      # frames due within 0.25 ms go out together (one write, or back to back)
    while i < n:
        delay = t_mono0 + rel[i] - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic() - t_mono0
        j = int(np.searchsorted(rel, now + GROUP, side="right"))
        j = max(j, i + 1)
        if pair is not None:
            for r in recs[i:j]:       # one kernel record per frame, stamped by the kernel as it is queued
                pair.send(r)
            read_outputs()
        elif bus is None:
            sock.sendall(b"".join(recs[i:j]))
        else:
            for m in frames[i:j]:
                bus.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        sent += j - i
        i = j
    sock.sendall(REC.pack(END, 0, 0, sent, bytes(8), time.time()))
    if pair is not None:
        # keep the pair open (its closing is the interface gone for the daemon) until the daemon has ended
        while True:
            r = select.select([sock, pair], [], [], 1.0)[0]
            if pair in r and not read_outputs():
                break
            if sock in r and not sock.recv(1):
                break
        pair.close()
    if bus is not None:
        bus.shutdown()
    sock.close()


# ================================================================ daemon process
class Metered:
    """The core, with CPU time and the entry time of each call recorded (everything else delegated)."""

    def __init__(self, core):
        self._core = core
        self.cpu = 0.0
        self.entry = 0.0
        self.last_cpu = 0.0
        self.calls = 0
        self.per_frame: list[tuple[float, float, int]] = []   # (wall time, CPU s, frames) of each batch
        # the engine's array entry points, when it has them (frames in: counted as a batch)
        for name in ("on_table", "outputs_of_table"):
            if hasattr(core, name):
                setattr(self, name, self._metered(name, batch=True))
        if hasattr(core, "outputs_of_time"):
            self.outputs_of_time = self._metered("outputs_of_time", batch=False)
        self.on_frames = self._metered("on_frames", batch=True)
        self.on_time = self._metered("on_time", batch=False)

    def _metered(self, name, batch):
        """The core's ``name``, with its entry time and CPU time recorded (``batch``: its argument is frames)."""
        call = getattr(self._core, name)

        def metered(arg):
            self.entry = time.perf_counter()
            c0 = time.thread_time()
            out = call(arg)
            cpu = time.thread_time() - c0
            self.last_cpu = cpu
            self.cpu += cpu
            if batch:
                self.calls += 1
                self.per_frame.append((time.time(), cpu, len(arg)))
            return out
        return metered

    def __getattr__(self, name):
        return getattr(self._core, name)


def thread_clock(ident: int) -> float:
    try:
        return time.clock_gettime(time.pthread_getcpuclockid(ident))
    except OSError:          # the thread has ended
        return float("nan")


def rss(field="VmRSS") -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def daemon_main(fd: int, target: str, seconds: float, interface: str, channel: str, result: str,
                frames_fd: int | None = None, learning: bool = True) -> None:
    import logging

    import can
    from gateway.config import GatewayConfig
    from gateway.core import GatewayCore
    from gateway.daemon import acceptance_filters, serve

    logging.getLogger("gateway").setLevel(logging.ERROR)   # start-up STALE_INPUT before the ECUs send
    if target == "gateway":
        core = GatewayCore(GatewayConfig())
        core.set_learning(learning)
    elif target == "floor":
        from naive_gateway import FloorGateway
        core = FloorGateway()
    else:
        from naive_gateway import NaiveGateway
        core = NaiveGateway()
    metered = Metered(core)
    sock = socket.socket(fileno=fd)
    filters = acceptance_filters(core.db)
    bridge_bus = None
    if interface == "virtual":
        bus = can.Bus(interface="virtual", channel=channel, can_filters=filters)
        bridge_bus = can.Bus(interface="virtual", channel=channel)
    elif interface == "socketpair":   # the kernel's can_frame structs on a SEQPACKET pair, read as SocketCAN is
        from gateway.socketcan import SeqpacketBus
        bus = SeqpacketBus(socket.socket(fileno=frames_fd), channel="can0")
    else:
        bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters)
    from gateway.daemon import Receiver
    receive_path = [Receiver(bus).path]
    handed: list = []     # (instant handed to the bus, processing wall, batch CPU, arrival stamps behind the outputs)
    info = {"bridged": 0, "outputs_seen_by_bridge": 0}

    def on_outputs(msgs):
        now = time.time()
        pc = time.perf_counter() - metered.entry
        cpu = metered.last_cpu
        # the arrays as they are (no Message, no per-frame Python work in the measured loop): expanded at the end
        handed.append((now, pc, cpu, msgs.ts if hasattr(msgs, "ts") else np.array([m.timestamp for m in msgs])))

    async def main():
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        snaps = {}
        loop_ident = threading.get_ident()

        def snapshot(name):
            threads = {t.name: t.ident for t in threading.enumerate()}
            notifier = [i for n, i in threads.items() if "notifier" in n.lower() or "can.notifier" in n.lower()]
            snaps[name] = {"time": time.time(), "loop": thread_clock(loop_ident),
                           "notifier": sum(thread_clock(i) for i in notifier), "n_notifier": len(notifier),
                           "bridge": thread_clock(bridge_ident[0]) if bridge_ident else 0.0,
                           "core": metered.cpu, "process": _rusage(), "received": core.stats.received,
                           "calls": metered.calls}

        bridge_ident: list[int] = []
        header = {}
        done = threading.Event()
        serving = threading.Event()
        finished = threading.Event()

        def meter():
            # the measured window: [start + WARMUP, start + WARMUP + seconds] of the ECU's schedule
            while "start" not in header:
                time.sleep(0.01)
            t0 = header["start"] + header["warm_rel"]
            time.sleep(max(0.0, t0 - time.time()))
            loop.call_soon_threadsafe(snapshot, "begin")
            time.sleep(max(0.0, t0 + seconds - time.time()))
            loop.call_soon_threadsafe(snapshot, "end")

        def bridge():
            bridge_ident.append(threading.get_ident())
            serving.wait()
            sock.sendall(b"G")
            buf = b""
            size = REC.size
            while True:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
                k = len(buf) // size * size
                recs, buf = buf[:k], buf[k:]
                for off in range(0, k, size):
                    kind, dlc, _, ident, data, value = REC.unpack_from(recs, off)
                    if kind == FRAME:
                        if bridge_bus is not None:
                            bridge_bus.send(can.Message(arbitration_id=ident, data=data[:dlc], is_extended_id=False))
                        info["bridged"] += 1
                    elif kind == HEADER:
                        header["n"] = ident
                        header["warm_rel"] = struct.unpack("<d", data)[0]
                        header["start"] = value
                    elif kind == END:
                        header["sent"] = ident
                        done.set()
                if bridge_bus is not None:     # the bridge node also receives the daemon's outputs: drain
                    while bridge_bus.recv(timeout=0) is not None:
                        info["outputs_seen_by_bridge"] += 1
                if done.is_set():
                    break
            while not finished.is_set():       # stay alive (its CPU clock readable) until the end snapshot
                if bridge_bus is not None:
                    while bridge_bus.recv(timeout=0) is not None:
                        info["outputs_seen_by_bridge"] += 1
                finished.wait(0.01)

        threading.Thread(target=bridge, name="bridge", daemon=True).start()
        threading.Thread(target=meter, name="meter", daemon=True).start()

        async def stopper():
            await asyncio.sleep(0.2)
            serving.set()
            while not done.is_set():
                await asyncio.sleep(0.1)
            t_end = time.time() + 3.0      # let the daemon drain what is in flight
            while core.stats.received < header.get("sent", 0) and time.time() < t_end:
                await asyncio.sleep(0.05)
            while "end" not in snaps and time.time() < t_end + 5:
                await asyncio.sleep(0.05)
            stop.set()

        task = asyncio.ensure_future(stopper())
        code = await serve(metered, bus, stop, on_outputs=on_outputs)
        await task
        finished.set()
        return code, snaps, header

    code, snaps, header = asyncio.run(main())
    bus.shutdown()
    if bridge_bus is not None:
        bridge_bus.shutdown()
    b, e = snaps["begin"], snaps["end"]
    dt = e["time"] - b["time"]
    lt = np.concatenate([h[3] for h in handed]) if handed else np.zeros(0)
    la = np.concatenate([h[0] - h[3] for h in handed]) if handed else np.zeros(0)
    pr = np.concatenate([np.full(len(h[3]), h[1]) for h in handed]) if handed else np.zeros(0)
    pc = np.concatenate([np.full(len(h[3]), h[2]) for h in handed]) if handed else np.zeros(0)
    sel = (lt >= b["time"]) & (lt < e["time"])
    pct = lambda a, q: float(np.percentile(a, q) * 1e3) if len(a) else float("nan")
    counters = core.counters()
    batches = np.array([(c, k) for w, c, k in metered.per_frame if b["time"] <= w < e["time"] and k > 0])
    us_per_frame = batches[:, 0] / batches[:, 1] * 1e6 if len(batches) else np.array([np.nan])
    res = {
        "target": target, "interface": interface, "exit_code": code,
        "receive_path": receive_path[0],
        "seconds": dt,
        "cpu_fraction": (e["loop"] - b["loop"] + e["notifier"] - b["notifier"]) / dt,
        "cpu_fraction_loop": (e["loop"] - b["loop"]) / dt,
        "cpu_fraction_notifier": (e["notifier"] - b["notifier"]) / dt,
        "cpu_fraction_core": (e["core"] - b["core"]) / dt,
        "cpu_fraction_bridge": (e["bridge"] - b["bridge"]) / dt,
        "cpu_fraction_process": (e["process"] - b["process"]) / dt,
        "notifier_threads": b["n_notifier"],
        "engine_us_per_frame": float(np.median(us_per_frame)),
        "engine_us_per_frame_mean": float(batches[:, 0].sum() / batches[:, 1].sum() * 1e6) if len(batches)
        else float("nan"),
        "frames_per_batch_median": float(np.median(batches[:, 1])) if len(batches) else float("nan"),
        "batches_per_s": len(batches) / dt,
        "latency_p50_ms": pct(la[sel], 50), "latency_p90_ms": pct(la[sel], 90), "latency_p99_ms": pct(la[sel], 99),
        "latency_max_ms": float(la[sel].max() * 1e3) if sel.any() else float("nan"),
        "processing_latency_p50_ms": pct(pr[sel], 50), "processing_latency_p99_ms": pct(pr[sel], 99),
        "processing_latency_max_ms": float(pr[sel].max() * 1e3) if sel.any() else float("nan"),
        "processing_cpu_p50_ms": pct(pc[sel], 50), "processing_cpu_p99_ms": pct(pc[sel], 99),
        "processing_cpu_max_ms": float(pc[sel].max() * 1e3) if sel.any() else float("nan"),
        "outputs_measured": int(sel.sum()),
        "frames_in_window": e["received"] - b["received"],
        "input_rate_hz": (e["received"] - b["received"]) / dt,
        "frames_sent_by_ecu": header.get("sent"),
        "frames_bridged": info["bridged"] if interface == "virtual" else None,
        "frames_in": counters["received"],
        "frames_out": sum(counters["sent"].values()),
        "frames_lost": (header.get("sent") or 0) - counters["received"],
        "lost_input_frames_counted_by_gateway": counters.get("lost_input_frames"),
        "rejected": counters.get("rejected"),
        "rss_mb": rss("VmRSS"), "rss_peak_mb": rss("VmHWM"),
    }
    Path(result).write_text(json.dumps(res, indent=2))


def _rusage() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ================================================================ orchestration
def run_one(target: str, seconds: float, interface: str, channel: str, seed: int, tmp: Path,
            learning: bool = True) -> dict:
    a, b = socket.socketpair()
    fds_d, fds_e, extra_d, extra_e = [a.fileno()], [b.fileno()], [], []
    pair = ()
    if interface == "socketpair":     # the frames' own socket, apart from the harness's control stream
        pair = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        fds_d.append(pair[0].fileno())
        fds_e.append(pair[1].fileno())
        extra_d = ["--frames-fd", str(pair[0].fileno())]
        extra_e = ["--frames-fd", str(pair[1].fileno())]
    result = tmp / f"{target}-{interface}.json"
    py = sys.executable
    me = str(Path(__file__).resolve())
    d = subprocess.Popen([py, me, "--role", "daemon", "--fd", str(a.fileno()), "--target", target, "--seconds",
                          str(seconds), "--interface", interface, "--channel", channel, "--result", str(result),
                          *extra_d, *([] if learning else ["--no-learning"])], pass_fds=fds_d)
    e = subprocess.Popen([py, me, "--role", "ecu", "--fd", str(b.fileno()), "--seconds", str(seconds),
                          "--interface", interface, "--channel", channel, "--seed", str(seed), *extra_e],
                         pass_fds=fds_e)
    for s in (a, b, *pair):
        s.close()
    e.wait(timeout=seconds + 600)
    d.wait(timeout=120)
    if d.returncode or e.returncode:
        raise RuntimeError(f"{target}: daemon exit {d.returncode}, ECU exit {e.returncode}")
    return json.loads(result.read_text())


def machine() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "cores_usable": len(os.sched_getaffinity(0)),
            "python": platform.python_version(), "platform": platform.platform()}


KEYS = ("interface", "cpu_fraction", "engine_us_per_frame", "latency_p50_ms", "latency_p99_ms", "latency_max_ms",
        "frames_in", "frames_out", "frames_lost", "rss_mb")
NO_LEARNING = "gateway-no-learning"   # target: the gateway with its online calibration off, in the same run
GOALS = {"cpu_fraction": 0.10, "vs_floor": 2.0, "latency_p99_ms": 1.0, "engine_us_per_frame": 3.0, "frames_lost": 0}


def _row(r: dict) -> dict:
    return {**{k: r[k] for k in KEYS}, **{k: v for k, v in r.items() if k not in KEYS}}


def run(seconds: float = 60.0, interface: str = "virtual", channel: str | None = None, seed: int = 1,
        order=("gateway", "naive", "floor"), log=print, second_row: str | None = None,
        learning: bool = True) -> dict:
    """Every daemon of ``order`` on ``interface`` (the top-level figures, "baseline" = naive, "floor"), then
    - with ``second_row`` (another interface) - the gateway and the floor again on that one ("second_row")."""
    import tempfile
    m = machine()
    m["loadavg_start"] = os.getloadavg()

    def chan(iface, target):
        if iface == "socketcan":
            ch = channel or os.environ.get("GATEWAY_VCAN")
            if not ch:
                raise SystemExit("--interface socketcan needs a channel: set GATEWAY_VCAN (e.g. vcan0)")
            return ch
        return (channel or f"bench-{os.getpid()}") + f"-{target}"

    def measure(iface, targets, tmp):
        res = {}
        for target in targets:
            log(f"{target} on {iface}: {seconds:g} s of traffic after {WARMUP:g} s warm-up ...")
            # "gateway-no-learning": the same daemon with its online calibration off (issue 13: on vs off)
            kind, learn = ("gateway", False) if target == NO_LEARNING else (target, learning)
            res[target] = r = run_one(kind, seconds, iface, chan(iface, target), seed, Path(tmp), learn)
            log(f"  cpu {100 * r['cpu_fraction']:.1f} % of a core (engine {100 * r['cpu_fraction_core']:.1f} %, "
                f"{r['engine_us_per_frame']:.1f} us per frame median), latency p50 {r['latency_p50_ms']:.3f} "
                f"p99 {r['latency_p99_ms']:.3f} max {r['latency_max_ms']:.2f} ms, processing p99 "
                f"{r['processing_latency_p99_ms']:.3f} ms, in {r['frames_in']} out {r['frames_out']} "
                f"lost {r['frames_lost']}, {r['batches_per_s']:.0f} batches/s, rss {r['rss_mb']:.0f} MB")
        return res

    with tempfile.TemporaryDirectory() as tmp:
        res = measure(interface, order, tmp)
        second = measure(second_row, [t for t in ("gateway", "floor") if t in order], tmp) if second_row else {}
    m["loadavg_end"] = os.getloadavg()
    if not {"gateway", "naive"} <= set(res):      # a partial run (--targets): the rows alone, no ratios
        return {"rows": {t: _row(r) for t, r in res.items()}, "machine": m}
    g, n = res["gateway"], res["naive"]
    out = _row(g)
    out["baseline"] = _row(n)
    if "floor" in res:   # the shell alone: receive + hand-off + serve, a core that only counts frames
        out["floor"] = _row(res["floor"])
    if second:
        out["second_row"] = {"interface": second_row, **{t: _row(r) for t, r in second.items()}}
    out["ratios"] = {
        "cpu_fraction": g["cpu_fraction"] / n["cpu_fraction"],
        "cpu_fraction_core": g["cpu_fraction_core"] / n["cpu_fraction_core"],
        "latency_p99_ms": g["latency_p99_ms"] / n["latency_p99_ms"],
        "processing_latency_p99_ms": g["processing_latency_p99_ms"] / n["processing_latency_p99_ms"],
        "processing_cpu_p99_ms": g["processing_cpu_p99_ms"] / n["processing_cpu_p99_ms"],
        "rss_mb": g["rss_mb"] / n["rss_mb"],
    }
    if "floor" in res:
        out["ratios"]["cpu_fraction_vs_floor"] = g["cpu_fraction"] / res["floor"]["cpu_fraction"]
    if NO_LEARNING in res:
        out["no_learning"] = _row(res[NO_LEARNING])
        out["ratios"]["cpu_fraction_learning_on_vs_off"] = g["cpu_fraction"] / res[NO_LEARNING]["cpu_fraction"]
    out["goals"] = {
        "cpu_fraction_le_0.10": g["cpu_fraction"] <= GOALS["cpu_fraction"],
        "cpu_fraction_le_2x_floor": ("floor" in res and g["cpu_fraction"] <= GOALS["vs_floor"]
                                     * res["floor"]["cpu_fraction"]),
        "engine_us_per_frame_le_3": g["engine_us_per_frame"] <= GOALS["engine_us_per_frame"],
        "latency_p99_le_1ms": g["latency_p99_ms"] <= GOALS["latency_p99_ms"],
        "processing_latency_p99_le_1ms": g["processing_latency_p99_ms"] <= 1.0,
        "zero_frames_lost": g["frames_lost"] == 0,
    }
    out["settings"] = {"seconds": seconds, "warmup_s": WARMUP, "interface": interface, "second_row": second_row,
                       "online_learning": learning,
                       "scenario": "drive",
                       "config": "GatewayConfig() defaults: 4 wheels, sincos+encoder, all outputs at default rates",
                       "note": "see the module docstring for what is counted"}
    out["machine"] = m
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--seconds", type=float)
    ap.add_argument("--quick", action="store_true", help="10 s of traffic instead of 60")
    ap.add_argument("--interface", choices=("socketpair", "socketcan", "virtual"), default="socketpair",
                    help="receive path of the measured daemons (default socketpair: kernel can_frame structs "
                    "on an AF_UNIX SEQPACKET pair, read as SocketCAN is)")
    ap.add_argument("--second-row", choices=("virtual", "socketpair", "socketcan", "none"), default="virtual",
                    help="the gateway and the floor again on this interface (default: python-can's virtual bus)")
    ap.add_argument("--targets", default=f"gateway,{NO_LEARNING},naive,floor",
                    help=f"daemons to measure, in order (default gateway,{NO_LEARNING},naive,floor; the goals "
                    "need gateway, naive and floor)")
    ap.add_argument("--no-learning", action="store_true",
                    help="the gateway without its online Sin-Cos calibration (on by default, as in the daemon)")
    ap.add_argument("--channel")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--role", choices=("main", "ecu", "daemon"), default="main", help=argparse.SUPPRESS)
    ap.add_argument("--fd", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--target", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    ap.add_argument("--frames-fd", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    seconds = a.seconds or (10.0 if a.quick else 60.0)
    if a.role == "ecu":
        return ecu_main(a.fd, seconds, a.interface, a.channel, a.seed, a.frames_fd)
    if a.role == "daemon":
        return daemon_main(a.fd, a.target, seconds, a.interface, a.channel, a.result, a.frames_fd,
                           learning=not a.no_learning)
    if not a.json:
        ap.error("--json PATH is required")
    second = None if a.second_row in ("none", a.interface) else a.second_row
    out = run(seconds, a.interface, a.channel, a.seed, order=tuple(a.targets.split(",")), second_row=second,
              learning=not a.no_learning)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps(out, indent=2))
    print(f"-> {a.json}")


if __name__ == "__main__":
    main()
