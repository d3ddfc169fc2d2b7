"""``analyze --map`` on other people's vehicle logs (issue 11, points 1-7).

Each test writes a synthetic drive in a production vehicle's format - its DBC as the maker wrote it (an
unused VAL_ entry, a stray attribute), several buses, coarse quantised signals at 83 Hz - with a known truth,
and checks that the analysis reads the right signals, keeps only physically plausible effects, tells a
speedometer from the tyres, finds effects that only pay together, and judges vehicle effects on their band.
"""
from __future__ import annotations

import json
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from click.testing import CliRunner

from gateway.analysis import analyze
from gateway.analysis.mapping import MapError, load_foreign_dbc
from gateway.cli import main

from .test_analysis_vehicle import DBC_TEXT as BRZ_DBC

# the BRZ-like DBC of the vehicle tests, with an engine and a gearbox message and attributes
DBC_TEXT = BRZ_DBC + """BO_ 320 ID_140: 8 Vector__XXX
    SG_ RPM : 16|14@1+ (1.0, 0) [0|10000] "rpm" Vector__XXX
BO_ 321 ID_141: 8 Vector__XXX
    SG_ GEAR : 48|4@1+ (1, 0) [0|6] "" Vector__XXX
BA_DEF_ BO_ "GenMsgCycleTime" INT 0 10000;
BA_ "GenMsgCycleTime" BO_ 212 20;
VAL_ 321 GEAR 0 "P" 1 "R" 2 "N" 3 "D" ;
"""
# what opendbc files carry and cantools 45 refuses even with strict=False
MAKER_EXTRAS = """BA_ "GenSigStartValue" SG_ 212 WS_FL 0;
VAL_ 295 GEAR 0 "P" 1 "R" 2 "N" 3 "D" ;
"""
Y = {"FL": 0.8, "RL": 0.8, "FR": -0.8, "RR": -0.8}       # half track 0.8 m, left positive

MAP = """dbc = "vehicle.dbc"
{top}
[wheels.FL]
speed = {{ message = "ID_D4", signal = "WS_FL", unit = "m/s" }}
radius = 0.31
[wheels.FR]
speed = {{ message = "ID_D4", signal = "WS_FR", unit = "m/s" }}
radius = 0.31
[wheels.RL]
speed = {{ message = "ID_D4", signal = "WS_RL", unit = "m/s" }}
radius = 0.31
[wheels.RR]
speed = {{ message = "ID_D4", signal = "WS_RR", unit = "m/s" }}
radius = 0.31
[vehicle]
yaw_rate = {{ message = "ID_D0", signal = "GYRO_YAW", unit = "rad/s"{yaw_extra} }}
accel_long = {{ message = "ID_D0", signal = "ACCEL_LONG", unit = "m/s^2"{ax_extra} }}
{vehicle_extra}
"""


def profile(t, kind):
    if kind == "triangle":
        # accelerates at +1 m/s^2 for 10 s, brakes at -1 m/s^2 for 10 s: with the log's 10 s blocks the
        # training blocks are all acceleration and the held-out ones all braking
        # (1 +- 0.6) m/s^2, so that speed and speed x acceleration are not collinear within a block
        acc = np.where(np.mod(t, 20.0) < 10, 1.0, -1.0) * (1 + 0.6 * np.sin(2 * np.pi * t / 2.5))
        return 10.0 + np.concatenate(([0.0], np.cumsum(0.5 * (acc[1:] + acc[:-1]) * np.diff(t))))
    return 18 + 8 * np.sin(2 * np.pi * t / 23.0) + 2 * np.sin(2 * np.pi * t / 7.1)


