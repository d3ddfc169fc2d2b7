#!/usr/bin/env python3
"""Write dbc/wheel_gateway.dbc from the ICD (../shared/ICD.md).

The DBC is the artefact that rigs and loggers load; this script only keeps the
four wheels' copies identical. Run it after changing the layout, then run
tests/test_dbc.py, which checks the result against the ICD tables.
"""
from pathlib import Path

WHEELS = ("FL", "FR", "RL", "RR")

# Identifier plan (11 bit, lower = higher priority):
#   0x080-0x08F  gateway inputs; one acceptance filter 0x080/0x7F0 admits them all.
#                0x080+w SINCOS_<W>, 0x084+w ENC_<W>, 0x088 VEHICLE_REF,
#                0x089-0x08F reserved (received but rejected as "unknown input id").
#   0x090-0x09B  gateway real-time outputs: lock before speed before acceleration.
#   0x0C0-0x0C8  gateway diagnostics: low priority, never delays the above.
SINCOS_ID, ENC_ID, REF_ID = 0x080, 0x084, 0x088
LOCK_ID, SPEED_ID, ACCEL_ID, DIAG_ID, STATUS_ID = 0x090, 0x094, 0x098, 0x0C0, 0x0C8

# Worst-case classic CAN frame, 11-bit id, DLC 8: 44 + 64 = 108 bits, plus up to
# floor((34 + 64 - 1) / 4) = 24 stuff bits, plus 3 bits interframe space = 135 bits.
FRAME_BITS = 135
RATES = {  # frames per second at default rates, four wheels
    "SINCOS_<W>": 4 * 500, "ENC_<W>": 4 * 200, "VEHICLE_REF": 100,
    "WHEEL_SPEED_<W>": 4 * 100, "WHEEL_ACCEL_<W>": 4 * 100, "WHEEL_LOCK_<W>": 4 * 10,
    "WHEEL_DIAG_<W>": 4 * 10, "GATEWAY_STATUS": 1,
}


def bus_load() -> tuple[int, float]:
    fps = sum(RATES.values())
    return fps, fps * FRAME_BITS / 1e6


def sg(name, start, length, signed, scale, offset, lo, hi, unit, receivers="GATEWAY"):
    sign = "-" if signed else "+"
    return (f' SG_ {name} : {start}|{length}@1{sign} ({scale:.10g},{offset:.10g}) '
            f'[{lo:.10g}|{hi:.10g}] "{unit}" {receivers}')


