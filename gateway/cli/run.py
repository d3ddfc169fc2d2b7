"""``can-gateway run``: the daemon on a CAN interface."""
from __future__ import annotations

import asyncio
import logging
import signal
import sys
import threading

import click

from .common import (FiniteFloatRange, check_interface, config_option, dbc_option, load_calibration_file,
                     make_config, scenario_type, wheel_option, wheels_summary)

log = logging.getLogger("gateway")


@click.command("run")
@click.option("--interface", help="python-can interface (socketcan, virtual, pcan, kvaser, ...). Default: [bus] or virtual.")
@click.option("--channel", help="Channel (can0, vcan0, ...). Default: [bus] or vcan0.")
@dbc_option
@wheel_option
@config_option
@click.option("--calibration", type=click.Path(exists=True, dir_okay=False),
              help="calibration.toml written by 'can-gateway analyze'.")
@click.option("--record", "record_dir", type=click.Path(file_okay=False),
              help="Write every frame received and sent to rotating candump logs in this directory.")
@click.option("--record-max-mb", type=FiniteFloatRange(0.1, 10000), default=64.0, show_default=True,
              help="Size at which a record file is rotated.")
@click.option("--simulate", "scenario", type=scenario_type(), help="With --interface virtual: also run the simulated sensor ECUs "
              "of this scenario in this process (the embedded default), paced in real time.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed for --simulate.")
@click.option("--duration", type=FiniteFloatRange(0.0, min_open=True), help="Stop after this many seconds (default: run until SIGINT/SIGTERM).")
@click.option("--rcvbuf", type=click.IntRange(1024), help="SocketCAN receive buffer in bytes (default: room "
              "for 3 s of full load, about 8 MiB; the kernel counts what overflows it).")
@click.option("--no-learning", is_flag=True, help="Do not learn the Sin-Cos calibration online (learning is on "
              "by default, with its safety rules; README 'Online calibration').")
@click.option("--reset-learning", is_flag=True, help="Forget the learned calibration (its state files) before starting.")
def command(interface, channel, dbc, wheels, config_file, calibration, record_dir, record_max_mb, scenario, seed,
            duration, rcvbuf, no_learning, reset_learning):
    """Run the gateway daemon until SIGINT or SIGTERM (exit 0), or a bus failure (exit 75)."""
    cfg = make_config(config_file, wheels, interface=interface, channel=channel, dbc=dbc, calibration=calibration)
    check_interface(cfg.bus.interface, "--interface" if interface else "[bus] interface")
    if scenario and cfg.bus.interface != "virtual":
        raise click.UsageError("--simulate needs --interface virtual (on a real bus use 'can-gateway simulate')")
    cal = load_calibration_file(cfg.calibration) if cfg.calibration else None
    from ..core import GatewayCore          # the engine (numba) only once the command line has been checked
    from ..daemon import acceptance_filters, open_bus, serve
    logging.getLogger().setLevel(min(logging.getLogger().level, logging.INFO))
    core = GatewayCore(cfg, calibration=cal)
    log.info("engine ready in %.2f s (compiled, or loaded from numba's cache)", core.warm_up())
    from ..learning_state import LearningStore, default_directory, keep_saved
    learning = LearningStore(core, default_directory(cfg.bus.channel), enabled=not no_learning)
    if reset_learning:
        learning.reset()
    learning.load()
    recorder = None
    if record_dir:
        from ..record import Recorder
        try:
            recorder = Recorder(record_dir, cfg.bus.channel, int(record_max_mb * 1e6))
        except ValueError as exc:
            raise click.UsageError(str(exc)) from None
    try:
        filters = acceptance_filters(core.db)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        bus = open_bus(cfg, can_filters=filters)
    except Exception as exc:  # python-can raises many kinds here; all mean "cannot open"
        raise click.ClickException(f"cannot open {cfg.bus.interface} channel {cfg.bus.channel}: {exc}") from None
    log.info("gateway on %s/%s, wheels: %s", cfg.bus.interface, cfg.bus.channel, wheels_summary(cfg))
    ecu_stop = threading.Event()
    ecu_thread = _start_simulated_ecus(cfg, scenario, seed, ecu_stop) if scenario else None

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        if duration:
            loop.call_later(duration, stop.set)
        saver = asyncio.create_task(keep_saved(learning))   # every minute, between two engine calls
        try:
            return await serve(core, bus, stop, recorder=recorder, rcvbuf=rcvbuf)
        finally:
            saver.cancel()

    try:
        code = asyncio.run(main())
    finally:
        learning.save()
        ecu_stop.set()
        if ecu_thread is not None:
            ecu_thread.join(2.0)
        bus.shutdown()
        if recorder is not None:
            recorder.close()
            log.info("recorded %d frames in %s", recorder.frames, record_dir)
    sys.exit(code)


def _start_simulated_ecus(cfg, scenario, seed, stop) -> threading.Thread:
    import can

    from ..sim import generate_frames, make_scenario, send_frames
    from ..sim.ecu import sensors_for
    try:
        sc = make_scenario(scenario, radius=next(iter(cfg.wheels.values())).radius)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    frames = generate_frames(sc, sensors_for(cfg), seed=seed)
    ecu_bus = can.Bus(interface="virtual", channel=cfg.bus.channel)

    def ecus():
        try:
            send_frames(ecu_bus, frames, realtime=True, stop=stop)
        finally:
            ecu_bus.shutdown()
        log.info("simulated ECUs finished scenario %s", scenario)

    th = threading.Thread(target=ecus, name="simulated-ecus", daemon=True)
    th.start()
    return th
