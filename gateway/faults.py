"""Sensor and input fault codes, their detection thresholds and recovery rules.

In the spirit of a resolver-to-digital converter's fault outputs (loss of
signal, degradation of signal, loss of tracking). ``WHEEL_DIAG_<W>.FaultCode``
carries the most severe active code; ``GATEWAY_STATUS.Fault<W>`` its class
(0 ok, 1 degraded, 2 fault, 3 not configured); the log names every change.

Each fault *latches* for ``HOLD_S`` after its condition was last seen, so a
flickering condition reads as one fault and the recovery is visible (the latch is
``gateway.engine.wheel.raise_fault``; this module holds the codes and thresholds).
"""
from __future__ import annotations

from enum import IntEnum


class Fault(IntEnum):
    NONE = 0
    LOSS_OF_SIGNAL = 1        # Sin-Cos radius < 1.0 V (nominal 4.5 V): no usable signal
    DEGRADED_SIGNAL = 2       # radius outside 3.0 .. 5.6 V: gain/connector/air-gap problem
    CLIPPING = 3              # ECU over-range flag, or a sample within 1 LSB of an ADC rail
    STALE_INPUT = 4           # no frame of a configured sensor for stale-timeout (default 20 ms)
    COUNTER_GAP = 5           # samples or ENC frames missing; the estimator restarted
    SUPPLY_FAULT = 6          # ECU reports its supply out of range (Status bit 1)
    IMPLAUSIBLE_ENCODER = 7   # edges faster than 500 rad/s, or ECU time going backwards
    ESTIMATOR_DIVERGENCE = 8  # non-finite or |speed| > 500 rad/s or |accel| > 20000 rad/s^2
    SENSOR_DISAGREEMENT = 9   # Sin-Cos and encoder differ by > max(2 rad/s, 10 %) for 50 ms (compared
                              # only while the encoder updates within 20 ms, i.e. above ~7 rad/s at 48 ppr)
    SENSOR_CHANGED = 10       # the online Sin-Cos calibration saw its learned parameters jump beyond their
                              # uncertainty (sensor replaced, magnet moved): re-learning (gateway.engine.learn)
    SECOND_SENDER = 11        # two ECUs on one input id (SINCOS_<W> or ENC_<W>): frames one ECU cannot have sent
                              # (counter / FrameTime / edges going back, a repeated counter with another payload,
                              # an odd counter), 4 within 50 ms of each other (gateway.engine.decode); nothing of
                              # that sensor is used until 0.1 s after the last such frame


#: faults that make the output invalid (Quality 2); every other active fault degrades it (Quality 1)
INVALIDATING = {Fault.LOSS_OF_SIGNAL, Fault.STALE_INPUT, Fault.ESTIMATOR_DIVERGENCE, Fault.SECOND_SENDER}
#: severity order for the single FaultCode of WHEEL_DIAG (most severe first)
SEVERITY = [Fault.LOSS_OF_SIGNAL, Fault.STALE_INPUT, Fault.SECOND_SENDER, Fault.ESTIMATOR_DIVERGENCE, Fault.SUPPLY_FAULT,
            Fault.CLIPPING, Fault.IMPLAUSIBLE_ENCODER, Fault.DEGRADED_SIGNAL, Fault.SENSOR_DISAGREEMENT,
            Fault.COUNTER_GAP, Fault.SENSOR_CHANGED]

HOLD_S = 0.1

LOS_RADIUS = 1.0
RADIUS_BAND = (3.0, 5.6)
MAX_PLAUSIBLE_SPEED = 500.0
MAX_PLAUSIBLE_ACCEL = 20000.0
DISAGREE_ABS, DISAGREE_REL, DISAGREE_TIME = 2.0, 0.10, 0.05
DISAGREE_MAX_LAG = 0.02  # s: compared only when both values describe instants this close (encoder fast enough)
