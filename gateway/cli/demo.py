"""``can-gateway demo``: simulated ECUs and the gateway on python-can's virtual bus, in one process.

Three bus handles share one virtual channel: the simulated sensor ECUs send,
the gateway daemon (the very ``serve`` loop of ``run``) receives and sends, and
a monitor - standing in for the ABS controller and the logger - decodes the
gateway's frames with cantools by their ICD names and prints them beside the
simulator's truth. Everything the monitor saw is written to a log at the end.
"""
from __future__ import annotations

import asyncio
import math
import os
import sys
import time

import click

from .common import OutputFile, announce_wheels, duration_option, make_config, scenario_type, wheel_option


@click.command("demo")
@click.option("--scenario", type=scenario_type(), default="lock", show_default=True,
              help="Simulator scenario (see 'simulate --help').")
@duration_option("Seconds, at most 600 (default: the scenario's length).", maximum=600.0)
@click.option("--out", default="demo.log", show_default=True, type=OutputFile(log=True),
              help="Log of every frame on the bus (inputs and outputs); format by suffix.")
@wheel_option
@click.option("--seed", type=int, default=1, show_default=True)
def command(scenario, duration, out, wheels, seed):
    """A braking manoeuvre of a few seconds, live, with the truth beside the gateway's outputs."""
    cfg = make_config(None, wheels)
    announce_wheels(cfg)
    ok = asyncio.run(_demo(cfg, scenario, duration, out, seed))
    sys.exit(0 if ok else 1)


async def _demo(cfg, scenario, duration, out, seed) -> bool:
    import can

    from ..core import GatewayCore
    from ..daemon import acceptance_filters, serve
    from ..sim import generate_frames, make_scenario
    from ..sim.ecu import send_frames_async, sensors_for

    radius = next(iter(cfg.wheels.values())).radius
    sc = make_scenario(scenario, duration, radius=radius)
    frames = generate_frames(sc, sensors_for(cfg), seed=seed)
    channel = f"demo-{os.getpid()}"
    core = GatewayCore(cfg)
    # Compiled before the ECUs start: on a first run after an install the compile takes about a minute,
    # and sensor frames sent meanwhile would queue up unread, leaving the whole table empty.
    click.echo("demo: preparing the engine (compiled on the first run after an install, about a minute; "
               "loaded from the cache after that) ...")
    click.echo(f"demo: engine ready in {core.warm_up():.1f} s")
    db = core.db
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    gw_bus = can.Bus(interface="virtual", channel=channel, can_filters=acceptance_filters(db))
    mon_bus = can.Bus(interface="virtual", channel=channel)
    seen: list[can.Message] = []
    latest: dict[str, dict] = {}      # per output message: its decoded signals and "_t", the scenario time it arrived
    out_ids = {m.frame_id: m for m in db.messages if m.senders == ["GATEWAY"]}
    # An output's instant is the scenario time of the newest sensor frame sent before it: the monitor sees
    # the bus in send order, and the ECUs send ``frames`` in order. (Pairing by a clock put each output
    # beside a later truth whenever the ECUs' pacing or the monitor's queue ran behind.)
    clock = {"inputs": 0, "now": -math.inf}

    def monitor(msg):
        seen.append(msg)
        m = out_ids.get(msg.arbitration_id)
        if m is None:
            clock["inputs"] += 1
            clock["now"] = frames[min(clock["inputs"], len(frames)) - 1].timestamp
            return
        if clock["inputs"] >= len(frames):
            return      # after the sensors stopped every output rightly reads "not available": keep the last ones
        sig = {k: (math.nan if str(v) == "NotAvailable" else float(getattr(v, "value", v)))
               for k, v in m.decode(msg.data).items()}
        sig["_t"] = clock["now"]
        latest[m.name] = sig

    loop = asyncio.get_running_loop()
    mon = can.Notifier(mon_bus, [monitor], loop=loop)
    stop = asyncio.Event()
    gw = asyncio.create_task(serve(core, gw_bus, stop))
    tty = sys.stdout.isatty()
    note = delay_note(cfg)
    click.echo(f"demo: scenario '{scenario}', {sc.duration:g} s, {len(frames)} sensor frames on virtual channel {channel}")
    start = time.monotonic()
    shown = False
    ecus = asyncio.create_task(send_frames_async(ecu_bus, frames))
    while True:
        await asyncio.wait([ecus], timeout=0.25 if tty else 0.5)
        if ecus.done() or time.monotonic() - start >= sc.duration:
            break
        if all(latest.get(f"WHEEL_SPEED_{w}", {}).get("Quality", 3) <= 1 for w in cfg.wheels) or shown:
            # the first table once every wheel has a usable speed: a table of "nan" tells a newcomer nothing
            _table(sc, latest, clock["now"], cfg, tty, note)
            shown = True
    await ecus
    for _ in range(1000):       # let the monitor catch up with the bus (at most 10 s: a loaded machine)
        if clock["inputs"] >= len(frames):
            break
        await asyncio.sleep(0.01)
    for _ in range(1000):       # and the gateway with its socket, so that no sent frame goes unread
        if core.counters()["received"] >= len(frames):
            break
        await asyncio.sleep(0.01)
    _table(sc, latest, sc.duration, cfg, False, note)
    stop.set()
    code = await gw
    mon.stop()
    for b in (ecu_bus, gw_bus, mon_bus):
        b.shutdown()
    with can.Logger(out) as writer:
        for m in seen:
            m.channel = "vcan0"
            writer.on_message_received(m)
    c = core.counters()
    click.echo(f"gateway: {c['received']} frames in, {sum(c['sent'].values())} out, rejected "
               f"{sum(c['rejected'].values())}, lost {c['lost_input_frames']}; bus log -> {out}")
    return code == 0


