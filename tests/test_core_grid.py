"""The output grid: tick k of every periodic output is at k / rate on the bus clock, whenever a run began.

A daemon starts its clock at start-up, the replay of its record at the first frame: both must put every
tick at the same instant, or a frame a few microseconds from a tick lands on different sides of it (this
was measured on vcan: a running sum of 0.01 s had drifted 18 us in 40 s at 1.8e9 s since 1970)."""
from hypothesis import given, settings, strategies as st

from gateway.config import GatewayConfig, WheelSpec
from gateway.core import GRACE, GatewayCore

SPEED_ID = 0x094


def tick_instants(start: float, until: float, rate: int) -> list[float]:
    core = GatewayCore(GatewayConfig(wheels={"FL": WheelSpec("FL", output_rate=rate)}))
    core.start_clock(start)
    out = []
    t = start
    while t < until:
        t += 0.5
        out += [m.timestamp - GRACE for m in core.on_time(t) if m.arbitration_id == SPEED_ID]
    return out


@settings(max_examples=8, deadline=None)
@given(offset=st.floats(0.0, 30.0), rate=st.sampled_from([50, 100, 200, 333]))
def test_a_late_start_lands_on_the_same_ticks(offset, rate):
    t0 = 1_797_227_300.123456
    early = tick_instants(t0, t0 + 40.0, rate)
    late = tick_instants(t0 + offset, t0 + 40.0, rate)
    common = [T for T in early if T >= late[0]]
    assert common[:len(late)] == late[:len(common)]
    assert len(common) > 0.2 * rate


@settings(max_examples=400, deadline=None)
@given(sec=st.integers(0, 4_000_000_000), ns=st.integers(0, 999_999_999), small=st.floats(-1e3, 1e6) | st.integers(0, 2**37).map(lambda k: k / 128))
def test_arrival_times_are_rounded_as_the_record_stores_them(sec, ns, small):
    """The live core must see the arrival time its record will hold: SocketCAN's ns stamp written with
    python-can's ``f"{t:f}"`` and read back (a 1 us disagreement once moved an output across a window
    edge between a vcan run and the replay of its record)."""
    import numpy as np
    from gateway.core import to_microseconds
    for t in (sec + ns * 1e-9, small):
        stored = float(f"{t:f}")
        assert to_microseconds(t) == stored
        assert to_microseconds(np.float64(t)) == stored   # numpy's round() is not correctly rounded
        assert to_microseconds(stored) == stored               # idempotent on what a log holds
        assert to_microseconds(t) == round(t, 6)             # ties to even, as Python's decimal rounding
