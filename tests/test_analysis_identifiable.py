"""An input is blamed only from a fit that can tell (issue 19, point 2).

A production vehicle's yaw rate comes in 0.244 deg/s steps. On a straight highway the car yaws less than one
step: least squares of the wheels' left/right difference on that signal shrinks the track toward zero (errors
in variables), which is no scale error of the yaw rate. The same log with real turns and a yaw rate reading
half the truth: then the scale is blamed, with the factor the yaw signal is off by.
"""
from __future__ import annotations

import json
import re
from types import SimpleNamespace

import can
import cantools
import numpy as np

from gateway.analysis.effects import REGISTRY
from gateway.analysis.vehicle import Excitation, quantisation_step

from .test_analysis_foreign import DBC_TEXT as FOREIGN_DBC
from .test_analysis_foreign import Y, run, write_map

YAW_LSB = 0.244          # deg/s, the production vehicle's yaw-rate resolution
WHEEL_LSB = 0.0155168902  # m/s, as in the foreign DBC
# the yaw rate in deg/s steps of 0.244 (12 bits, in the bits the foreign DBC leaves free)
DBC_TEXT = FOREIGN_DBC.replace('SG_ GYRO_YAW: 16|9@1- (0.005, 0) [-1.2775|1.2775] "rad/s"',
                               f'SG_ GYRO_YAW: 16|12@1- ({YAW_LSB}, 0) [-499.5|499.5] "deg/s"')
TRACK = 1.6


