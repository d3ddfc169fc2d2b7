"""The CLI as a user runs it: simulate -> replay gives decodable outputs that match the truth, and the
replay of a live run's own input log reproduces the live outputs exactly."""
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.outputs import decode_outputs
from gateway.sim import make_scenario

from .live import run_live

DB = load_dbc()
CLI = [str(Path(sys.executable).parent / "can-gateway")]


def cli(*args, check=True):
    p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, timeout=300)
    if check and p.returncode:
        raise AssertionError(f"can-gateway {' '.join(map(str, args))} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p


@pytest.mark.parametrize("scenario,bound", [("constant", 0.5), ("linear", 1.0)])
def test_simulate_then_replay_matches_truth(tmp_path, scenario, bound):
    log, out = tmp_path / "in.log", tmp_path / "out.log"
    cli("simulate", "--scenario", scenario, "--out", log, "--seed", 7)
    assert log.read_text().startswith("(")  # candump -L format
    cli("replay", log, "--out", out)
    dec = decode_outputs(can.LogReader(str(out)), DB)
    sc = make_scenario(scenario)
    for w, c in dec.items():
        valid = c["quality"] == 0
        assert valid.sum() >= 0.9 * len(c["t"])
        err = c["speed"][valid] - sc.wheels[w].at(c["t"][valid] - 0.005)[1]
        assert np.sqrt(np.mean(err ** 2)) < bound, w
        assert len(c["lock_t"]) >= 5 and not np.any(c["locked"] == 1)
        assert np.all(np.isfinite(c["accel"][c["accel_quality"] == 0]))


def test_replay_of_the_abs_braking_locks_and_reports_it(tmp_path):
    log, out = tmp_path / "abs.blf", tmp_path / "abs_out.csv"   # other python-can formats by suffix (ASC would store relative times)
    cli("simulate", "--scenario", "abs", "--out", log)
    cli("replay", log, "--out", out)
    dec = decode_outputs(can.LogReader(str(out)), DB)
    sc = make_scenario("abs")
    for w in dec:
        locked = dec[w]["lock_t"][dec[w]["locked"] == 1]
        assert len(locked) and locked[0] >= sc.lock_time[w] - 0.005 and locked[0] - sc.lock_time[w] < 0.03


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".trc", ".csv", ".mf4"])
def test_every_python_can_log_format_round_trips_through_simulate_and_replay(tmp_path, suffix):
    """The same frames in any format python-can writes give the same estimates as the candump log; ASC and
    TRC store times relative to their start, which moves the output grid, so there only accuracy is compared."""
    args = ["--scenario", "constant", "--duration", 1.5, "--wheel", "FL", "--seed", 4]
    cli("simulate", *args, "--out", tmp_path / "in.log")
    cli("simulate", *args, "--out", tmp_path / f"in{suffix}")
    for name in ("in.log", f"in{suffix}"):
        cli("replay", tmp_path / name, "--out", tmp_path / f"{name}.out.log", "--wheel", "FL")
    ref, got = (list(can.LogReader(str(tmp_path / f"{n}.out.log"))) for n in ("in.log", f"in{suffix}"))
    assert len(got) >= 0.95 * len(ref)
    first = list(can.LogReader(str(tmp_path / f"in{suffix}")))[0].timestamp
    if abs(first - list(can.LogReader(str(tmp_path / "in.log")))[0].timestamp) < 1e-6:   # absolute times kept
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in ref]
    c = decode_outputs(got, DB)["FL"]
    valid = c["quality"] == 0
    t0 = first - list(can.LogReader(str(tmp_path / "in.log")))[0].timestamp
    truth = make_scenario("constant").wheels["FL"].at(c["t"][valid] - t0 - 0.005)[1]
    assert valid.sum() > 100 and np.sqrt(np.mean((c["speed"][valid] - truth) ** 2)) < 0.5


async def test_replay_reproduces_the_live_run(tmp_path):
    run = await run_live("abs", duration=2.0, seed=9)
    log = tmp_path / "live_inputs.log"
    with can.Logger(str(log)) as w:
        for m in run.gateway_inputs:
            m.channel = "vcan0"
            w.on_message_received(m)
    out = tmp_path / "replayed.log"
    cli("replay", log, "--out", out)
    # The daemon starts its output clock at start-up, a replay at the log's first frame: compare from the
    # first input on, without GATEWAY_STATUS (its Uptime and per-second counts depend on that start).
    status_id = DB.get_message_by_name("GATEWAY_STATUS").frame_id
    first_input = round(run.gateway_inputs[0].timestamp, 6) + 0.1   # past the start-up ticks of both
    last_input = round(run.gateway_inputs[-1].timestamp, 6)
    replayed = [m for m in can.LogReader(str(out)) if m.arbitration_id != status_id
                and first_input <= m.timestamp <= last_input]
    live = [m for m in run.gateway_outputs
            if first_input <= m.timestamp <= last_input and m.arbitration_id != status_id]
    late = run.core.counters()["late_frames"]
    if late:   # a frame reached the daemon after the quiet-bus timer had spoken for its tick
        pytest.skip(f"machine too loaded: {late} frame(s) delivered after the timer sent their tick")
    assert len(live) > 700

    def key(m):  # rolling counters start where each run started: everything else must be identical
        d = DB.decode_message(m.arbitration_id, bytes(m.data), decode_choices=False)
        d.pop("Counter", None)
        return m.arbitration_id, d
    assert [key(m) for m in replayed[:len(live)]] == [key(m) for m in live]


