"""Fault injection through the simulated ECUs: one test per fault code, asserting the code in WHEEL_DIAG,
the Quality, the recovery, and that the healthy wheels are unaffected."""
import numpy as np
import pytest

from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GatewayCore
from gateway.faults import Fault
from gateway.outputs import decode_outputs
from gateway.replay import replay_frames
from gateway.sim import faults as inject
from gateway.sim import generate_frames, make_scenario
from gateway.sim.ecu import sensors_for

T0, T1 = 0.5, 0.8   # fault interval


def clean(duration=1.6, config=None, speed=60.0, seed=5):
    cfg = config or GatewayConfig()
    sc = make_scenario("constant", duration, speed=speed)
    return cfg, generate_frames(sc, sensors_for(cfg), seed=seed)


def run(cfg, frames):
    core = GatewayCore(cfg)
    out = []
    replay_frames(core, frames, out.append)
    return core, decode_outputs(out, core.db)


def window(c, key_t, t0, t1):
    return (c[key_t] >= t0) & (c[key_t] < t1)


def check(cfg, frames, code, quality, wheel="FL", recover=True, during=(T0 + 0.05, T1)):
    core, dec = run(cfg, frames)
    c = dec[wheel]
    codes = set(c["fault"][window(c, "diag_t", *during)].astype(int))
    assert int(code) in codes, f"expected {code!r}, saw {codes}"
    q = c["quality"][window(c, "t", *during)]
    assert quality in set(q.astype(int)), f"quality {set(q.astype(int))}"
    if recover:
        late = window(c, "t", T1 + 0.25, 9.0)
        assert np.all(c["quality"][late] == 0), "did not recover"
        assert np.all(c["fault"][window(c, "diag_t", T1 + 0.25, 9.0)] == 0)
    for w, other in dec.items():   # the healthy wheels do not notice
        if w == wheel:
            continue
        assert np.all(other["quality"][other["t"] > 0.05] == 0), w
        assert np.all(other["fault"] == 0), w
    for w, o in dec.items():       # and nothing on the bus is ever NaN or out of range
        assert np.all(np.isnan(o["speed"]) == (o["quality"] >= 2) | np.isnan(o["speed"]))
        assert np.all(np.abs(o["speed"][np.isfinite(o["speed"])]) <= 327.67)
    return core, dec


def test_loss_of_signal_falls_back_to_the_encoder():
    cfg, f = clean()
    core, dec = check(cfg, inject.scale_sincos(f, "FL", T0, T1, 0.05), Fault.LOSS_OF_SIGNAL, 1)
    c = dec["FL"]
    inside = window(c, "t", T0 + 0.05, T1)
    assert np.all(np.abs(c["speed"][inside] - 60) < 3)       # the encoder carries the wheel


def test_loss_of_signal_without_fallback_is_invalid_and_not_available():
    cfg = GatewayConfig(wheels={w: WheelSpec(w, sensors="sincos") for w in ("FL", "FR", "RL", "RR")})
    cfg, f = clean(config=cfg)
    core, dec = check(cfg, inject.scale_sincos(f, "FL", T0, T1, 0.05), Fault.LOSS_OF_SIGNAL, 2)
    c = dec["FL"]
    inside = window(c, "t", T0 + 0.05, T1)
    assert np.all(np.isnan(c["speed"][inside]) | (c["quality"][inside] > 0))


def test_degraded_signal():
    cfg, f = clean()
    check(cfg, inject.scale_sincos(f, "FL", T0, T1, 0.55), Fault.DEGRADED_SIGNAL, 1)


def test_clipping():
    cfg, f = clean()
    check(cfg, inject.scale_sincos(f, "FL", T0, T1, 1.2), Fault.CLIPPING, 1)


def test_stale_input_goes_invalid_and_recovers():
    cfg, f = clean()
    f = inject.drop(inject.drop(f, "SINCOS_FL", T0, T1), "ENC_FL", T0, T1)
    core, dec = check(cfg, f, Fault.STALE_INPUT, 2)
    c = dec["FL"]
    inside = window(c, "t", T0 + 0.05, T1)
    assert np.all(np.isnan(c["speed"][inside]))                # sent as NotAvailable, never omitted
    assert np.all(np.diff(c["t"]) < 0.0105)                    # no output missing


def test_counter_gap_restarts_the_estimator_and_says_so():
    cfg, f = clean()
    core, dec = check(cfg, inject.drop(f, "SINCOS_FL", T0, T1, every=10), Fault.COUNTER_GAP, 1)
    w = core.counters()["wheels"]["FL"]
    assert w["restarts"] >= 10 and core.counters()["lost_input_frames"] >= 10


def test_lost_encoder_frames_are_bridged():
    cfg = GatewayConfig(wheels={w: WheelSpec(w, sensors="encoder") for w in ("FL", "FR", "RL", "RR")})
    cfg, f = clean(config=cfg)
    core, dec = check(cfg, inject.drop(f, "ENC_FL", T0, T1, every=3), Fault.COUNTER_GAP, 1)
    assert core.counters()["wheels"]["FL"]["bridged_gaps"] >= 10
    c = dec["FL"]
    inside = window(c, "t", T0 + 0.05, T1)
    assert np.all(np.abs(c["speed"][inside] - 60) < 2)


def test_supply_fault():
    cfg, f = clean()
    check(cfg, inject.set_status(f, "FL", T0, T1, 0x02), Fault.SUPPLY_FAULT, 1)


def test_implausible_encoder_edges():
    cfg, f = clean()
    check(cfg, inject.encoder_jump(f, "FL", T0, T0 + 0.006, 3000), Fault.IMPLAUSIBLE_ENCODER, 1,
          during=(T0, T0 + 0.15))


def test_encoder_time_going_backwards():
    cfg, f = clean()
    check(cfg, inject.encoder_time_backwards(f, "FL", T0, T0 + 0.004, 20000), Fault.IMPLAUSIBLE_ENCODER, 1,
          during=(T0, T0 + 0.15))


def test_estimator_divergence_is_caught():
    cfg, f = clean()
    core, dec = run(cfg, inject.garbage_sincos(f, "FL", T0, T1))
    raised = core.counters()["wheels"]["FL"]["faults_raised"]
    assert "ESTIMATOR_DIVERGENCE" in raised
    c = dec["FL"]
    inside = window(c, "t", T0 + 0.05, T1)
    assert np.all(c["quality"][inside] >= 1)
    assert np.all(np.abs(c["speed"][inside][c["quality"][inside] < 2] - 60) < 5)  # believed value is the encoder's
    assert np.all(c["quality"][window(c, "t", T1 + 0.25, 9)] == 0)


def test_sensor_disagreement():
    cfg, f = clean()
    check(cfg, inject.encoder_scale(f, "FL", T0, T1, 1.3), Fault.SENSOR_DISAGREEMENT, 1)


@pytest.mark.parametrize("scenario", ["abs", "lock", "reverse", "crawl", "highspeed", "parabolic"])
def test_no_false_faults_on_clean_data(scenario):
    cfg = GatewayConfig()
    core = GatewayCore(cfg)
    replay_frames(core, generate_frames(make_scenario(scenario), sensors_for(cfg), seed=2), lambda m: None)
    c = core.counters()
    assert all(not w["faults_raised"] for w in c["wheels"].values()), c["wheels"]
    assert not c["rejected"] and c["lost_input_frames"] == 0