def main() -> None:
    fps, load = bus_load()
    out = ['VERSION "wheel_gateway 1.0"', "", "NS_ :", "    CM_", "    BA_DEF_", "    BA_",
           "    VAL_", "    BA_DEF_DEF_", "", "BS_:", "",
           "BU_: SINCOS_ECU ENC_ECU REF_SENSOR GATEWAY ABS_TCS LOGGER", "", ""]
    comments, values, cycle = [], [], []
    consumers = "ABS_TCS,LOGGER"
    for w, wheel in enumerate(WHEELS):
        sid = SINCOS_ID + w
        out.append(f"BO_ {sid} SINCOS_{wheel}: 8 SINCOS_ECU")
        out.append(sg("Counter", 0, 8, False, 1, 0, 0, 255, ""))
        for i, (name, start) in enumerate((("Sin0", 8), ("Cos0", 20), ("Sin1", 32), ("Cos1", 44))):
            out.append(sg(name, start, 12, True, 0.0025, 0, -5.12, 5.1175, "V"))
        out.append(sg("Status", 56, 8, False, 1, 0, 0, 255, ""))
        out.append("")
        comments.append(f'CM_ BO_ {sid} "Sin-Cos encoder ADC samples of wheel {wheel}: two consecutive 1 kHz samples per frame, sample 1 taken 1 ms after sample 0.";')
        comments.append(f'CM_ SG_ {sid} Counter "Index of sample 0 of this frame modulo 256; advances by 2 per frame.";')
        comments.append(f'CM_ SG_ {sid} Status "Bit 0: ADC over-range in this frame. Bit 1: ECU supply out of range. Other bits 0.";')
        cycle.append((sid, 2))
    for w, wheel in enumerate(WHEELS):
        eid = ENC_ID + w
        out.append(f"BO_ {eid} ENC_{wheel}: 8 ENC_ECU")
        out.append(sg("EdgeCount", 0, 16, False, 1, 0, 0, 65535, ""))
        out.append(sg("LastEdgeTime", 16, 24, False, 1, 0, 0, 16777215, "us"))
        out.append(sg("FrameTime", 40, 24, False, 1, 0, 0, 16777215, "us"))
        out.append("")
        comments.append(f'CM_ BO_ {eid} "Tone-wheel encoder of wheel {wheel}: rising edges time-stamped by the ECU free-running 1 MHz counter, reported every 5 ms.";')
        comments.append(f'CM_ SG_ {eid} EdgeCount "Rising edges counted since power-up, modulo 65536.";')
        comments.append(f'CM_ SG_ {eid} LastEdgeTime "ECU time of the most recent counted edge, modulo 2^24 us.";')
        comments.append(f'CM_ SG_ {eid} FrameTime "ECU time at which this frame was latched, modulo 2^24 us.";')
        cycle.append((eid, 5))
    out.append(f"BO_ {REF_ID} VEHICLE_REF: 8 REF_SENSOR")
    out.append(sg("RefSpeed", 0, 16, False, 0.01, 0, 0, 655.34, "m/s"))
    out.append(sg("Counter", 16, 4, False, 1, 0, 0, 15, ""))
    out.append("")
    comments.append(f'CM_ BO_ {REF_ID} "Reference vehicle speed from a fifth wheel, GNSS or a test-bench belt. Optional.";')
    comments.append(f'CM_ SG_ {REF_ID} RefSpeed "0xFFFF = not available.";')
    values.append(f'VAL_ {REF_ID} RefSpeed 65535 "NotAvailable" ;')
    cycle.append((REF_ID, 10))

    quality = '3 "Initialising" 2 "Invalid" 1 "Degraded" 0 "Valid"'
    for w, wheel in enumerate(WHEELS):
        lid = LOCK_ID + w
        out.append(f"BO_ {lid} WHEEL_LOCK_{wheel}: 8 GATEWAY")
        out.append(sg("Locked", 0, 1, False, 1, 0, 0, 1, "", consumers))
        out.append(sg("Slip", 8, 8, True, 1, 0, -127, 127, "%", consumers))
        out.append(sg("LockedTime", 16, 16, False, 1, 0, 0, 65535, "ms", consumers))
        out.append(sg("Counter", 32, 4, False, 1, 0, 0, 15, "", consumers))
        out.append("")
        comments.append(f'CM_ BO_ {lid} "Lock state of wheel {wheel}. Sent on every change of Locked and every 100 ms.";')
        comments.append(f'CM_ SG_ {lid} Slip "Longitudinal slip (R*omega - v)/v in percent: negative when braking, -100 = locked. 0x80 (-128) = not available (no reference speed or vehicle below 1 m/s).";')
        comments.append(f'CM_ SG_ {lid} LockedTime "Time since the wheel was detected locked, saturating at 65535 ms; 0 when not locked.";')
        values.append(f'VAL_ {lid} Slip -128 "NotAvailable" ;')
        values.append(f'VAL_ {lid} Locked 1 "Locked" 0 "Rolling" ;')
        cycle.append((lid, 100))
    for w, wheel in enumerate(WHEELS):
        vid = SPEED_ID + w
        out.append(f"BO_ {vid} WHEEL_SPEED_{wheel}: 8 GATEWAY")
        out.append(sg("Speed", 0, 16, True, 0.01, 0, -327.67, 327.67, "rad/s", consumers))
        out.append(sg("LinearSpeed", 16, 16, False, 0.01, 0, 0, 655.34, "m/s", consumers))
        out.append(sg("Quality", 32, 4, False, 1, 0, 0, 15, "", consumers))
        out.append(sg("Counter", 36, 4, False, 1, 0, 0, 15, "", consumers))
        out.append("")
        comments.append(f'CM_ BO_ {vid} "Angular speed of wheel {wheel}. Sent at the configured output rate (default 100 Hz, up to 500 Hz).";')
        comments.append(f'CM_ SG_ {vid} Speed "Signed angular speed, positive forward. Raw -32768 (0x8000) = not available.";')
        comments.append(f'CM_ SG_ {vid} LinearSpeed "Wheel radius times abs(Speed). Raw 0xFFFF = not available.";')
        values.append(f'VAL_ {vid} Quality {quality} ;')
        values.append(f'VAL_ {vid} Speed -32768 "NotAvailable" ;')
        values.append(f'VAL_ {vid} LinearSpeed 65535 "NotAvailable" ;')
        cycle.append((vid, 10))
    for w, wheel in enumerate(WHEELS):
        aid = ACCEL_ID + w
        out.append(f"BO_ {aid} WHEEL_ACCEL_{wheel}: 8 GATEWAY")
        out.append(sg("Accel", 0, 16, True, 0.1, 0, -3276.7, 3276.7, "rad/s^2", consumers))
        out.append(sg("Quality", 16, 4, False, 1, 0, 0, 15, "", consumers))
        out.append(sg("Counter", 20, 4, False, 1, 0, 0, 15, "", consumers))
        out.append("")
        comments.append(f'CM_ BO_ {aid} "Angular acceleration of wheel {wheel}. Sent with WHEEL_SPEED at the configured output rate.";')
        comments.append(f'CM_ SG_ {aid} Accel "Raw -32768 (0x8000) = not available.";')
        values.append(f'VAL_ {aid} Quality {quality} ;')
        values.append(f'VAL_ {aid} Accel -32768 "NotAvailable" ;')
        cycle.append((aid, 10))
    for w, wheel in enumerate(WHEELS):
        did = DIAG_ID + w
        out.append(f"BO_ {did} WHEEL_DIAG_{wheel}: 8 GATEWAY")
        out.append(sg("Amplitude", 0, 10, False, 0.01, 0, 0, 10.22, "V", "LOGGER"))
        out.append(sg("OffsetSin", 10, 8, True, 0.002, 0, -0.254, 0.254, "V", "LOGGER"))
        out.append(sg("OffsetCos", 18, 8, True, 0.002, 0, -0.254, 0.254, "V", "LOGGER"))
        out.append(sg("GainSin", 26, 8, True, 0.1, 0, -12.7, 12.7, "%", "LOGGER"))
        out.append(sg("GainCos", 34, 8, True, 0.1, 0, -12.7, 12.7, "%", "LOGGER"))
        out.append(sg("QuadratureError", 42, 8, True, 0.1, 0, -12.7, 12.7, "deg", "LOGGER"))
        out.append(sg("ResidualRms", 50, 8, False, 0.5, 0, 0, 127, "mV", "LOGGER"))
        out.append(sg("FaultCode", 58, 4, False, 1, 0, 0, 15, "", "LOGGER"))
        out.append(sg("LearnState", 62, 2, False, 1, 0, 0, 3, "", "LOGGER"))
        out.append("")
        comments.append(f'CM_ BO_ {did} "Online sensor model and health of wheel {wheel}, 10 Hz. Model: Sin = A(1+GainSin)sin(theta)+OffsetSin, Cos = A(1+GainCos)cos(theta+QuadratureError)+OffsetCos. Amplitude and ResidualRms: ellipse fit of the last 100 ms of samples as the gateway uses them (after the calibration file and the online correction).";')
        comments.append(f'CM_ SG_ {did} Amplitude "Mean Sin-Cos radius. Raw 1023 = not available (no Sin-Cos sensor or no samples).";')
        for sig in ("OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError"):
            comments.append(f'CM_ SG_ {did} {sig} "The sensor as the gateway corrects it: the learned model of the online calibration composed with the calibration file, once it has learned 2 electrical revolutions since its last restart (LearnState 1-3); else (LearnState 0, or too early) the ellipse fit of the last 100 ms of samples after the calibration file, without the online correction.";')
        comments.append(f'CM_ SG_ {did} ResidualRms "RMS of the Sin-Cos samples about the fitted ellipse (what the online correction leaves).";')
        comments.append(f'CM_ SG_ {did} FaultCode "Most severe active fault of this wheel; codes in README (0 = none).";')
        comments.append(f'CM_ SG_ {did} LearnState "Online calibration of the Sin-Cos sensor: 0 off (learning switched off, or no Sin-Cos sensor; offsets etc. are the window fit), 1 learning (nothing applied yet, or a candidate on probation), 2 applied (the learned correction is in the output), 3 withdrawn (hold-off after a withdrawal, or re-learning after SENSOR_CHANGED). Logs from before this signal read 0.";')
        values.append(f'VAL_ {did} LearnState 3 "Withdrawn" 2 "Applied" 1 "Learning" 0 "Off" ;')
        for sig, raw in (("Amplitude", 1023), ("OffsetSin", -128), ("OffsetCos", -128), ("GainSin", -128),
                         ("GainCos", -128), ("QuadratureError", -128), ("ResidualRms", 255)):
            values.append(f'VAL_ {did} {sig} {raw} "NotAvailable" ;')
        cycle.append((did, 100))
    out.append(f"BO_ {STATUS_ID} GATEWAY_STATUS: 8 GATEWAY")
    out.append(sg("Uptime", 0, 16, False, 1, 0, 0, 65535, "s", "LOGGER"))
    for w, wheel in enumerate(WHEELS):
        out.append(sg(f"Fault{wheel}", 16 + 2 * w, 2, False, 1, 0, 0, 3, "", "LOGGER"))
        values.append(f'VAL_ {STATUS_ID} Fault{wheel} 3 "NotConfigured" 2 "Fault" 1 "Degraded" 0 "Ok" ;')
    # FramesReceived gave up its two top bits (16 -> 14) to ForeignSender and RecordingFailing: see its comment
    out.append(sg("FramesReceived", 24, 14, False, 1, 0, 0, 16383, "", "LOGGER"))
    out.append(sg("ForeignSender", 38, 1, False, 1, 0, 0, 1, "", "LOGGER"))
    out.append(sg("RecordingFailing", 39, 1, False, 1, 0, 0, 1, "", "LOGGER"))
    out.append(sg("FramesRejected", 40, 8, False, 1, 0, 0, 255, "", "LOGGER"))
    out.append(sg("FramesLost", 48, 8, False, 1, 0, 0, 255, "", "LOGGER"))
    out.append(sg("BusLoad", 56, 8, False, 0.5, 0, 0, 127.5, "%", "LOGGER"))
    out.append("")
    comments.append(f'CM_ BO_ {STATUS_ID} "Gateway health, 1 Hz. Frame counts are over the last status period and saturate; exact totals are in the gateway log.";')
    comments.append(f'CM_ SG_ {STATUS_ID} Uptime "Seconds since start, saturating. Restarts from 0 when the gateway restarts (a crash, a watchdog restart, a power cycle): a drop of Uptime is the restart.";')
    comments.append(f'CM_ SG_ {STATUS_ID} FramesReceived "Frames the gateway received in the last period (its acceptance filters admit its inputs and its own output identifiers), saturating. 14 bits since ForeignSender and RecordingFailing took its top two: 16383 frames/s is more than classic CAN at 1 Mbit/s carries with DLC 8 (at most 1e6 / 111 = 9009 frames/s), so only a flood of short frames on the gateway\'s own identifiers can saturate it, where BusLoad 7 bits would have lost resolution on every frame.";')
    comments.append(f'CM_ SG_ {STATUS_ID} ForeignSender "1: in the last period (1 s) a frame with one of the gateway\'s own output identifiers came from another node (a second gateway, a replay tool, a spoofer). The gateway keeps sending; the count is in its log and stats.";')
    comments.append(f'CM_ SG_ {STATUS_ID} RecordingFailing "1: --record could not write in the last period (disk full, read-only, I/O error); the gateway keeps estimating and sending, and resumes recording when it can write again. 0 without --record.";')
    comments.append(f'CM_ SG_ {STATUS_ID} FramesLost "Input frames known lost in the last period: kernel receive-queue drops plus gaps in the ECU counters.";')
    comments.append(f'CM_ SG_ {STATUS_ID} BusLoad "Measured load of the bus over the last period, from the frames seen.";')
    cycle.append((STATUS_ID, 1000))

    net = (f'CM_ "Wheel-speed gateway, implements ../shared/ICD.md. Bus load with four wheels, both sensors and all '
           f'outputs at default rates: {fps} frames/s x {FRAME_BITS} bits (worst-case classic CAN frame with 11-bit id and DLC 8: '
           f'108 bits + 24 stuff bits + 3 bits interframe space) = {load * 1e6:.0f} bit/s = {100 * load:.1f} % of 1 Mbit/s '
           f'(about {100 * fps * 111 / 1e6:.1f} % without stuff bits). Identifiers: inputs 0x080-0x08F (acceptance filter 0x080 mask 0x7F0; '
           f'0x089-0x08F reserved), real-time outputs 0x090-0x09B (lock, then speed, then acceleration), diagnostics 0x0C0-0x0C8. '
           f'Inputs have the highest priority because the sensor ECUs hold only a frame or two in their transmit buffers while the '
           f'gateway can queue; a change of lock state outranks the periodic speed and acceleration; diagnostics never delay them.";')
    out.append(net)
    out.extend(comments)
    out.append("")
    out.append('BA_DEF_ BO_ "GenMsgCycleTime" INT 0 10000;')
    out.append('BA_DEF_ BO_ "GenMsgSendType" STRING ;')
    out.append('BA_DEF_DEF_ "GenMsgCycleTime" 0;')
    out.append('BA_DEF_DEF_ "GenMsgSendType" "Cyclic";')
    for mid, ms in cycle:
        out.append(f'BA_ "GenMsgCycleTime" BO_ {mid} {ms};')
    for w in range(4):
        out.append(f'BA_ "GenMsgSendType" BO_ {LOCK_ID + w} "CyclicAndOnChange";')
    out.append("")
    out.extend(values)
    out.append("")
    Path(__file__).resolve().parent.parent.joinpath("dbc", "wheel_gateway.dbc").write_text("\n".join(out) + "\n")
    print(f"bus load {100 * load:.1f} % ({fps} frames/s)")


if __name__ == "__main__":
    main()