def test_bad_wheel_spec_is_a_clear_error(tmp_path):
    p = cli("replay", tmp_path / "x.log", "--out", tmp_path / "y.log", check=False)
    assert p.returncode == 2
    (tmp_path / "x.log").write_text("")
    p = cli("replay", tmp_path / "x.log", "--out", tmp_path / "y.log", "--wheel", "FL:ppr=zero", check=False)
    assert p.returncode == 2 and "ppr = 'zero'" in p.stderr and "integer" in p.stderr
    p = cli("replay", tmp_path / "x.log", "--out", tmp_path / "y.log", "--wheel", "XX", check=False)
    assert p.returncode == 2 and "'XX'" in p.stderr


def test_one_process_per_ecu_gives_the_same_vehicle(tmp_path):
    """`simulate --ecu` (one process per sensor ECU, as on a rig): with one seed, the ECUs' frames together
    are exactly the frames of the whole vehicle simulated at once."""
    common = ["--scenario", "abs", "--duration", "0.4", "--wheel", "FL", "--wheel", "RR", "--seed", "3"]
    cli("simulate", *common, "--out", tmp_path / "all.log")
    parts = []
    for ecu in ("FL.sincos", "FL.encoder", "RR.sincos", "RR.encoder", "ref"):
        out = tmp_path / f"{ecu}.log"
        cli("simulate", *common, "--ecu", ecu, "--out", out)
        frames = list(can.LogReader(str(out)))
        assert frames, ecu
        parts.append(frames)
    ids = [{m.arbitration_id for m in p} for p in parts]
    assert all(len(i) == 1 for i in ids) and len(set.union(*ids)) == 5      # each process one ECU's id

    def key(m):
        return round(m.timestamp, 6), m.arbitration_id, bytes(m.data)
    whole = sorted(key(m) for m in can.LogReader(str(tmp_path / "all.log")))
    assert sorted(key(m) for p in parts for m in p) == whole


def test_mf4_out_of_replay_is_the_candump_outputs(tmp_path):
    """.mf4 (python-can's mf4 extra, asammdf) both ways: simulate writes it, replay reads it and writes it."""
    args = ["--scenario", "constant", "--duration", 0.4, "--wheel", "FL", "--seed", 2]
    cli("simulate", *args, "--out", tmp_path / "in.mf4")
    cli("simulate", *args, "--out", tmp_path / "in.log")
    cli("replay", tmp_path / "in.mf4", "--out", tmp_path / "out.mf4", "--wheel", "FL")
    cli("replay", tmp_path / "in.log", "--out", tmp_path / "out.log", "--wheel", "FL")
    got, ref = (list(can.LogReader(str(tmp_path / n))) for n in ("out.mf4", "out.log"))
    assert len(ref) > 30
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(m.arbitration_id, bytes(m.data)) for m in ref]


def test_the_command_says_which_wheels_it_runs(tmp_path):
    """--wheel FL runs FL only (it replaces the default four): replay and demo say so on stderr, one line."""
    cli("simulate", "--scenario", "constant", "--duration", 0.3, "--out", tmp_path / "in.log")
    p = cli("replay", tmp_path / "in.log", "--out", tmp_path / "out.log", "--wheel", "FL:estimator=mt")
    lines = [x for x in p.stderr.splitlines() if x.startswith("wheels:")]
    assert lines == ["wheels: FL (sincos+encoder, mt: speed 5 ms, accel 10 ms); not run: FR, RL, RR (each needs its own --wheel)"]
    assert set(decode_outputs(can.LogReader(str(tmp_path / "out.log")), DB)) == {"FL"}
    p = cli("replay", tmp_path / "in.log", "--out", tmp_path / "out4.log")
    assert "wheels: FL, FR, RL, RR (sincos+encoder, phase-fit: speed 5 ms, accel 15 ms)" in p.stderr.splitlines()
    p = cli("demo", "--duration", 0.3, "--wheel", "RR:sensors=encoder", "--out", tmp_path / "demo.log")
    assert "wheels: RR (encoder, mt: speed 5 ms, accel 10 ms); not run: FL, FR, RL (each needs its own --wheel)" in p.stderr.splitlines()


def test_allow_empty_replays_a_log_without_gateway_input(tmp_path):
    log = tmp_path / "foreign.log"
    log.write_text("".join(f"({1 + i / 100:.6f}) can0 140#0011223344556677\n" for i in range(20)))
    p = cli("replay", log, "--out", tmp_path / "out.log", check=False)
    assert p.returncode == 2 and "none of its 20 frames is a usable gateway input" in p.stderr
    assert not (tmp_path / "out.log").exists()
    cli("replay", log, "--out", tmp_path / "out.log", "--allow-empty")
    dec = decode_outputs(can.LogReader(str(tmp_path / "out.log")), DB)
    assert dec and all(np.all(c["quality"] != 0) for c in dec.values())     # every output flagged, none valid
