"""Tone-wheel estimator kernels (docs/engine.md): the njit kernels are the estimators.

The dispatcher (``dispatch_encoder``) against each class, streaming == batch on random edge streams
(stops, gaps, resets), the interpreted source (NUMBA_DISABLE_JIT=1) against the compiled one, and the
issue-14 quality rule: between two calculations there is nothing new, which is not a stale value.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.calibration import EncoderCorrection, build_encoder_correction, correct_encoder
from gateway.config import build_config
from gateway.core import GatewayCore
from gateway.estimators import ESTIMATORS, MTMethod, make_estimator
from gateway.estimators.dispatch_encoder import encoder_batch, encoder_kernel_state, encoder_reset, encoder_update
from gateway.estimators.kinds import EST_SIZE, K_MT
from gateway.outputs import decode_outputs
from gateway.sim import ToneWheel, generate_frames, make_scenario
from gateway.sim.ecu import sensors_for

WHEELS = ("FL", "FR", "RL", "RR")


# ----------------------------------------------------------------------------- issue 14: Quality at steady speed
@pytest.mark.parametrize("wheels", [WHEELS, ("FR",)])
def test_encoder_only_wheels_at_steady_speed_are_quality_0(wheels):
    """Encoder-only wheels at a constant 60 rad/s: every output after warm-up is Quality 0 (valid).

    MT calculates every second ENC frame; the frame in between brings nothing new and must not read
    as "no edge came" (which held the value stale and sent Quality 1 whenever that frame was the last
    before an output tick)."""
    cfg = build_config(None, tuple(f"{w}:sensors=encoder" for w in wheels))
    sc = make_scenario("constant", 2.0, speed=60.0)
    frames = generate_frames(sc, sensors_for(cfg), seed=3)
    core = GatewayCore(cfg)
    outs = [o for msg in frames for o in core.on_frames((msg,))]
    dec = decode_outputs(outs)
    for w in wheels:
        d = dec[w]
        late = d["t"] > d["t"][0] + 0.3                     # after warm-up
        assert late.sum() > 100, w
        q = d["quality"][late]
        assert np.all(q == 0), (w, int(np.sum(q != 0)), int(late.sum()))
        assert np.allclose(d["speed"][late], 60.0, atol=0.5), w


# ----------------------------------------------------------------------------- the kernels behind the classes
ROOT = Path(__file__).resolve().parent.parent
KERNEL_METHODS = ("m", "t", "mt", "dlmt", "tsa", "tsa-nrls", "notch")
CALC_METHODS = ("m", "t", "mt", "dlmt")           # one calculation every calc_frames frames


def frames(scenario="abs", duration=3.0, ppr=48, seed=5):
    sc = make_scenario(scenario, duration=duration)
    edges = ToneWheel(ppr=ppr).edge_times(sc.wheels["FL"])
    ft = np.floor(np.arange(0.0013, duration, 0.005) * 1e6) * 1e-6
    n = np.searchsorted(edges, ft, side="right")
    le = np.where(n > 0, np.floor(edges[np.maximum(n - 1, 0)] * 1e6) * 1e-6, 0.0)
    return n.astype(np.int64) + 7 * seed, le, ft


def stream(est, count, le, ft, resets=()):
    """Rows (t, speed, accel, radius, stale) of ``update`` frame by frame, NaN where it returned None."""
    rows = np.full((len(count), EST_SIZE), np.nan)
    for k in range(len(count)):
        if k in resets:
            est.reset()
        e = est.update(int(count[k]), float(le[k]), float(ft[k]))
        if e is not None:
            rows[k] = (e.t, e.speed, e.accel, e.radius, float(e.stale))
    return rows


def same_rows(a, b, rtol=0.0):
    assert a.shape == b.shape
    assert np.array_equal(np.isnan(a), np.isnan(b))
    ok = ~np.isnan(a)
    assert np.all(np.abs(a[ok] - b[ok]) <= rtol * np.abs(b[ok])), np.max(np.abs(a[ok] - b[ok]))


@pytest.mark.parametrize("name", KERNEL_METHODS)
def test_dispatcher_steps_the_classes_state(name):
    """encoder_update on an instance's arrays gives what the class gives, and steps that instance."""
    count, le, ft = frames()
    ref = stream(ESTIMATORS[name](), count, le, ft)
    est = ESTIMATORS[name]()
    kind, f, i = encoder_kernel_state(est)
    assert kind == est.kind
    out = np.empty(EST_SIZE)
    rows = np.full_like(ref, np.nan)
    for k in range(len(count)):
        if encoder_update(kind, f, i, count[k], le[k], ft[k], out):
            rows[k] = out
    same_rows(rows, ref)
    assert np.isfinite(ref[:, 1]).sum() > 100
    encoder_reset(kind, f, i)                                  # the instance forgot its history too
    same_rows(stream(est, count, le, ft), ref)


