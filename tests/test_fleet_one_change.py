"""Issue 19 point 3: one change of a tone wheel is one finding, and every flag says how significant it is.

The fleet (gateway.fleet.simfleet): one vehicle x 4 days of one 3 s log; from day 3 on its front-right wheel is a
new tone wheel (new random tooth errors, same 48 teeth), and its rear-left wheel (its own tooth errors, table
unchanged) is re-mounted off-centre. ``fleet analyze`` on the embedded local cluster (2 workers).
"""
from __future__ import annotations

import json
import math

import pytest

from gateway.fleet.trends import DELTA_CHI2, detect
from gateway.sim.sensors import ToneWheel

from .test_fleet import _run, _warm_numba_cache

PITCH_ERROR = 0.03          # tooth pitches: 3.9 mrad rms per edge, what a worn production wheel shows
CHANGE_DAY = 2              # index of the first day with the new wheel / the re-mount
REMOUNT_ECCENTRICITY = 0.003  # rad: a wheel mounted ~0.5 mm off-centre on a 0.15 m code track
TABLE = ("tonewheel_tooth_pitch", "amplitude")
ECC = ("tonewheel_eccentricity", "amplitude")


def _new_wheel(day: int) -> ToneWheel:
    """FR: the old wheel, then from CHANGE_DAY a new one with its own random pitch errors (another seed)."""
    return ToneWheel(ppr=48, pitch_error=PITCH_ERROR, seed=11 if day < CHANGE_DAY else 12)


def _remounted_wheel(day: int) -> ToneWheel:
    """RL: the same tooth table every day; from CHANGE_DAY a once-per-revolution error of its mounting."""
    return ToneWheel(ppr=48, pitch_error=PITCH_ERROR, seed=21, eccentricity_phase=1.0,
                     eccentricity=0.0 if day < CHANGE_DAY else REMOUNT_ECCENTRICITY)


@pytest.fixture(scope="module")
def analyzed(tmp_path_factory):
    from gateway.fleet.simfleet import make_fleet
    root = tmp_path_factory.mktemp("onechange")
    _warm_numba_cache(root)
    # 3 s logs and seed 2: in about 1 log in 4 (1.5 s: more) the held-out z of the tooth table stays below
    # MIN_Z, and a log without it counts as 0 in the trends; these four select both effects on both wheels
    truth = make_fleet(root / "fleet", vehicles=("W1",), days=4, logs_per_day=1, duration=3.0, drift=None,
                       tooth=None, corrupt=None, seed=2,
                       tonewheels={("W1", "FR"): _new_wheel, ("W1", "RL"): _remounted_wheel})
    out = root / "out"
    res = _run(["fleet", "analyze", str(root / "fleet" / "*" / "*" / "*.log"), "--out", str(out), "--workers", "2",
                "--no-plots"])
    assert res.returncode == 0, res.stderr[-3000:]
    return truth, out, json.loads((out / "flags.json").read_text())


def _on(flags, wheel):
    return [f for f in flags if (f["wheel"], f["sensor"]) == (wheel, "encoder")]


def test_a_new_tone_wheel_is_one_finding_on_its_tooth_table(analyzed):
    truth, out, flags = analyzed
    fr = _on(flags, "FR")
    assert [((f["effect"], f["param"]), f["kind"], f["day"]) for f in fr] == [(TABLE, "step", truth.days[CHANGE_DAY])]
    assert {(f["wheel"], f["effect"]) for f in flags} == {("FR", TABLE[0]), ("RL", ECC[0])}      # nothing else
    # the eccentricity did move, beyond its own sigma (the old rule flagged it), and the new table explains it
    (ecc,) = fr[0]["absorbed"]
    assert (ecc["effect"], ecc["param"], ecc["day"]) == (*ECC, truth.days[CHANGE_DAY])
    assert ecc["delta_chi2"] > DELTA_CHI2 >= ecc["delta_chi2_beyond_table"]
    assert ecc["table_order1_sigma"] > abs(ecc["change"])
    md = (out / "fleet.md").read_text()
    assert sum(" | FR | encoder | " in line for line in md.splitlines()) == 1
    assert "also tonewheel_eccentricity.amplitude" in md


def test_a_remounted_wheel_is_still_an_eccentricity_change(analyzed):
    truth, out, flags = analyzed
    rl = _on(flags, "RL")
    assert [((f["effect"], f["param"]), f["kind"], f["day"]) for f in rl] == [(ECC, "step", truth.days[CHANGE_DAY])]
    # before: the table's own order 1 alone; after: it plus the mounting's, at an unknown angle (triangle)
    before, after = rl[0]["before"], rl[0]["after"]
    assert REMOUNT_ECCENTRICITY - before - 1e-4 < after < REMOUNT_ECCENTRICITY + before + 1e-4
    assert "absorbed" not in rl[0] and "delta_chi2_beyond_table" not in rl[0]


def test_every_flag_has_its_delta_chi_square_and_unit(analyzed):
    truth, out, flags = analyzed
    assert flags
    for f in flags:
        assert f["delta_chi2"] > DELTA_CHI2 - 9 and f["significance"] == pytest.approx(math.sqrt(f["delta_chi2"]))
        assert isinstance(f["unit"], str) and f["unit"], f
    assert {f["unit"] for f in flags if f["effect"].startswith("tonewheel_")} == {"rad"}
    md = (out / "fleet.md").read_text()
    assert "delta chi-square vs constant" in md
    for f in flags:
        assert f"| {f['effect']}.{f['param']} | {f['unit']} | " in md and f"| {f['delta_chi2']:.1f} |" in md


# ---- the rule on day means, without a cluster ------------------------------------------------------------

DAYS = [f"2026-11-{d:02d}" for d in range(2, 7)]


def _sensor(table, ecc, order1, sigma=1e-6):
    """One tone wheel's series as ``trends.series`` builds them: tooth-table and eccentricity magnitudes per
    day, and per day the order-1 sigma of that day's table."""
    pts = lambda values: [(d, v, sigma) for d, v in zip(DAYS, values)]
    return {("V", "FR", "encoder", *TABLE): {"points": pts(table), "order1_sigma": order1},
            ("V", "FR", "encoder", *ECC): {"points": pts(ecc)}}


def test_the_eccentricity_step_a_new_table_explains_is_absorbed_and_one_beyond_it_is_not():
    old, new = [0.0033] * 2, [0.0034] * 3
    order1 = [0.00048] * 5                          # rad per component: a 48-tooth table of 3.3 mrad rms
    within = detect(_sensor(old + new, [0.00096] * 2 + [0.00071] * 3, order1))
    assert [(f["effect"], f["day"]) for f in within] == [(TABLE[0], DAYS[2])]
    assert within[0]["absorbed"][0]["table_order1_sigma"] == pytest.approx(0.00048 * math.sqrt(2))
    # a new wheel mounted 8 mrad off-centre: far beyond what any table's order 1 moves, a second finding
    beyond = detect(_sensor(old + new, [0.00096] * 2 + [0.009] * 3, order1))
    by_effect = {f["effect"]: f for f in beyond}
    assert sorted(by_effect) == [ECC[0], TABLE[0]] and {f["day"] for f in beyond} == {DAYS[2]}
    assert by_effect[ECC[0]]["delta_chi2_beyond_table"] > DELTA_CHI2 and "absorbed" not in by_effect[TABLE[0]]
    # a table that did not change explains nothing: the same eccentricity step alone is flagged
    alone = detect(_sensor([0.0033] * 5, [0.00096] * 2 + [0.00071] * 3, order1))
    assert [(f["effect"], f["unit"]) for f in alone] == [(ECC[0], "rad")]
