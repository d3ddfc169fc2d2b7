"""Between-wheel and against-reference analysis on a foreign log read through ``--map``.

Synthetic drives in the BRZ log's own format (its DBC, ``examples/brz-map.toml``), each with ONE vehicle
effect the analyser is not told about: it is named, its parameters are recovered within their uncertainty,
and the held-out wheel-speed error after is at least 3x smaller than before.
"""
from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from gateway.analysis import analyze
from gateway.analysis.mapping import MapError, load_map

ROOT = Path(__file__).resolve().parent.parent
MAP = ROOT / "examples" / "brz-map.toml"
DBC_TEXT = """VERSION ""
NS_ :
BS_:
BU_: Vector__XXX
BO_ 208 ID_D0: 8 Vector__XXX
    SG_ STEER_ANGLE : 0|16@1- (0.1, 0) [-450|450] "deg" Vector__XXX
    SG_ GYRO_YAW: 16|9@1- (0.005, 0) [-1.2775|1.2775] "rad/s" Vector__XXX
    SG_ ACCEL_LAT: 48|8@1- (0.2, 0) [-25.4|25.4] "m/s/s" Vector__XXX
    SG_ ACCEL_LONG: 56|8@1- (0.15, 0) [-19.05|19.05] "m/s/s" Vector__XXX
BO_ 209 ID_D1: 4 Vector__XXX
    SG_ SPEED : 0|16@1+ (0.0155168902, 0) [0|300] "m/s" Vector__XXX
    SG_ BRAKE : 16|8@1+ (1.0, 0) [0|100] "%" Vector__XXX
BO_ 212 ID_D4: 8 Vector__XXX
    SG_ WS_FL : 0|16@1+ (0.0155168902, 0) [0|300] "m/s" Vector__XXX
    SG_ WS_FR : 16|16@1+ (0.0155168902, 0) [0|300] "m/s" Vector__XXX
    SG_ WS_RL : 32|16@1+ (0.0155168902, 0) [0|300] "m/s" Vector__XXX
    SG_ WS_RR : 48|16@1+ (0.0155168902, 0) [0|300] "m/s" Vector__XXX
BO_ 340 ID_154: 7 Vector__XXX
    SG_ REVERSE : 49|1@1+ (1, 0) [0|255] "" Vector__XXX
"""
Y = {"FL": 0.76, "RL": 0.77, "FR": -0.76, "RR": -0.77}   # lateral position, left positive (m)


def drive(tmp_path, track=(0.0, 0.0), wheelbase=0.0, slip=(0.0, 0.0), delay=0.0, scale=None, growth=(0.0, 0.0),
          duration=60.0, seed=1):
    """A drive at 50 Hz in the BRZ format: speed 8..28 m/s with accelerations and turns."""
    rng = np.random.default_rng(seed)
    dt = 0.02
    t = np.arange(0, duration, dt)
    V = 18 + 8 * np.sin(2 * np.pi * t / 23.0) + 2 * np.sin(2 * np.pi * t / 7.1)
    a = np.gradient(V, t)
    yaw = 0.25 * np.sin(2 * np.pi * t / 11.0) * np.clip(12.0 / V, 0, 1)
    scale = scale or {}
    ws = {}
    for w in ("FL", "FR", "RL", "RR"):
        front = w[0] == "F"
        b = (track[0] if front else track[1])
        y = np.sign(Y[w]) * b / 2
        lon = V - yaw * y
        v = np.sqrt(lon ** 2 + (yaw * wheelbase) ** 2) if front else lon
        v = v * (1 + (slip[0] if front else slip[1]) * a) * (1 + scale.get(w, 0.0)) \
            * (1 + (growth[0] if front else growth[1]) * V ** 2)
        ws[w] = v + rng.normal(0, 0.003, len(t))
    ref = np.interp(t - delay, t, V)
    db = cantools.database.load_string(DBC_TEXT, "dbc", strict=False)
    m0, m1, m4 = (db.get_message_by_name(n) for n in ("ID_D0", "ID_D1", "ID_D4"))
    msgs = []
    t0 = 1_600_000_000.0
    for i, ti in enumerate(t):
        msgs.append(can.Message(timestamp=t0 + ti, arbitration_id=0xD4, is_extended_id=False, data=m4.encode(
            {f"WS_{w}": float(np.clip(ws[w][i], 0, 300)) for w in ws}, strict=False)))
        msgs.append(can.Message(timestamp=t0 + ti + 0.004, arbitration_id=0xD0, is_extended_id=False, data=m0.encode(
            {"STEER_ANGLE": 0.0, "GYRO_YAW": float(np.clip(yaw[i], -1.27, 1.27)), "ACCEL_LAT": 0.0,
             "ACCEL_LONG": float(np.clip(-a[i], -19, 19))}, strict=False)))
        msgs.append(can.Message(timestamp=t0 + ti, arbitration_id=0xD1, is_extended_id=False,
                                data=m1.encode({"SPEED": float(ref[i]), "BRAKE": 0}, strict=False)))
        if i % 50 == 0:
            msgs.append(can.Message(timestamp=t0 + ti + 0.01, arbitration_id=340, is_extended_id=False,
                                    data=bytes(7)))
    log = tmp_path / "drive.log"
    with can.Logger(str(log)) as wr:
        for m in msgs:
            m.channel = "can0"
            wr.on_message_received(m)
    dbc = tmp_path / "brz.dbc"
    dbc.write_text(DBC_TEXT)
    return log, dbc