def test_dispatcher_refuses_what_it_does_not_know():
    with pytest.raises(ValueError):
        encoder_update(999, np.zeros(8), np.zeros(8, np.int64), 1, 0.0, 0.0, np.empty(EST_SIZE))
    with pytest.raises(TypeError):
        encoder_kernel_state(make_estimator("phase-fit"))
    with pytest.raises(TypeError):
        encoder_kernel_state(object())


@pytest.mark.parametrize("name", CALC_METHODS)
def test_between_calculations_nothing_new_and_never_stale_at_speed(name):
    """The issue-14 rule at the estimator: None between calculations, a fresh value at each one."""
    count, le, ft = frames("constant", 2.0)
    rows = stream(ESTIMATORS[name](), count, le, ft)
    got = np.isfinite(rows[:, 1])
    k = np.arange(len(count))
    assert np.all(~got[k % 2 == 0])                          # frames 1, 3, 5 ... (1-based): between
    assert got[(k % 2 == 1) & (k > 4)].all()                   # every calculation after warm-up
    assert np.all(rows[got, 4] == 0.0)


def _random_record(steps, gaps, phase, count0=123456):
    """Edge counts from ``count0`` (stops included) and edge times inside their frame intervals at 1 us
    ticks; ``gaps`` frames lost on the bus (frame time jumps by 10 or 15 ms)."""
    n = len(steps)
    jump = np.ones(n)
    for g in gaps:
        jump[g % n] += 1 + g % 2
    ft = np.round((3.0 + 0.005 * np.cumsum(jump)) * 1e6) * 1e-6
    count = count0 + np.cumsum(steps)
    rng = np.random.default_rng(int(phase * 1e6))
    le = np.zeros(n)
    last = 0.0
    for k in range(n):
        if k > 0 and steps[k] > 0:
            last = np.floor((ft[k] - rng.uniform(0, 0.00499)) * 1e6) * 1e-6
        le[k] = last
    return count.astype(np.int64), le, ft


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 9) | st.just(0), min_size=1, max_size=200),
       st.lists(st.integers(0, 199), max_size=6), st.lists(st.integers(1, 199), max_size=3),
       st.floats(0.0, 1.0), st.sampled_from(KERNEL_METHODS), st.integers(-2 ** 40, 2 ** 40))
def test_streaming_equals_batch_on_random_streams(steps, gaps, resets, phase, name, count0):
    """batch (the njit driver) == update frame by frame, bit for bit, with stops, lost frames, resets
    (the batch restarted from a reset state at each reset) and any unwrapped count (negative, past 2^24)."""
    count, le, ft = _random_record(steps, gaps, phase, count0)
    resets = sorted({r for r in resets if r < len(count)})
    ref = stream(ESTIMATORS[name](), count, le, ft, resets)
    est = ESTIMATORS[name]()
    parts = []
    for a, b in zip([0, *resets], [*resets, len(count)]):
        est.reset()
        r = est.run_batch(count[a:b], le[a:b], ft[a:b])
        parts.append(np.column_stack([r["t"], r["speed"], r["accel"], r["radius"], r["stale"].astype(float)]))
    rows = np.concatenate(parts)
    rows[np.isnan(rows[:, 1]), 4] = np.nan                      # no estimate: no stale flag either
    same_rows(rows, ref)