def drive(tmp_path, *, duration=60.0, rate=50.0, kind="sine", track=1.6, slip=(0.0, 0.0), scale=None,
          speedometer=None, ref="truth", yaw_noise=0.0, yaw_sign=1.0, ax_sign=1.0, second_bus=False,
          maker_dbc=True, reverse_s=(), yaw_amp=0.25, seed=1):
    """A drive in the format above; returns (log, truth arrays). ``speedometer``: the reference SPEED is
    that factor x the front axle's mean *measured* wheel speed (a speedometer) instead of the truth."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate
    t = np.arange(0, duration, dt)
    V = profile(t, kind)
    a = np.gradient(V, t)
    yaw = yaw_amp * np.sin(2 * np.pi * t / 11.0) * np.clip(12.0 / V, 0, 1)
    back = np.zeros(len(t), bool)
    for t0, t1 in reverse_s:
        back |= (t >= t0) & (t < t1)
    direction = np.where(back, -1.0, 1.0)
    scale = scale or {}
    ws = {}
    for w in ("FL", "FR", "RL", "RR"):
        front = w[0] == "F"
        lon = np.abs(V - direction * yaw * np.sign(Y[w]) * track / 2)     # |u - yaw y|, u = direction V
        v = lon * (1 + (slip[0] if front else slip[1]) * a) * (1 + scale.get(w, 0.0))
        ws[w] = v + rng.normal(0, 0.01, len(t))
    db = cantools.database.load_string(DBC_TEXT, "dbc", strict=False)
    m0, m1, m4, m141 = (db.get_message_by_name(n) for n in ("ID_D0", "ID_D1", "ID_D4", "ID_141"))
    q = 0.0155168902
    wsq = {w: np.round(np.clip(v, 0, 300) / q) * q for w, v in ws.items()}     # what goes on the bus
    if speedometer is not None:
        refv = speedometer * 0.5 * (wsq["FL"] + wsq["FR"])
    else:
        refv = V
    yaw_meas = yaw_sign * yaw + rng.normal(0, yaw_noise, len(t))        # the body's yaw rate, as measured
    steer = np.degrees(yaw * direction) * 15.0               # steering-wheel angle (deg) of that yaw rate
    a_lat = yaw * direction * V                              # centripetal, positive to the left
    msgs = []
    t0 = 1_650_000_000.0
    for i, ti in enumerate(t):
        msgs.append(can.Message(timestamp=t0 + ti, arbitration_id=0xD4, is_extended_id=False, channel="can0",
                                data=m4.encode({f"WS_{w}": float(wsq[w][i]) for w in ws}, strict=False)))
        msgs.append(can.Message(timestamp=t0 + ti + 0.001, arbitration_id=0xD0, is_extended_id=False,
                                channel="can0", data=m0.encode(
                                    {"STEER_ANGLE": float(np.clip(steer[i], -450, 450)), "GYRO_YAW":
                                     float(np.clip(yaw_meas[i], -1.27, 1.27)), "ACCEL_LAT": float(
                                         np.clip(a_lat[i], -25, 25)),
                                     "ACCEL_LONG": float(np.clip(ax_sign * a[i], -19, 19))}, strict=False)))
        msgs.append(can.Message(timestamp=t0 + ti + 0.002, arbitration_id=0xD1, is_extended_id=False,
                                channel="can0", data=m1.encode({"SPEED": float(np.clip(refv[i], 0, 300)), "BRAKE": 0},
                                                               strict=False)))
        if second_bus:
            # another ECU's 6-byte message with the same id 0xD0 on the second bus
            msgs.append(can.Message(timestamp=t0 + ti + 0.003, arbitration_id=0xD0, is_extended_id=False,
                                    channel="can1", data=bytes(rng.integers(0, 256, 6, dtype=np.uint8))))
        if i % 10 == 0:
            msgs.append(can.Message(timestamp=t0 + ti + 0.004, arbitration_id=0x141, is_extended_id=False,
                                    channel="can0", data=m141.encode({"GEAR": 1 if back[i] else 3})))
    log = tmp_path / "drive.log"
    with can.Logger(str(log)) as wr:
        for m in msgs:
            wr.on_message_received(m)
    (tmp_path / "vehicle.dbc").write_text(DBC_TEXT + (MAKER_EXTRAS if maker_dbc else ""))
    return log


def write_map(tmp_path, top="", yaw_extra="", ax_extra="", ref=True, ref_extra="", vehicle_extra="", yaw=True):
    extra = vehicle_extra
    if ref:
        extra += f'\nref_speed = {{ message = "ID_D1", signal = "SPEED", unit = "m/s"{ref_extra} }}'
    p = tmp_path / "map.toml"
    text = MAP.format(top=top, yaw_extra=yaw_extra, ax_extra=ax_extra, vehicle_extra=extra)
    if not yaw:
        text = "\n".join(ln for ln in text.split("\n") if not ln.startswith("yaw_rate"))
    p.write_text(text)
    return p


def run(tmp_path, log, mp):
    return analyze(log, tmp_path / "report", map_file=mp, plots=False)


def effect(res, kind, name):
    eff = [e for e in res["vehicle"][kind]["effects"] if e["name"] == name]
    assert eff, f"{name} not found in {kind}: {[e['name'] for e in res['vehicle'][kind]['effects']]}"
    return eff[0]


def names(res, kind):
    return {e["name"] for e in res["vehicle"][kind]["effects"]}


# ---------------------------------------------------------------- 1. several buses
def test_same_id_on_two_buses_is_an_error_naming_them_then_read_from_the_named_bus(tmp_path):
    log = drive(tmp_path, second_bus=True)
    with pytest.raises(MapError, match=r"0xD0.*several buses.*can0.*can1"):
        run(tmp_path, log, write_map(tmp_path))
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "cli"), "--map",
                                  str(write_map(tmp_path)), "--no-plots", "-q"])
    assert r.exit_code == 2 and "can1" in r.output and "Traceback" not in r.output, r.output
    res = run(tmp_path, log, write_map(tmp_path, top='bus = "can0"'))
    assert "0x0D0" in res["buses"]["can1"]["ignored"]
    assert "ID_D0 (0xD0)" in res["buses"]["can0"]["used"]
    assert res["buses"]["can0"]["used"]["ID_D0 (0xD0)"] == ["ACCEL_LONG", "GYRO_YAW"]
    corner = effect(res, "wheel_speed", "cornering")
    assert abs(corner["params"]["track_front"] - 1.6) < 0.05, corner["params"]
    # the acceleration read from the right bus follows the speed
    check = [c for c in res["vehicle"]["wheel_speed_vs_ref"]["input_checks"] if c["input"] == "accel_long"][0]
    assert check["ok"], check
    report = (tmp_path / "report" / "report.md").read_text()
    assert "| can1 |" in report and "0x0D0" in report
    assert "1. **Buses**: 2 in the log (can0, can1)" in report           # the per-point account


def test_a_bus_per_message_overrides_the_default(tmp_path):
    log = drive(tmp_path, second_bus=True)
    mp = write_map(tmp_path, yaw_extra=', bus = "can0"', ax_extra=', bus = "can1"')
    with pytest.raises(MapError, match=r"8 bytes in the DBC but \[6\] bytes on bus 'can1'"):
        run(tmp_path, log, mp)


# ---------------------------------------------------------------- 2. the maker's DBC as it is
def test_maker_dbc_unused_val_entry_and_stray_attribute_are_dropped_with_a_warning(tmp_path):
    log = drive(tmp_path, maker_dbc=True)
    res = run(tmp_path, log, write_map(tmp_path))
    notes = " ".join(res["notes"])
    assert "VAL_ 295 GEAR" in notes and "GenSigStartValue" in notes, notes
    assert res["vehicle"]["wheel_speed"]["effects"], "the analysis went on"
    report = (tmp_path / "report" / "report.md").read_text()
    assert "VAL_ 295 GEAR" in report
    # the same DBC given with --dbc on the command line
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "cli"), "--map",
                                  str(write_map(tmp_path)), "--dbc", str(tmp_path / "vehicle.dbc"), "--no-plots"])
    assert r.exit_code == 0 and "warning: DBC vehicle.dbc line 28: dropped `VAL_ 295 GEAR" in r.output, r.output


def test_dbc_that_cannot_be_read_is_one_line_with_file_and_line(tmp_path):
    log = drive(tmp_path)
    bad = DBC_TEXT.replace("SG_ WS_FR : 16|16@1+", "SG_ WS_FR 16|16@1+")      # a mapped message's signal
    (tmp_path / "vehicle.dbc").write_text(bad)
    with pytest.raises(MapError, match=r"vehicle.dbc line 15: Invalid syntax"):
        load_foreign_dbc(tmp_path / "vehicle.dbc", {("ID_D4", "WS_FR")})
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "cli"), "--map",
                                  str(write_map(tmp_path)), "--no-plots", "-q"])
    assert r.exit_code == 2 and "line 15" in r.output and "Traceback" not in r.output, r.output
    # the same broken line in a message the map does not use is dropped with a warning
    (tmp_path / "vehicle.dbc").write_text(DBC_TEXT.replace("SG_ RPM : 16|14@1+", "SG_ RPM 16|14@1+"))
    db, warn = load_foreign_dbc(tmp_path / "vehicle.dbc", {("ID_D4", "WS_FR")})
    assert "ID_D4" in [m.name for m in db.messages] and "ID_140 is not mapped" in warn[0], warn


# ---------------------------------------------------------------- 3. map roles and units
def test_reference_in_rpm_uses_its_radius_and_reverse_from_an_enumerated_gear(tmp_path):
    log = drive(tmp_path, reverse_s=[(0.0, 6.0)])
    # the reference is an output-shaft-like speed in rpm of a 0.31 m wheel: SPEED's bits read as rpm
    mp = write_map(tmp_path, ref_extra=", scale = 0.31", vehicle_extra='reverse = { message = "ID_141", '
                   'signal = "GEAR", equals = "R" }\nsteer_angle = { message = "ID_D0", signal = "STEER_ANGLE", '
                   'unit = "deg" }\naccel_lat = { message = "ID_D0", signal = "ACCEL_LAT", unit = "m/s^2" }')
    txt = mp.read_text().replace('signal = "SPEED", unit = "m/s", scale = 0.31',
                                 'signal = "SPEED", unit = "rpm", radius = 0.31, scale = 30.8014')
    mp.write_text(txt)                  # SPEED (m/s) x 30.80 = rpm of a 0.31 m wheel
    res = run(tmp_path, log, mp)
    assert "rolling_radius" not in names(res, "wheel_speed_vs_ref")       # the reference is right in m/s
    before = res["wheels"]["FL"]["wheel_speed_vs_ref"]["error_before"]["speed_rms_mps"]
    assert before < 0.3, before                # rpm without the radius: 2.2 x the speed
    corner = effect(res, "wheel_speed", "cornering")                      # reversing handled by the gear
    assert abs(corner["params"]["track_front"] - 1.6) < 0.05
    checks = {c["against"]: c for c in res["vehicle"]["wheel_speed"]["input_checks"]}
    assert checks["lateral acceleration / speed"]["ok"] and checks["the steering angle"]["ok"], checks


def test_per_signal_latency_is_undone(tmp_path):
    log = drive(tmp_path, speedometer=None)
    # declared latency of the yaw rate that is not there: the cornering fit degrades by the shift
    res_wrong = run(tmp_path, log, write_map(tmp_path, yaw_extra=", latency = 0.4"))
    res_right = run(tmp_path, log, write_map(tmp_path))
    g_wrong = effect(res_wrong, "wheel_speed", "cornering")["heldout_gain"]
    g_right = effect(res_right, "wheel_speed", "cornering")["heldout_gain"]
    assert g_right > g_wrong + 0.02, (g_right, g_wrong)
    with pytest.raises(MapError, match=r"latency = 40 is not valid"):
        run(tmp_path, log, write_map(tmp_path, yaw_extra=", latency = 40"))


# ---------------------------------------------------------------- 4. plausibility and sign
def test_yaw_rate_of_the_wrong_sign_is_named_not_fitted_as_a_negative_track(tmp_path):
    log = drive(tmp_path, yaw_sign=-1.0)
    res = run(tmp_path, log, write_map(tmp_path))
    for kind in ("wheel_speed", "wheel_speed_vs_ref"):
        assert "cornering" not in names(res, kind)
        rej = [r for r in res["vehicle"][kind]["implausible"] if r["name"] == "cornering"]
        assert rej and "sign looks wrong" in rej[0]["problems"][0], res["vehicle"][kind]["implausible"]
        assert rej[0]["params"]["track_front"] < -1.5
    cal = (tmp_path / "report" / "calibration.toml").read_text()
    assert "track" not in cal
    assert "yaw_rate (ID_D0.GYRO_YAW): its sign looks wrong" in (tmp_path / "report" / "report.md").read_text()


def test_acceleration_against_the_speed_is_named_and_the_slip_keeps_its_sign(tmp_path):
    log = drive(tmp_path, ax_sign=-1.0, slip=(0.0, 0.004))
    res = run(tmp_path, log, write_map(tmp_path))
    v = res["vehicle"]["wheel_speed_vs_ref"]
    check = [c for c in v["input_checks"] if c["input"] == "accel_long"][0]
    assert not check["ok"] and "sign looks wrong" in check["verdict"]
    slip = effect(res, "wheel_speed_vs_ref", "longitudinal_slip")
    assert abs(slip["params"]["slip_rear"] - 0.004) < 0.0008, slip["params"]


def test_wheel_speed_in_the_wrong_unit_is_named(tmp_path):
    log = drive(tmp_path)
    mp = write_map(tmp_path)
    mp.write_text(mp.read_text().replace('signal = "WS_RR", unit = "m/s"', 'signal = "WS_RR", unit = "m/s", scale = 3.6'))
    res = run(tmp_path, log, mp)
    rej = [r for r in res["vehicle"]["wheel_speed_vs_ref"]["implausible"] if r["name"] == "rolling_radius"]
    assert rej and "3.6 (km/h vs m/s)" in " ".join(rej[0]["problems"]), res["vehicle"]["wheel_speed_vs_ref"]
    assert "radius_scale" not in (tmp_path / "report" / "calibration.toml").read_text()


# ---------------------------------------------------------------- 5. the reference is not the truth
def test_speedometer_scale_is_the_reference_not_the_tyres(tmp_path):
    log = drive(tmp_path, speedometer=1.02, scale={"RR": 0.01})
    res = run(tmp_path, log, write_map(tmp_path))
    v = res["vehicle"]["wheel_speed_vs_ref"]
    rc = v["reference_check"]
    assert rc["from_wheels"] and rc["found"] and rc["wheels"] == "front axle", rc
    assert abs(rc["scale"] - 1.02) < 0.002, rc
    rr = effect(res, "wheel_speed_vs_ref", "rolling_radius")["params"]
    assert abs(rr["scale_RR"] - 0.01) < 0.002 and abs(rr["scale_FL"]) < 0.002, rr   # differences only
    assert "radius_scale" not in (tmp_path / "report" / "calibration.toml").read_text()
    assert "speedometer" in (tmp_path / "report" / "report.md").read_text()


def test_independent_reference_keeps_the_common_scale_for_the_tyres(tmp_path):
    log = drive(tmp_path, scale={"FL": 0.02, "FR": 0.02, "RL": 0.02, "RR": 0.03})
    res = run(tmp_path, log, write_map(tmp_path))
    rc = res["vehicle"]["wheel_speed_vs_ref"]["reference_check"]
    assert not rc["from_wheels"], rc
    rr = effect(res, "wheel_speed_vs_ref", "rolling_radius")["params"]
    assert abs(rr["scale_FL"] - 0.02) < 0.002 and abs(rr["scale_RR"] - 0.03) < 0.002, rr
    assert "radius_scale" in (tmp_path / "report" / "calibration.toml").read_text()


def test_declared_speedometer(tmp_path):
    log = drive(tmp_path, scale={"FL": 0.02, "FR": 0.02, "RL": 0.02, "RR": 0.02})
    res = run(tmp_path, log, write_map(tmp_path, ref_extra=", from_wheels = true"))
    rc = res["vehicle"]["wheel_speed_vs_ref"]["reference_check"]
    assert rc["from_wheels"] and rc["declared"] is True and not rc["found"]
    assert "rolling_radius" not in names(res, "wheel_speed_vs_ref")
    assert "radius_scale" not in (tmp_path / "report" / "calibration.toml").read_text()


# ---------------------------------------------------------------- 6. joint selection
def test_effects_that_only_pay_together_are_added_together(tmp_path):
    # rear tyres 1.2 % larger and rear drive slip 0.6 % per m/s^2: on training blocks that only accelerate
    # each alone absorbs the other and loses on the braking held-out blocks; together they are exact
    log = drive(tmp_path, kind="triangle", slip=(0.0, 0.006), scale={"RL": 0.012, "RR": 0.012}, yaw_amp=0.0)
    res = run(tmp_path, log, write_map(tmp_path, yaw=False))
    v = res["vehicle"]["wheel_speed_vs_ref"]
    singles = {t["effect"]: t for t in v["trials"] if t["round"] == 1}
    assert singles["rolling_radius"]["heldout_gain"] < 0.5 and singles["longitudinal_slip"]["heldout_gain"] < 0
    assert not singles["rolling_radius"]["eligible"] and not singles["longitudinal_slip"]["eligible"]
    rr = effect(res, "wheel_speed_vs_ref", "rolling_radius")
    slip = effect(res, "wheel_speed_vs_ref", "longitudinal_slip")
    assert rr.get("joint_with") == "longitudinal_slip"
    assert abs(rr["params"]["scale_RL"] - 0.012) < 0.002 and abs(slip["params"]["slip_rear"] - 0.006) < 0.001
    assert "Joint selection" in (tmp_path / "report" / "report.md").read_text()


# ---------------------------------------------------------------- 7. noisy, coarse, high-rate signals
def test_cornering_with_a_coarse_noisy_yaw_rate_at_83_hz(tmp_path):
    log = drive(tmp_path, rate=83.0, yaw_noise=0.03)
    res = run(tmp_path, log, write_map(tmp_path))
    v = res["vehicle"]["wheel_speed"]
    assert v["band"]["applied"] and abs(v["band"]["from_hz"] - 83) < 1
    corner = effect(res, "wheel_speed", "cornering")
    assert abs(corner["params"]["track_front"] - 1.6) < 0.08, corner["params"]
    assert "decimated 83 -> 10 Hz" in (tmp_path / "report" / "report.md").read_text()
    json.dumps(res, default=str)
