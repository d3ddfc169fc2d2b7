"""The fast offline path gives the streaming path's outputs (``replay_frames`` through ``GatewayCore``, the
reference): the same frames in the same order with the same time stamps and payloads - where a payload is not
bit-identical (a floating-point tie at a quantisation boundary), every decoded value within one LSB and
Quality, Locked, counters and fault codes identical - and the same counters. Where it cannot guarantee that
(faults, rejected frames, unsupported options) it must say so and the streaming path runs instead."""
import json
import zlib

import can
import numpy as np
import pytest

from gateway.codec import load_dbc
from gateway.config import GatewayConfig, build_config
from gateway.core import GatewayCore
from gateway.offline.engine import NotEligible, run_fast
from gateway.offline.frames import FrameTable
from gateway.replay import replay_frames, replay_log
from gateway.sim import faults as inject
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for

DB = load_dbc()
BY_ID = {m.frame_id: m for m in DB.messages}
EXACT_FIELDS = {"Quality", "Counter", "Locked", "FaultCode", "FaultFL", "FaultFR", "FaultRL", "FaultRR", "Uptime",
                "FramesReceived", "FramesRejected", "FramesLost", "LockedTime"}

CONFIGS = {
    "default": (),
    "variations": ("FL:sensors=sincos,periods=2,radius=0.31", "FR", "RL:sensors=encoder,ppr=60",
                   "RR:estimator=sg,output-rate=200"),
    "estimators": ("FL:estimator=mt", "FR:estimator=sg", "RL:sensors=encoder,estimator=dlmt",
                   "RR:sensors=encoder,estimator=t,output-rate=50"),
    "thresholds": ("FL:lock-speed=0.5,release-speed=0.9,moving-speed=3", "FR:output-rate=333,stale-timeout=0.05",
                   "RL:periods=4", "RR:radius=0.35,estimator=mt"),
}
SCENARIOS = {"abs": 4.5, "lock": 2.5, "crawl": 3.0, "reverse": 4.5, "highspeed": 2.0}
CASES = [(s, "default") for s in SCENARIOS] + \
    [(s, c) for c in ("variations", "estimators", "thresholds") for s in ("abs", "lock", "reverse", "crawl")]


def streaming(cfg, frames):
    core = GatewayCore(cfg)
    out = []
    replay_frames(core, frames, out.append)
    return out, core.counters()


def assert_same_outputs(ref: list, res) -> int:
    """Frame-by-frame comparison; returns how many payloads were not bit-identical (all within one LSB)."""
    assert len(res.ts) == len(ref)
    assert [m.arbitration_id for m in ref] == res.arb_id.tolist()
    assert [m.timestamp for m in ref] == res.ts.tolist()
    inexact = 0
    for i, m in enumerate(ref):
        got = bytes(res.data[i, :res.dlen[i]])
        if got == bytes(m.data):
            continue
        inexact += 1
        spec = BY_ID[m.arbitration_id]
        a = spec.decode(bytes(m.data), decode_choices=False, scaling=False)
        b = spec.decode(got, decode_choices=False, scaling=False)
        for name in a:
            if name in EXACT_FIELDS:
                assert a[name] == b[name], (i, spec.name, name)
            else:
                assert abs(a[name] - b[name]) <= 1, (i, spec.name, name, a[name], b[name])
    return inexact