def run(tmp_path, log, dbc):
    return analyze(log, tmp_path / "report", dbc=dbc, map_file=MAP, plots=False)


def effect(res, kind, name):
    eff = [e for e in res["vehicle"][kind]["effects"] if e["name"] == name]
    assert eff, f"{name} not found in {kind}: {[e['name'] for e in res['vehicle'][kind]['effects']]}"
    return eff[0]


def close(eff, key, truth, rel=0.03):
    v, s = eff["params"][key], eff["uncertainty"][key]
    assert abs(v - truth) < 3 * s + rel * abs(truth), f"{key}: {v} +- {s}, truth {truth}"


def improved(res, kind, ratio=3.0, wheels=("FL", "FR", "RL", "RR")):
    for w, e in res["wheels"].items():
        if w not in wheels:
            continue
        b, a = e[kind]["error_before"]["speed_rms"], e[kind]["error_after"]["speed_rms"]
        assert a * ratio <= b, f"{w} {kind}: {b} -> {a}"


def test_cornering_track_width(tmp_path):
    res = run(tmp_path, *drive(tmp_path, track=(1.52, 1.54)))
    eff = effect(res, "wheel_speed", "cornering")
    close(eff, "track_front", 1.52)
    close(eff, "track_rear", 1.54)
    improved(res, "wheel_speed")
    assert not eff["corrects"]                      # true wheel motion: never written as a correction
    cal = (tmp_path / "report" / "calibration.toml").read_text()
    assert "[wheels." not in cal


def test_axle_path_radius(tmp_path):
    res = run(tmp_path, *drive(tmp_path, track=(1.52, 1.54), wheelbase=2.57))
    eff = effect(res, "wheel_speed", "axle_path_radius")
    improved(res, "wheel_speed")
    d = eff["params"]["path_front"] - eff["params"]["path_rear"]
    s = np.hypot(eff["uncertainty"]["path_front"], eff["uncertainty"]["path_rear"])
    assert abs(d - 2.57 ** 2) < 3 * s + 0.05 * 2.57 ** 2
    effect(res, "wheel_speed", "cornering")


def test_longitudinal_slip_against_reference(tmp_path):
    res = run(tmp_path, *drive(tmp_path, slip=(0.0, 0.004)))
    eff = effect(res, "wheel_speed_vs_ref", "longitudinal_slip")
    close(eff, "slip_rear", 0.004)
    assert abs(eff["params"]["slip_front"]) < 3 * eff["uncertainty"]["slip_front"] + 2e-4
    improved(res, "wheel_speed_vs_ref", wheels=("RL", "RR"))     # the driven axle


def test_reference_delay(tmp_path):
    res = run(tmp_path, *drive(tmp_path, delay=0.1))
    eff = effect(res, "wheel_speed_vs_ref", "speed_signal_delay")
    close(eff, "delay", -0.1)                        # the reference lags: v_w(t) = V(t + 0.1)
    improved(res, "wheel_speed_vs_ref")


def test_rolling_radius(tmp_path):
    sc = {"FL": 0.01, "FR": -0.004, "RL": 0.006, "RR": -0.008}
    res = run(tmp_path, *drive(tmp_path, scale=sc))
    eff = effect(res, "wheel_speed_vs_ref", "rolling_radius")
    for w, v in sc.items():
        close(eff, f"scale_{w}", v)
    improved(res, "wheel_speed_vs_ref")
    cal = (tmp_path / "report" / "calibration.toml").read_text()
    assert "radius_scale" in cal


def test_radius_growth(tmp_path):
    res = run(tmp_path, *drive(tmp_path, growth=(0.0, 3e-6)))
    eff = effect(res, "wheel_speed_vs_ref", "radius_growth")
    close(eff, "growth_rear", 3e-6)
    improved(res, "wheel_speed_vs_ref", wheels=("RL", "RR"))


def test_clean_drive_adds_nothing(tmp_path):
    res = run(tmp_path, *drive(tmp_path))
    for kind in ("wheel_speed", "wheel_speed_vs_ref"):
        assert res["vehicle"][kind]["effects"] == []
    report = (tmp_path / "report" / "report.md").read_text()
    assert "nothing added" in report