def delay_note(cfg) -> str:
    """One line for under the table: each wheel's acceleration delay and its expected noise at constant
    speed (the estimator's white-noise figure at the ICD's 6 mV on 4.5 V), and how to trade them."""
    from ..estimators import declared_delays
    from ..estimators.base import ms
    from ..estimators.bounds import phase_noise_sigma
    from .common import delay_estimator_of
    parts: dict[str, list] = {}
    for w, spec in cfg.wheels.items():
        est = delay_estimator_of(spec)
        d, da = declared_delays(est)
        noise = getattr(est, "white_noise_rms", None)
        text = f"accel {ms(da, 3)} behind (speed {ms(d, 3)})"
        if noise is not None:
            text += f", noise ~{noise(phase_noise_sigma())[1]:.0f} rad/s^2 RMS at constant speed (6 mV on 4.5 V)"
        parts.setdefault(f"{spec.delay_estimator} " + text, []).append(w)
    first = next(iter(cfg.wheels))
    return ("; ".join(f"{', '.join(ws)}: {t}" for t, ws in parts.items()) +
            f"; longer is quieter and slower: --wheel {first}:accel-delay=30ms")


def _table(sc, latest, t, cfg, redraw, note=""):
    """One table: each wheel's latest outputs, each beside the simulator's truth at that output's instant
    (the scenario time of the newest sensor frame before it); ``t`` is the newest sensor frame's."""
    t = min(max(t, 0.0), sc.duration)
    lines = [f"t = {t:5.2f} s   vehicle {float(sc.vehicle_speed_at(t)):5.1f} m/s   (truth: at each output's instant)",
             "wheel  speed rad/s (truth)   accel rad/s^2 (truth)   Q  locked  slip %"]
    for w in cfg.wheels:
        s = latest.get(f"WHEEL_SPEED_{w}", {})
        a = latest.get(f"WHEEL_ACCEL_{w}", {})
        lk = latest.get(f"WHEEL_LOCK_{w}", {})
        wt = sc.wheels[w].at(min(s.get("_t", t), sc.duration))[1]
        at = sc.wheels[w].at(min(a.get("_t", t), sc.duration))[2]
        sp = s.get("Speed", math.nan)
        slip = lk.get("Slip", math.nan)
        lines.append(f"{w:5}  {sp:8.2f} ({float(wt):8.2f})   {a.get('Accel', math.nan):9.1f} ({float(at):9.1f})"
                     f"   {int(s['Quality']) if 'Quality' in s else '-'}  {'LOCK' if lk.get('Locked') else '  - '}   "
                     f"{'n/a' if math.isnan(slip) else int(slip)}")
    if note:
        lines.append(note)
    text = "\n".join(lines)
    click.echo(("\x1b[H\x1b[2J" + text) if redraw else text + "\n")