_INTERPRETED = r'''
import json, sys
import numpy as np
from gateway.estimators import ESTIMATORS
from gateway.estimators.dispatch_encoder import encoder_batch
from gateway.estimators.kinds import EST_SIZE
assert type(encoder_batch).__name__ == "function"       # plain Python, not a numba dispatcher
names, cols = json.loads(sys.argv[1]), np.load(sys.argv[2])
res = {}
for name in names:
    est = ESTIMATORS[name](ppr=int(cols["ppr"]))
    rows = np.empty((len(cols["count"]), EST_SIZE))
    encoder_batch(est.kind, est._f, est._i, cols["count"], cols["le"], cols["ft"], rows)
    res[name] = rows
from gateway.calibration import EncoderCorrection
corr = EncoderCorrection(48, list(np.linspace(-0.004, 0.004, 48)), 150.0)
omega = np.where(np.arange(len(cols["count"])) % 3 == 0, np.nan, 60.0)
res["calibration"] = np.array(corr.correct_times(cols["count"], cols["le"], cols["ft"], omega))
np.savez(sys.argv[3], **res)
'''


def test_interpreted_source_equals_compiled(tmp_path):
    """NUMBA_DISABLE_JIT=1 runs the kernels' source as Python: the same numbers as the machine code
    (estimators and the tone-wheel correction)."""
    count, le, ft = frames("abs", 4.5)
    np.savez(tmp_path / "in.npz", count=count, le=le, ft=ft, ppr=48)
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    r = subprocess.run([sys.executable, "-c", _INTERPRETED, json.dumps(KERNEL_METHODS), str(tmp_path / "in.npz"),
                        str(tmp_path / "out.npz")], env=env, cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    interpreted = np.load(tmp_path / "out.npz")
    for name in KERNEL_METHODS:
        est = ESTIMATORS[name]()
        rows = np.empty((len(count), EST_SIZE))
        encoder_batch(est.kind, est._f, est._i, count, le, ft, rows)
        assert np.isfinite(rows[:, 1]).sum() > 100, name
        same_rows(interpreted[name], rows, rtol=1e-12)
    corr = EncoderCorrection(48, list(np.linspace(-0.004, 0.004, 48)), 150.0)
    omega = np.where(np.arange(len(count)) % 3 == 0, np.nan, 60.0)
    compiled = np.array(corr.correct_times(count, le, ft, omega))
    assert not np.array_equal(compiled[0], le)
    assert np.array_equal(interpreted["calibration"], compiled)


# ----------------------------------------------------------------------------- the encoder calibration kernel


@settings(max_examples=40, deadline=None)
@given(st.integers(-2 ** 40, 2 ** 40), st.floats(0.0, 1e4), st.floats(0.0, 0.01),
       st.floats(-1e4, 1e4) | st.just(float("nan")) | st.just(0.0), st.floats(-1e3, 1e3),
       st.sampled_from((1, 4, 48, 60)), st.integers(0, 2 ** 32 - 1))
def test_encoder_correction_kernel(count, le, lag, omega, ppm, ppr, seed):
    """correct_encoder: the clock rescaled, the edge moved by e_k / |omega| (never after the frame), no tooth
    correction without a speed; the identity correction changes nothing."""
    ft = le + lag
    table = np.random.default_rng(seed).normal(0.0, 0.005, ppr)
    f, i = build_encoder_correction(EncoderCorrection(ppr, list(table), ppm))
    s = 1.0 / (1.0 + ppm * 1e-6)
    got_le, got_ft = correct_encoder(f, i, count, le, ft, omega)
    assert got_ft == ft * s
    if np.isfinite(omega) and abs(omega) > 1e-3:
        assert got_le == min(le * s - table[count % ppr] / abs(omega), ft * s)
    else:
        assert got_le == le * s
    for ident in (EncoderCorrection(ppr), None):
        assert correct_encoder(*build_encoder_correction(ident), count, le, ft, omega) == (le, ft)


def test_kernel_state_of_a_calibrated_estimator_is_the_estimators():
    """The engine steps the estimator's own arrays; the calibration wrapper's correction comes separately."""
    est = MTMethod(ppr=48)
    wrapped = EncoderCorrection(48, [0.001] * 48, 10.0).wrap(est)
    kind, f, i = encoder_kernel_state(wrapped)
    assert kind == K_MT and f is est._f and i is est._i


def test_encoder_correction_rejects_a_table_of_the_wrong_size():
    with pytest.raises(ValueError, match="ppr = 48"):
        build_encoder_correction(EncoderCorrection(48, [0.001] * 47))