def test_map_errors_name_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[wheels.FL]\nspeed = { message = "ID_D4", signal = "WS_FL", unit = "furlong/s" }\n')
    with pytest.raises(MapError, match=r"speed.unit"):
        load_map(p)
    p.write_text('[wheels.XX]\nspeed = { message = "ID_D4", signal = "WS_FL", unit = "m/s" }\n')
    with pytest.raises(MapError, match=r"wheels.XX"):
        load_map(p)
    p.write_text('[wheels.FL]\nradius = 0.3\n')
    with pytest.raises(MapError, match=r"exactly one of speed or pulses"):
        load_map(p)


PULSE_DBC = """VERSION ""
NS_ :
BS_:
BU_: Vector__XXX
BO_ 400 ABS1: 8 Vector__XXX
    SG_ PULSES_FL : 0|8@1+ (1, 0) [0|255] "" Vector__XXX
    SG_ PULSES_FR : 8|8@1+ (1, 0) [0|255] "" Vector__XXX
    SG_ PULSES_RL : 16|8@1+ (1, 0) [0|255] "" Vector__XXX
    SG_ PULSES_RR : 24|8@1+ (1, 0) [0|255] "" Vector__XXX
BO_ 401 VEH: 8 Vector__XXX
    SG_ VSPEED : 0|16@1+ (0.01, 0) [0|655.35] "km/h" Vector__XXX
    SG_ YAW : 16|16@1- (0.01, 0) [-327.68|327.67] "deg/s" Vector__XXX
"""
PULSE_MAP = """dbc = "pulses.dbc"
[wheels.FL]
pulses = { message = "ABS1", signal = "PULSES_FL", wrap = 256, ppr = 48 }
radius = 0.30
[wheels.FR]
pulses = { message = "ABS1", signal = "PULSES_FR", wrap = 256, ppr = 48 }
radius = 0.30
[wheels.RL]
pulses = { message = "ABS1", signal = "PULSES_RL", wrap = 256, ppr = 48 }
radius = 0.30
[wheels.RR]
pulses = { message = "ABS1", signal = "PULSES_RR", wrap = 256, ppr = 48 }
radius = 0.30
[vehicle]
ref_speed = { message = "VEH", signal = "VSPEED", unit = "km/h" }
yaw_rate = { message = "VEH", signal = "YAW", unit = "deg/s" }
"""


def test_a_foreign_log_with_wrapping_pulse_counters_and_km_per_h(tmp_path):
    """Another vehicle's format: 8-bit tone-wheel pulse counters (wrapping every 256 pulses, several times a
    second) instead of speeds, the reference in km/h and the yaw rate in deg/s. The analysis reads it
    through the map, recovers the cornering track width and the rolling radius of the one wheel with
    another tyre, and says which signal it used."""
    dt, duration, r = 0.01, 60.0, 0.30
    t = np.arange(0, duration, dt)
    V = 18 + 8 * np.sin(2 * np.pi * t / 23.0)
    yaw = 0.25 * np.sin(2 * np.pi * t / 11.0) * np.clip(12.0 / V, 0, 1)
    db = cantools.database.load_string(PULSE_DBC, "dbc", strict=False)
    abs1, veh = db.get_message_by_name("ABS1"), db.get_message_by_name("VEH")
    counts = {}
    for w in ("FL", "FR", "RL", "RR"):
        v = (V - yaw * np.sign(Y[w]) * 0.75) * (1.02 if w == "RR" else 1.0)   # track 1.5 m; RR tyre 2 % larger
        counts[w] = np.floor(np.cumsum(v / r * dt) * 48 / (2 * np.pi)).astype(int)
    msgs = []
    for i, ti in enumerate(t):
        msgs.append(can.Message(timestamp=1_700_000_000 + ti, arbitration_id=400, is_extended_id=False,
                                data=abs1.encode({f"PULSES_{w}": int(counts[w][i] % 256) for w in counts})))
        msgs.append(can.Message(timestamp=1_700_000_000 + ti + 0.002, arbitration_id=401, is_extended_id=False,
                                data=veh.encode({"VSPEED": float(V[i] * 3.6), "YAW": float(np.degrees(yaw[i]))})))
    log = tmp_path / "pulses.log"
    with can.Logger(str(log)) as wr:
        for m in msgs:
            m.channel = "can0"
            wr.on_message_received(m)
    (tmp_path / "pulses.dbc").write_text(PULSE_DBC)
    (tmp_path / "pulses.toml").write_text(PULSE_MAP)
    res = analyze(log, tmp_path / "report", map_file=tmp_path / "pulses.toml", plots=False)
    assert set(res["wheels"]) == {"FL", "FR", "RL", "RR"}
    names = {e["name"] for e in res["vehicle"]["wheel_speed_vs_ref"]["effects"]}
    assert "rolling_radius" in names, names
    rr = effect(res, "wheel_speed_vs_ref", "rolling_radius")
    assert abs(rr["params"]["scale_RR"] - 0.02) < 0.003, rr["params"]
    assert abs(rr["params"]["scale_FL"]) < 0.003
    corner = effect(res, "wheel_speed_vs_ref", "cornering")
    close(corner, "track_front", 1.5, rel=0.05)