def highway(tmp_path, *, yaw_rms_deg, yaw_scale=1.0, duration=60.0, rate=50.0, seed=3):
    """A highway stretch at about 30 m/s, the body yawing with ``yaw_rms_deg`` RMS; wheel speeds follow that yaw
    with a 1.6 m track (noise 0.01 m/s, 0.0155 m/s steps); the recorded yaw rate is ``yaw_scale`` x the truth
    plus gyro noise, in 0.244 deg/s steps. Returns the log."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration, 1.0 / rate)
    V = 30.0 + 1.0 * np.sin(2 * np.pi * t / 23.0) + 0.4 * np.sin(2 * np.pi * t / 7.1)
    a = np.gradient(V, t)
    shape = (np.sin(2 * np.pi * t / 9.0) + 0.7 * np.sin(2 * np.pi * t / 3.7 + 1.0)
             + 0.5 * np.sin(2 * np.pi * t / 17.0 + 2.0))
    yaw = np.radians(yaw_rms_deg) * shape / np.sqrt(np.mean(shape ** 2))        # rad/s, left positive
    wsq = {}
    for w in ("FL", "FR", "RL", "RR"):
        v = V - yaw * np.sign(Y[w]) * TRACK / 2 + rng.normal(0, 0.01, len(t))
        wsq[w] = np.round(v / WHEEL_LSB) * WHEEL_LSB
    yaw_deg = np.round((yaw_scale * np.degrees(yaw) + rng.normal(0, 0.05, len(t))) / YAW_LSB) * YAW_LSB
    a_lat = yaw * V
    db = cantools.database.load_string(DBC_TEXT, "dbc", strict=False)
    m0, m1, m4 = (db.get_message_by_name(n) for n in ("ID_D0", "ID_D1", "ID_D4"))
    t0 = 1_650_000_000.0
    log = tmp_path / "drive.log"
    with can.Logger(str(log)) as wr:
        for i, ti in enumerate(t):
            for dt, arb, msg, values in (
                    (0.0, 0xD4, m4, {f"WS_{w}": float(wsq[w][i]) for w in wsq}),
                    (0.001, 0xD0, m0, {"STEER_ANGLE": 0.0, "GYRO_YAW": float(yaw_deg[i]),
                                       "ACCEL_LAT": float(np.clip(a_lat[i], -25, 25)),
                                       "ACCEL_LONG": float(np.clip(a[i], -19, 19))}),
                    (0.002, 0xD1, m1, {"SPEED": float(V[i]), "BRAKE": 0})):
                wr.on_message_received(can.Message(timestamp=t0 + ti + dt, arbitration_id=arb, is_extended_id=False,
                                                   channel="can0", data=msg.encode(values, strict=False)))
    (tmp_path / "vehicle.dbc").write_text(DBC_TEXT)
    return log


def analyse(tmp_path, log):
    mp = write_map(tmp_path, vehicle_extra='accel_lat = { message = "ID_D0", signal = "ACCEL_LAT", unit = "m/s^2" }')
    mp.write_text(mp.read_text().replace('signal = "GYRO_YAW", unit = "rad/s"', 'signal = "GYRO_YAW", unit = "deg/s"'))
    return run(tmp_path, log, mp)


def texts(res):
    """Every problem text of the vehicle analyses: trials, rejected effects, whole-log refits, input checks."""
    out = []
    for v in res["vehicle"].values():
        out += [p for tr in v["trials"] for p in tr.get("implausible") or []]
        out += [p for r in v["implausible"] for p in r["problems"]]
        out += [p for e in v["effects"] for p in e.get("implausible") or []]
        out += [c["verdict"] for c in v["input_checks"]]
    return out


def test_quantisation_step_from_the_held_levels_of_an_interpolated_signal():
    rng = np.random.default_rng(0)
    frames_t = np.arange(0, 30, 0.02) + 0.001
    frames = np.round(0.8 * np.sin(frames_t) + rng.normal(0, 0.2, len(frames_t))) * 0.244
    grid = np.arange(0, 30, 0.02)
    on_grid = np.interp(grid, frames_t, frames)        # between two frames: no level
    assert abs(quantisation_step(on_grid) - 0.244) < 1e-9
    assert quantisation_step(np.sin(grid)) is None      # unquantised
    assert quantisation_step(np.zeros(100)) is None     # one level: no step to tell


def test_scale_blame_undoes_the_shrinkage_of_a_noisy_yaw_rate():
    """Least squares on a yaw rate with in-band noise 0.03 rad/s at 0.1 rad/s RMS shrinks the track by
    (0.1^2 - 0.03^2) / 0.1^2 = 0.91: a yaw rate reading half the truth with a 1.6 m track fits 2.91 m, not 3.2 m."""
    class Ctx:
        data = SimpleNamespace(inputs={"yaw_rate": "ID_D0.GYRO_YAW"})
        noise = 0.03

        def excitation(self, role):
            return Excitation(role, "ID_D0.GYRO_YAW", rms=0.1, lsb=0.001, noise=self.noise)

    passed = {"passed": True, "wald": 900.0, "wald_limit": 18.4, "gain": 0.5, "min_gain": 0.02, "z": 9.0,
              "min_z": 3.0}
    shrink = (0.1 ** 2 - 0.03 ** 2 - 0.001 ** 2 / 12) / 0.1 ** 2
    said = REGISTRY["cornering"].implausible({"track_front": 3.2 * shrink}, Ctx(), passed)
    assert len(said) == 1 and "off in scale: it reads about 0.50 x the yaw rate" in said[0], said
    assert "track 3.200 m corrected for the yaw signal's resolution and noise" in said[0], said
    # the same fit with the noise at half the signal: nothing to judge the scale from
    noisy = Ctx()
    noisy.noise = 0.05
    said = REGISTRY["cornering"].implausible({"track_front": 3.2 * shrink}, noisy, passed)
    assert said == ["cornering: not identifiable in this log: yaw RMS 5.73 deg/s against its noise of 2.86 deg/s "
                    "(a scale needs 3 x) - not added, no input judged from it"], said
    # a plausible track from a fit that fails its own test says nothing; an implausible one blames nothing
    failed = {**passed, "passed": False, "wald": 12.0}
    assert REGISTRY["cornering"].implausible({"track_front": 1.5}, Ctx(), failed) == []
    said = REGISTRY["cornering"].implausible({"track_front": 0.38}, Ctx(), failed)
    assert said == ["cornering: not identifiable in this log: its fit does not pass its own test (Wald 12.0 < 18.4)"
                    " - not added, no input judged from it"], said


def test_sub_lsb_yaw_on_a_straight_highway_is_not_identifiable_and_not_blamed(tmp_path):
    res = analyse(tmp_path, highway(tmp_path, yaw_rms_deg=0.2))
    said = texts(res)
    report = (tmp_path / "report" / "report.md").read_text()
    # nothing blames the yaw rate: no scale, sign or unit from a fit that cannot tell
    for s in said + [report]:
        assert "GYRO_YAW) is" not in s and "GYRO_YAW): its sign" not in s, s
        assert "off in scale" not in s and "a unit looks wrong" not in s, s
    for kind, v in res["vehicle"].items():
        assert "cornering" not in {e["name"] for e in v["effects"]}, kind
        corner = [p for tr in v["trials"] if tr["effect"] == "cornering" for p in tr["implausible"]]
        assert corner, (kind, v["trials"])
        m = re.match(r"cornering: not identifiable in this log: yaw RMS ([0-9.]+) deg/s = ([0-9.]+) LSB", corner[0])
        assert m, corner[0]
        rms, lsb = float(m.group(1)), float(m.group(2))
        assert 0.15 < rms < 0.3 and abs(lsb - rms / YAW_LSB) < 0.06, corner[0]
        # the input check against the lateral acceleration does not judge a signal under one step either
        check = [c for c in v["input_checks"] if c["against"] == "lateral acceleration / speed"][0]
        assert check["ok"] and not check["judged"] and "not identifiable" in check["verdict"], check
    json.dumps(res, default=str)


def test_turning_with_a_yaw_rate_reading_half_is_blamed_with_its_factor(tmp_path):
    res = analyse(tmp_path, highway(tmp_path, yaw_rms_deg=5.0, yaw_scale=0.5))
    for kind, v in res["vehicle"].items():
        assert "cornering" not in {e["name"] for e in v["effects"]}, kind
        rej = [r for r in v["implausible"] if r["name"] == "cornering"]
        assert rej, (kind, v["implausible"], v["trials"])
        blame = " ".join(rej[0]["problems"])
        assert "yaw_rate (ID_D0.GYRO_YAW) is off in scale" in blame, blame
        factor = [float(f) for f in re.findall(r"reads about ([0-9.]+) x the yaw rate", blame)]
        assert factor and all(abs(f - 0.5) < 0.05 for f in factor), blame
    assert "off in scale: it reads about 0.5" in (tmp_path / "report" / "report.md").read_text()
