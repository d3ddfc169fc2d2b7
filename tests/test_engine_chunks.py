"""Chunk invariance of the one engine: any cutting of a log into batches gives byte-identical outputs and
equal counters - the property that lets the daemon drain its socket in batches, ``replay`` feed a whole log
and a test feed one frame at a time, all through the same compiled code (issue 10)."""
from __future__ import annotations

import functools

import can
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.config import build_config
from gateway.core import GatewayCore
from gateway.offline.frames import FrameTable
from gateway.sim import faults as F
from gateway.sim.ecu import generate_frames, sensors_for
from gateway.sim.scenarios import make_scenario


def _hostile(frames):
    """Everything a broken bus puts in: faults of every kind, foreign and malformed frames, a quiet gap."""
    frames = F.scale_sincos(frames, "FL", 0.30, 0.45, 0.1)            # loss of signal
    frames = F.set_status(frames, "FR", 0.50, 0.60, 0x03)             # clipping + supply
    frames = F.drop(frames, "SINCOS_RL", 0.40, 0.55, every=3)          # counter gaps
    frames = F.encoder_jump(frames, "RR", 0.70, 0.72, 5000)           # implausible encoder
    frames = F.duplicate(frames, "ENC_FL", 0.80, 0.90)
    frames = F.babble(frames, 0.20, 0.30, 2000.0)
    std = dict(is_extended_id=False)   # python-can's default is an extended id
    extra = [can.Message(timestamp=0.33, arbitration_id=0x081, is_error_frame=True, **std),
             can.Message(timestamp=0.34, arbitration_id=0x082, is_remote_frame=True, dlc=8, **std),
             can.Message(timestamp=0.35, arbitration_id=0x083, data=b"\x01\x02", **std),
             can.Message(timestamp=0.36, arbitration_id=0x084, is_extended_id=True, data=bytes(8)),
             can.Message(timestamp=0.37, arbitration_id=0x08E, data=bytes(8), **std),
             can.Message(timestamp=float("nan"), arbitration_id=0x080, data=bytes(8), **std)]
    frames = sorted(frames + extra, key=lambda m: m.timestamp if m.timestamp == m.timestamp else 0.335)
    # a quiet bus for 0.2 s: the timer rule speaks inside a chunk as it would between two
    return [m for m in frames if not 1.10 <= m.timestamp < 1.30]


CASES = {
    "constant": ("constant", (), False),
    "lock": ("lock", (), False),
    "abs": ("abs", (), False),
    "abs-all-estimators": ("abs", ("FL:estimator=sg", "FR:estimator=pll", "RL:estimator=fused",
                                   "RR:estimator=tsa-nrls"), False),
    "lock-encoders": ("lock", ("FL:estimator=mt", "FR:sensors=encoder", "RL:estimator=notch", "RR:estimator=t"), False),
    "hostile": ("abs", (), True),
}


@functools.lru_cache(maxsize=None)
def _case(name):
    scenario, specs, hostile = CASES[name]
    cfg = build_config(None, specs)
    frames = generate_frames(make_scenario(scenario, duration=1.6), sensors_for(cfg), seed=3)
    if hostile:
        frames = _hostile(frames)
    tab = FrameTable.from_messages(frames)
    whole = GatewayCore(cfg).process_table(tab)
    return cfg, tab, whole, GatewayCore(cfg)


def _run_chunked(cfg, tab, cuts):
    core = GatewayCore(cfg)
    parts = []
    bounds = [0, *sorted(set(cuts)), len(tab)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            parts.append(core.process_table(tab.take(slice(a, b))))
    ts = np.concatenate([p[0] for p in parts])
    ids = np.concatenate([p[1] for p in parts])
    data = np.concatenate([p[2] for p in parts])
    return (ts, ids, data), core.counters()


def _same(a, b):
    assert len(a[0]) == len(b[0])
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(name=st.sampled_from(sorted(CASES)), data=st.data())
def test_any_chunking_gives_the_same_outputs_and_counters(name, data):
    cfg, tab, whole, _ = _case(name)
    reference = GatewayCore(cfg)
    ref_out = reference.process_table(tab)
    _same(ref_out, whole)
    cuts = data.draw(st.lists(st.integers(0, len(tab)), min_size=1, max_size=40))
    out, counters = _run_chunked(cfg, tab, cuts)
    _same(out, whole)
    assert counters == reference.counters()


def test_frame_by_frame_messages_equal_one_table():
    """The python-can message path (one frame per call, as a daemon woken per frame) is the same engine."""
    cfg, tab, whole, _ = _case("hostile")
    core = GatewayCore(cfg)
    out = []
    for m in tab.to_messages():
        out += core.on_frames([m])
    assert [(m.timestamp, m.arbitration_id) for m in out] == list(zip(whole[0].tolist(), whole[1].tolist()))
    lengths = core.output_lengths(whole[1])
    assert all(bytes(m.data) == bytes(whole[2][k, :lengths[k]]) for k, m in enumerate(out))


def test_hostile_input_is_counted_and_never_crashes():
    cfg, tab, whole, _ = _case("hostile")
    core = GatewayCore(cfg)
    core.process_table(tab)
    c = core.counters()
    for reason in ("error_frame", "remote_frame", "wrong_dlc", "extended_id", "unknown_input_id", "bad_timestamp",
                   "duplicate"):
        assert c["rejected"].get(reason, 0) >= 1, reason
    assert c["wheels"]["RR"]["implausible_encoder_frames"] >= 1
    assert c["wheels"]["FL"]["faults_raised"].get("LOSS_OF_SIGNAL", 0) >= 1
    assert core.stats.timer_outputs > 0   # the quiet gap was spoken for by the timer rule
