"""The daemon's tick timer: a timerfd on the bus clock (CLOCK_REALTIME), readable at the absolute instant."""
import select
import time

import pytest

from gateway.timerfd import realtime_timer


@pytest.fixture
def timer():
    t = realtime_timer()
    if t is None:
        pytest.skip("no timerfd on this platform (the daemon then uses the loop's own timers)")
    yield t
    t.close()


def test_readable_at_the_instant_never_before(timer):
    for delay in (0.003, 0.0101, 0.02):
        at = time.time() + delay
        timer.arm(at)
        assert select.select([timer], [], [], 2.0)[0] == [timer]
        assert time.time() >= at                 # never early: the frame that decides a tick comes after it
        assert timer.clear() == 1
        assert select.select([timer], [], [], 0)[0] == []     # cleared: the loop does not spin on it


def test_disarm_and_a_past_instant(timer):
    timer.arm(time.time() + 0.01)
    timer.disarm()
    assert select.select([timer], [], [], 0.05)[0] == []
    timer.arm(time.time() - 1.0)                 # already past: expires at once
    assert select.select([timer], [], [], 1.0)[0] == [timer]
    assert timer.clear() == 1