@pytest.mark.parametrize("scenario,config", CASES, ids=[f"{s}-{c}" for s, c in CASES])
def test_fast_path_gives_the_streaming_outputs(scenario, config):
    cfg = build_config(None, CONFIGS[config]) if CONFIGS[config] else GatewayConfig()
    frames = generate_frames(make_scenario(scenario, SCENARIOS[scenario]), sensors_for(cfg),
                             seed=zlib.crc32(f"{scenario}/{config}".encode()) % 1000)
    ref, counters = streaming(cfg, frames)
    faulted = any(w["faults_raised"] for w in counters["wheels"].values()) or counters["rejected"]
    try:
        res = run_fast(FrameTable.from_messages(frames), cfg)
    except NotEligible as exc:
        assert faulted, f"fast path refused a clean log: {exc}"
        return
    assert not faulted, "fast path ran on a log in which the streaming path raised a fault"
    inexact = assert_same_outputs(ref, res)
    assert inexact <= max(2, len(ref) // 10000)
    assert res.counters == counters


def frames_with(fault, seconds=3.0):
    cfg = GatewayConfig()
    base = generate_frames(make_scenario("constant", seconds, speed=80.0), sensors_for(cfg), seed=2)
    extra = lambda m: sorted(base + [m], key=lambda f: f.timestamp)
    return cfg, {
        "loss_of_signal": lambda: inject.scale_sincos(base, "FL", 1.0, 1.3, 0.05),
        "clipping": lambda: inject.scale_sincos(base, "RL", 1.0, 1.3, 1.25),
        "supply_fault": lambda: inject.set_status(base, "RR", 1.0, 1.2, 0x02),
        "sincos_gap": lambda: inject.drop(base, "SINCOS_FL", 1.0, 1.1, every=7),
        "enc_gap": lambda: inject.drop(base, "ENC_FL", 1.0, 1.1, every=3),
        "stale": lambda: inject.drop(base, "SINCOS_FR", 1.0, 1.05),
        "implausible_encoder": lambda: inject.encoder_jump(base, "FL", 1.0, 1.005, 500),
        "duplicate_enc": lambda: inject.duplicate(base, "ENC_RL", 1.0, 1.02),
        "duplicate_sincos": lambda: inject.duplicate(base, "SINCOS_RL", 1.0, 1.02),
        "babble_in_range": lambda: inject.babble(base, 1.0, 1.1, 2000),
        "disagreement": lambda: inject.encoder_scale(base, "FR", 1.0, 1.5, 1.5),
        "divergence": lambda: inject.garbage_sincos(base, "FL", 1.0, 1.1),
        "error_frame": lambda: extra(can.Message(timestamp=1.5, is_error_frame=True)),
        "remote_frame": lambda: extra(can.Message(timestamp=1.5, arbitration_id=0x081, is_remote_frame=True,
                                                  is_extended_id=False)),
        "extended_alias": lambda: extra(can.Message(timestamp=1.5, arbitration_id=0x081, is_extended_id=True,
                                                    data=bytes(8))),
        "wrong_dlc": lambda: extra(can.Message(timestamp=1.5, arbitration_id=0x081, is_extended_id=False,
                                               data=bytes(4))),
        "quiet_bus": lambda: [m for m in base if not 1.0 <= m.timestamp < 1.03],
        # benign: the fast path must run and agree
        "reserved_status_bits": lambda: inject.set_status(base, "RR", 1.0, 1.2, 0x10),
        "ref_frames_lost": lambda: inject.drop(base, "VEHICLE_REF", 1.0, 1.1, every=3),
        "no_vehicle_ref": lambda: inject.drop(base, "VEHICLE_REF", 0.0, seconds + 1),
        "foreign_traffic": lambda: inject.babble(base, 1.0, 1.1, 2000, arbitration_id=0x300),
        "foreign_extended": lambda: extra(can.Message(timestamp=1.5, arbitration_id=0x1234567, is_extended_id=True,
                                                      data=bytes(8))),
    }


BENIGN = {"reserved_status_bits", "ref_frames_lost", "no_vehicle_ref", "foreign_traffic", "foreign_extended"}


@pytest.mark.parametrize("name", sorted(frames_with(None)[1]))
def test_faults_fall_back_and_benign_oddities_do_not(name):
    cfg, cases = frames_with(name)
    frames = cases[name]()
    ref, counters = streaming(cfg, frames)
    if name in BENIGN:
        res = run_fast(FrameTable.from_messages(frames), cfg)
        assert assert_same_outputs(ref, res) == 0
        assert res.counters == counters
    else:
        with pytest.raises(NotEligible):
            run_fast(FrameTable.from_messages(frames), cfg)


def test_unsupported_options_fall_back():
    frames = generate_frames(make_scenario("constant", 1.0), sensors_for(GatewayConfig()), seed=1)
    tab = FrameTable.from_messages(frames)
    with pytest.raises(NotEligible, match="fused"):
        run_fast(tab, build_config(None, ("FL:estimator=fused", "FR", "RL", "RR")))
    with pytest.raises(NotEligible, match="adapter"):
        run_fast(tab, build_config(None, ("FL:estimator=pll", "FR", "RL", "RR")))
    with pytest.raises(NotEligible, match="rejected"):
        run_fast(tab, build_config(None, ("FL", "FR", "RL")))          # RR frames: unconfigured wheel


@pytest.mark.parametrize("suffix_in,suffix_out", [(".log", ".log"), (".blf", ".log"), (".log", ".csv")])
def test_replay_log_files(tmp_path, suffix_in, suffix_out):
    cfg = GatewayConfig()
    frames = generate_frames(make_scenario("lock", 2.5), sensors_for(cfg), seed=8)
    src = tmp_path / f"in{suffix_in}"
    write_log(src, frames, channel="vcan0")
    info_f, info_s = {}, {}
    cf = replay_log(src, tmp_path / f"fast{suffix_out}", cfg, info=info_f)
    cs = replay_log(src, tmp_path / f"stream{suffix_out}", cfg, streaming=True, info=info_s)
    assert info_f["path"] == "fast" and info_s["path"] == "streaming"
    assert set(info_f["stages"]) >= {"reading", "decoding", "estimating", "writing"}
    assert cf == cs
    if suffix_out == ".log":
        assert (tmp_path / "fast.log").read_bytes() == (tmp_path / "stream.log").read_bytes()
    else:
        key = lambda m: (m.timestamp, m.arbitration_id, bytes(m.data))
        assert [key(m) for m in can.LogReader(str(tmp_path / f"fast{suffix_out}"))] == \
            [key(m) for m in can.LogReader(str(tmp_path / f"stream{suffix_out}"))]


def test_replay_log_falls_back_for_the_whole_log(tmp_path):
    cfg = GatewayConfig()
    base = generate_frames(make_scenario("constant", 2.0), sensors_for(cfg), seed=3)
    src = tmp_path / "in.log"
    write_log(src, inject.drop(base, "SINCOS_FL", 1.0, 1.1, every=5))
    info = {}
    c = replay_log(src, tmp_path / "a.log", cfg, info=info)
    assert info["path"] == "streaming" and "gap" in info["fallback_reason"]
    assert c["wheels"]["FL"]["faults_raised"]
    replay_log(src, tmp_path / "b.log", cfg, streaming=True)
    assert (tmp_path / "a.log").read_bytes() == (tmp_path / "b.log").read_bytes()


def test_cli_streaming_option_and_stats(tmp_path):
    import subprocess
    import sys
    from pathlib import Path
    cli = str(Path(sys.executable).parent / "can-gateway")
    frames = generate_frames(make_scenario("constant", 1.0), sensors_for(GatewayConfig()), seed=1)
    src = tmp_path / "in.log"
    write_log(src, frames)
    out = {}
    for mode in ("fast", "streaming"):
        args = [cli, "replay", str(src), "--out", str(tmp_path / f"{mode}.log"), "--stats", str(tmp_path / f"{mode}.json")]
        p = subprocess.run(args + (["--streaming"] if mode == "streaming" else []), capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 0, p.stderr
        assert ("fast path" in p.stdout) == (mode == "fast")
        out[mode] = json.loads((tmp_path / f"{mode}.json").read_text())
        assert out[mode]["replay"]["path"] == mode
    assert {k: v for k, v in out["fast"].items() if k != "replay"} == \
        {k: v for k, v in out["streaming"].items() if k != "replay"}
    assert (tmp_path / "fast.log").read_bytes() == (tmp_path / "streaming.log").read_bytes()


def test_diag_batch_fit_matches_the_model():
    """The batched ellipse fit (normal equations) against sincos_model.fit_sincos_ellipse, well inside TIE_EPS."""
    from gateway.offline import diag
    from gateway.sincos_model import fit_sincos_ellipse
    rng = np.random.default_rng(7)
    m, n = 400, 100
    th0 = rng.uniform(0, 2 * np.pi, m)[:, None]
    span = rng.uniform(0.5, 8.0, m)[:, None]
    th = th0 + span * np.linspace(0, 1, n)[None, :]
    amp = rng.uniform(3.5, 5.0, (m, 1))
    S = np.rint((amp * (1 + rng.uniform(-0.05, 0.05, (m, 1))) * np.sin(th) + rng.uniform(-0.1, 0.1, (m, 1)) +
                 rng.normal(0, 0.006, (m, n))) / 0.0025) * 0.0025
    C = np.rint((amp * np.cos(th + rng.uniform(-0.1, 0.1, (m, 1))) + rng.normal(0, 0.006, (m, n))) / 0.0025) * 0.0025
    from gateway.offline.bitcodec import MessageCodec
    codecs = MessageCodec(DB.get_message_by_name("WHEEL_DIAG_FL")).signals
    res, _ = diag.fit_windows(S, C, None)
    for i in range(m):
        ref = fit_sincos_ellipse(S[i], C[i])
        for k in diag.KEYS:
            a, b = res[k][i], ref[k]
            assert np.isnan(a) == np.isnan(b), (i, k)
            if not np.isnan(b):
                lsb = abs(codecs[k].scale)
                assert abs(a - b) < 1e-3 * diag.TIE_EPS * lsb, (i, k, a, b)


def test_self_check_catches_a_streaming_path_the_fast_path_does_not_mirror(monkeypatch):
    """A change in the streaming path that the fast path does not know of must not go unnoticed: the first
    0.5 s of every log also run through GatewayCore and must agree."""
    from gateway.codec import OutputEncoder
    frames = generate_frames(make_scenario("constant", 1.5), sensors_for(GatewayConfig()), seed=1)
    tab = FrameTable.from_messages(frames)
    assert run_fast(tab, GatewayConfig()).info["self_check"]["outputs_compared"] > 100
    orig = OutputEncoder.speed

    def drifted(self, wheel, t, speed, radius, quality):        # e.g. a new rounding rule for Speed
        return orig(self, wheel, t, None if speed != speed else speed + 0.02, radius, quality)
    monkeypatch.setattr(OutputEncoder, "speed", drifted)
    with pytest.raises(NotEligible, match="self-check"):
        run_fast(tab, GatewayConfig())
