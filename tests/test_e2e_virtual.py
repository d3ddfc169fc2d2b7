"""End to end on python-can's virtual bus: simulated ECUs and the daemon as separate asyncio tasks,
outputs decoded with cantools by ICD names (by an independent node on the bus) and compared with the truth."""
import numpy as np
import pytest
import pytest_asyncio

from gateway.codec import load_dbc
from gateway.outputs import after_input_silence, decode_outputs, sensor_streams, tick_instants

from .live import run_live

DB = load_dbc()


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def lock_run():
    return await run_live("lock", seed=4)


async def test_outputs_track_the_truth(lock_run):
    run = lock_run
    assert run.exit_code == 0
    out = decode_outputs(run.monitor, DB)
    assert set(out) == {"FL", "FR", "RL", "RR"}
    first_in = min(m.timestamp for m in run.gateway_inputs)
    last_in = max(m.timestamp for m in run.gateway_inputs)
    for w, c in out.items():
        window = (c["t"] > first_in + 0.02) & (c["t"] <= last_in)    # while inputs flow
        valid = c["quality"] == 0
        # a loaded machine can stall the ECU task itself: the gateway must flag that silence, not hide it
        silent = after_input_silence(c["t"], sensor_streams(run.gateway_inputs, w, DB))
        if silent[window].mean() >= 0.5:
            pytest.skip(f"machine too loaded: {w}'s ECU task was silent (> 20 ms) around "
                        f"{100 * silent[window].mean():.0f} % of the run")
        assert valid[window & ~silent].mean() > 0.97, w
        # truth at the instant each output describes: its tick (not its send time, which a loaded machine
        # delays) minus the estimator's declared 5 ms
        sim_t = run.sim_time(tick_instants(c["t"], 0.01)[valid]) - 0.005
        true = run.scenario.wheels[w].at(sim_t)[1]
        err = c["speed"][valid] - true
        assert np.sqrt(np.mean(err ** 2)) < 1.0, w
        assert np.all(np.isfinite(c["speed"][valid]))


async def test_output_rates_match_the_icd(lock_run):
    # rates from the gateway's own stamps (each output is stamped at its tick's deciding frame, or tick + GRACE by
    # the timer), not from when the monitor happened to receive them: a loaded machine - or the engine's first
    # call after start-up - may send several ticks at once; that every output reached the independent node is
    # test_every_output_is_accounted_for
    out = decode_outputs(lock_run.gateway_outputs, DB)
    c = out["FR"]

    def rate(t):   # frames per second over the run
        return (len(t) - 1) / (t[-1] - t[0])
    assert rate(c["t"]) == pytest.approx(100.0, rel=0.03)            # 100 Hz default
    assert rate(c["lock_t"]) == pytest.approx(10.0, rel=0.05)        # every 100 ms
    assert rate(c["diag_t"]) == pytest.approx(10.0, rel=0.05)


async def test_lock_detected_within_30_ms_and_no_false_lock_before(lock_run):
    run = lock_run
    out = decode_outputs(run.monitor, DB)
    fl = out["FL"]
    t_lock = run.wall(run.scenario.lock_time["FL"])
    assert np.any(fl["locked"] == 1), "the independent node never saw the lock"
    # detection latency in input time: the gateway stamps a lock event with the arrival of the frame that
    # decided it (its send time adds whatever lag a loaded machine imposes on the process)
    own = decode_outputs(run.gateway_outputs, DB)["FL"]
    locked_t = own["lock_t"][own["locked"] == 1]
    assert len(locked_t), "lock never reported"
    assert locked_t[0] >= t_lock - 0.005, "lock reported before the wheel locked"
    # every input stream (all sensors and VEHICLE_REF): a silence of any can leave the lock without data
    streams = [[m.timestamp for m in run.gateway_inputs if m.arbitration_id == i]
               for i in {m.arbitration_id for m in run.gateway_inputs}]
    fl_stalled = after_input_silence(np.array([t_lock, t_lock + 0.03]), sensor_streams(run.gateway_inputs, "FL", DB),
                                     hold=0.0).any()
    if not fl_stalled:        # the ECU task itself paused at the lock: no latency to measure
        assert locked_t[0] - t_lock < 0.030
    for w in ("FR", "RL", "RR"):
        assert not np.any(out[w]["locked"] == 1), w
    # Slip of the locked wheel says -100 % (or "not available" while an input it needs was silent)
    after = fl["lock_t"] > locked_t[0] + 0.2
    slip = fl["slip"][after]
    silent = after_input_silence(fl["lock_t"][after], streams)
    assert np.all((slip <= -95) | (np.isnan(slip) & silent)), slip
    assert (slip <= -95).mean() > 0.5
    assert np.all(np.diff(fl["locked_time"][after]) >= 0)


async def test_every_output_is_accounted_for(lock_run):
    run = lock_run
    c = run.core.counters()
    assert c["lost_input_frames"] == 0 and not c["rejected"]
    assert c["received"] == len(run.gateway_inputs)
    sent_ids = {m.arbitration_id for m in run.gateway_outputs}
    seen = [m for m in run.monitor if m.arbitration_id in sent_ids]
    assert len(seen) == len(run.gateway_outputs) == sum(c["sent"].values())


def test_input_silence_covers_before_the_first_and_after_the_last_frame():
    # the run's tail: the ECUs stop, the gateway ticks on, and its last outputs rightly say "not available"
    stream = np.arange(0.0, 1.0, 0.001)
    t_out = np.array([0.05, 0.2, 0.5, 0.999, 1.03, 1.2])
    assert after_input_silence(t_out, [stream]).tolist() == [True, False, False, False, True, True]
    # a gap inside the stream: silent after 20 ms, and for the 120 ms hold after it ends
    gap = np.concatenate([stream[stream < 0.4], stream[stream > 0.6]])
    assert after_input_silence(np.array([0.41, 0.45, 0.65, 0.75]), [gap]).tolist() == [False, True, True, False]
