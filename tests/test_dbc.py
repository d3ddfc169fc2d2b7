"""The DBC implements ../shared/ICD.md: names, units, scaling, ranges, DLC, ids, one input filter, bus load."""
import re
from pathlib import Path

import pytest

WHEELS = ("FL", "FR", "RL", "RR")


def _input_tables(icd):
    """{message: {signal: (unit, type text)}} from the ICD's input tables."""
    out = {}
    for m in re.finditer(r"### `(\w+?)(?:_<W>)?`.*?\n\n(\|.*?)(?:\n\n|\Z)", icd, re.S):
        name, table = m.group(1), m.group(2)
        rows, previous = {}, None
        for line in table.splitlines()[2:]:
            cells = [c.strip() for c in line.strip("|").split("|")]
            typ = previous if cells[2] == "same" else cells[2]   # "Sin1, Cos1: same" as the row above
            previous = typ
            for sig in re.findall(r"`(\w+)`", cells[0]):
                rows[sig] = (cells[1], typ)
        out[name] = rows
    return out


def _output_rows(icd):
    """{message: [(signal, unit, signed?, bits, scale)]} from the ICD's output table."""
    out = {}
    for line in icd.split("## Outputs")[1].split("## Constraints")[0].splitlines():
        m = re.match(r"\| `(\w+?)(?:_<W>)?` \| (.*?) \| (.*?) \|$", line)
        if not m:
            continue
        sigs = []
        for s in re.finditer(r"`(\w+)` ([\w/^%]+ )?\((?:((?:un)?signed) )?(\d+) bit(?:, ([\d.]+) )?", m.group(2)):
            unit = s.group(2).strip() if s.group(2) else None
            sigs.append((s.group(1), unit, s.group(3) == "signed", int(s.group(4)),
                         float(s.group(5)) if s.group(5) else 1.0))
        out[m.group(1)] = (sigs, m.group(2))
    return out


def test_every_icd_message_exists_per_wheel(db, icd_text):
    names = {m.name for m in db.messages}
    for base in ("SINCOS", "ENC", "WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG"):
        assert f"`{base}_<W>`" in icd_text
        for w in WHEELS:
            assert f"{base}_{w}" in names
    assert {"VEHICLE_REF", "GATEWAY_STATUS"} <= names


def test_input_signals_match_icd(db, icd_text):
    tables = _input_tables(icd_text)
    assert set(tables) == {"SINCOS", "ENC", "VEHICLE_REF"}
    for base, rows in tables.items():
        for w in WHEELS if base != "VEHICLE_REF" else (None,):
            msg = db.get_message_by_name(base if w is None else f"{base}_{w}")
            assert {s.name for s in msg.signals} == set(rows), msg.name
            for sig_name, (unit, typ) in rows.items():
                s = msg.get_signal_by_name(sig_name)
                assert (s.unit or "-") == unit, (msg.name, sig_name)
                bits = int(re.search(r"(\d+) bit", typ).group(1))
                assert s.length == bits, (msg.name, sig_name)
                assert s.is_signed == ("signed" in typ and "unsigned" not in typ)
                res = re.search(r"([\d.]+) (?:V|m/s)/bit", typ)
                if res:
                    assert s.scale == pytest.approx(float(res.group(1)))
                rng = re.search(r"(-?[\d.]+) \.\. \+?([\d.]+)", typ)
                if rng:
                    assert s.minimum == pytest.approx(float(rng.group(1)))
                    assert s.maximum == pytest.approx(float(rng.group(2)))


def test_output_signals_match_icd(db, icd_text):
    rows = _output_rows(icd_text)
    assert {"WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK", "WHEEL_DIAG", "GATEWAY_STATUS"} <= set(rows)
    speed_sigs, _ = rows["WHEEL_SPEED"]
    expect = {name: (unit, signed, bits, scale) for name, unit, signed, bits, scale in speed_sigs}
    for base in ("WHEEL_SPEED", "WHEEL_ACCEL", "WHEEL_LOCK"):
        sigs, text = rows[base]
        for name, unit, signed, bits, scale in sigs:
            expect.setdefault(name, (unit, signed, bits, scale))
        names = set(re.findall(r"`(\w+)`", text))
        for w in WHEELS:
            msg = db.get_message_by_name(f"{base}_{w}")
            assert {s.name for s in msg.signals} == names, msg.name
            for n in names:
                unit, signed, bits, scale = expect[n]
                s = msg.get_signal_by_name(n)
                assert s.length == bits and s.is_signed == signed, (msg.name, n)
                assert s.scale == pytest.approx(scale), (msg.name, n)
                if unit and unit not in ("-",):
                    assert s.unit == unit, (msg.name, n)


def test_quality_and_not_available_patterns(db):
    q = db.get_message_by_name("WHEEL_SPEED_FL").get_signal_by_name("Quality")
    assert {int(k): str(v) for k, v in q.choices.items()} == {0: "Valid", 1: "Degraded", 2: "Invalid",
                                                              3: "Initialising"}
    slip = db.get_message_by_name("WHEEL_LOCK_FL").get_signal_by_name("Slip")
    assert str(slip.choices[-128]) == "NotAvailable"  # 0x80 = not available (ICD)
    ref = db.get_message_by_name("VEHICLE_REF").get_signal_by_name("RefSpeed")
    assert str(ref.choices[0xFFFF]) == "NotAvailable"


def test_classic_can_constraints(db):
    for m in db.messages:
        assert m.length == 8, m.name
        assert not m.is_extended_frame and m.frame_id <= 0x7FF, m.name
        assert not getattr(m, "is_fd", False)


def test_one_acceptance_filter_admits_exactly_the_input_range(db):
    from gateway.codec import INPUT_ID_BASE, INPUT_ID_MASK
    inputs = [m for m in db.messages if m.name.startswith(("SINCOS_", "ENC_", "VEHICLE_REF"))]
    outputs = [m for m in db.messages if m not in inputs]
    assert all(m.frame_id & INPUT_ID_MASK == INPUT_ID_BASE for m in inputs)
    assert not any(m.frame_id & INPUT_ID_MASK == INPUT_ID_BASE for m in outputs)
    # priorities on purpose: every input outranks every output; lock outranks speed outranks accel
    assert max(m.frame_id for m in inputs) < min(m.frame_id for m in outputs)
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids["WHEEL_LOCK_RR"] < ids["WHEEL_SPEED_FL"] < ids["WHEEL_ACCEL_FL"] < ids["WHEEL_DIAG_FL"]


def test_bus_load_comment_states_the_figure_and_is_under_60_percent(db):
    import gateway.codec  # noqa: F401
    text = open(gateway.codec.default_dbc_path()).read()
    m = re.search(r'CM_ "(.*?)";', text, re.S)
    assert m, "network comment missing"
    load = re.search(r"= ([\d.]+) % of 1 Mbit/s", m.group(1))
    assert load and float(load.group(1)) < 60.0
    # recompute from the cycle times in the DBC itself
    total = 0.0
    for msg in db.messages:
        if msg.cycle_time:
            total += 1000.0 / msg.cycle_time * 135
    assert total / 1e6 * 100 == pytest.approx(float(load.group(1)), abs=0.2)


def test_cycle_times_match_icd_rates(db):
    expected = {"SINCOS": 2, "ENC": 5, "WHEEL_SPEED": 10, "WHEEL_ACCEL": 10, "WHEEL_LOCK": 100,
                "WHEEL_DIAG": 100}
    for base, ms in expected.items():
        for w in WHEELS:
            assert db.get_message_by_name(f"{base}_{w}").cycle_time == ms
    assert db.get_message_by_name("VEHICLE_REF").cycle_time == 10
    assert db.get_message_by_name("GATEWAY_STATUS").cycle_time == 1000


def test_a_dbc_with_an_input_outside_the_kernel_filter_is_refused(tmp_path):
    from gateway.codec import default_dbc_path, load_dbc
    from gateway.daemon import acceptance_filters
    # the input filter, then the blocks of the gateway's own output ids (a foreign sender on them is noticed)
    assert acceptance_filters(load_dbc()) == [{"can_id": 0x080, "can_mask": 0x7F0, "extended": False},
                                              {"can_id": 0x090, "can_mask": 0x7F0, "extended": False},
                                              {"can_id": 0x0C0, "can_mask": 0x7F0, "extended": False}]
    text = Path(default_dbc_path()).read_text().replace("BO_ 132 ENC_FL", "BO_ 400 ENC_FL")
    bad = tmp_path / "moved.dbc"
    bad.write_text(text)
    with pytest.raises(ValueError, match="ENC_FL has id 0x190"):
        acceptance_filters(load_dbc(str(bad)))


def test_wheel_diag_carries_the_icd_signals_and_the_learning_state(db, icd_text):
    """The ICD's WHEEL_DIAG signals (its words: amplitude, offset and gain per channel, quadrature, residual; and
    by name ``FaultCode``, unsigned 4 bit, and ``LearnState``, unsigned 2 bit with its four values), LearnState in
    bits 62-63; FaultCode holds every code; the 64 bits do not overlap."""
    import re
    from gateway.faults import Fault
    row = next(line for line in icd_text.splitlines() if line.startswith("| `WHEEL_DIAG_<W>`"))
    for word in ("amplitude", "offset", "gain", "quadrature", "residual"):
        assert word in row
    fault_bits = int(re.search(r"`FaultCode` \(unsigned (\d+) bit", row).group(1))
    learn = re.search(r"`LearnState` \(unsigned (\d+) bit: ([^)]*)\)", row)
    learn_bits, learn_values = int(learn.group(1)), dict(re.findall(r"(\d+) (\w+)", learn.group(2)))
    want = {"Amplitude", "OffsetSin", "OffsetCos", "GainSin", "GainCos", "QuadratureError", "ResidualRms",
            "FaultCode", "LearnState"}
    for w in WHEELS:
        msg = db.get_message_by_name(f"WHEEL_DIAG_{w}")
        assert {s.name for s in msg.signals} == want
        used = set()
        for s in msg.signals:
            bits = set(range(s.start, s.start + s.length))
            assert not bits & used, (msg.name, s.name)
            used |= bits
        assert used <= set(range(64))
        fault = msg.get_signal_by_name("FaultCode")
        assert fault.maximum >= max(int(f) for f in Fault) and (1 << fault.length) - 1 >= fault.maximum
        assert (fault.length, fault.is_signed) == (fault_bits, False)
        ls = msg.get_signal_by_name("LearnState")
        assert (ls.start, ls.length, ls.is_signed) == (62, learn_bits, False)
        assert {int(k): str(v) for k, v in ls.choices.items()} == {0: "Off", 1: "Learning", 2: "Applied",
                                                                   3: "Withdrawn"}
        assert {int(k): str(v).lower() for k, v in ls.choices.items()} == {int(k): v for k, v in learn_values.items()}
        assert "withdrawn" in ls.comment.lower() and "off" in ls.comment.lower()


def test_an_old_diag_payload_decodes_as_before_with_learn_state_off(db):
    """A frame from before LearnState (FaultCode in bits 58-63, codes <= 10): same values, LearnState 0."""
    msg = db.get_message_by_name("WHEEL_DIAG_FL")
    for code in (0, 5, 10):
        raw = (code << 58) | (450 << 0) | (0x05 << 10)        # Amplitude 4.50 V, OffsetSin 10 mV
        d = msg.decode(raw.to_bytes(8, "little"), decode_choices=False)
        assert d["FaultCode"] == code and d["LearnState"] == 0
        assert d["Amplitude"] == pytest.approx(4.5) and d["OffsetSin"] == pytest.approx(0.010)


def test_gateway_status_carries_foreign_sender_and_recording_failing_in_its_64_bits(db, icd_text):
    """The ICD's GATEWAY_STATUS row (its words: uptime, per-wheel fault bits, frames received / rejected / lost,
    bus load; and by name ``ForeignSender``, 1 bit); the DBC says in its comments where the bits came from; the
    64 bits do not overlap; the gateway's copy of the DBC is the same file."""
    from gateway.codec import default_dbc_path
    row = next(line for line in icd_text.splitlines() if line.startswith("| `GATEWAY_STATUS`"))
    for word in ("uptime", "fault bits", "received", "rejected", "lost", "bus load"):
        assert word in row
    fs = re.search(r"`ForeignSender` \((\d+) bit: ([^)]*)\)", row)
    assert fs and "own output identifiers" in fs.group(2) and "another node" in fs.group(2)
    msg = db.get_message_by_name("GATEWAY_STATUS")
    want = {"Uptime", "FaultFL", "FaultFR", "FaultRL", "FaultRR", "FramesReceived", "FramesRejected",
            "FramesLost", "BusLoad", "ForeignSender", "RecordingFailing"}
    assert {s.name for s in msg.signals} == want
    used = set()
    for s in msg.signals:
        bits = set(range(s.start, s.start + s.length))
        assert not bits & used, s.name
        used |= bits
    assert used == set(range(64))
    f = msg.get_signal_by_name("ForeignSender")
    assert (f.length, f.is_signed, f.minimum, f.maximum) == (int(fs.group(1)), False, 0, 1)
    assert "another node" in f.comment and "keeps sending" in f.comment
    r = msg.get_signal_by_name("RecordingFailing")
    assert (r.length, r.is_signed) == (1, False) and "--record" in r.comment
    rx = msg.get_signal_by_name("FramesReceived")
    # why FramesReceived gave the bits: it cannot saturate with DLC 8 frames at 1 Mbit/s (at most 9009/s)
    assert rx.maximum == (1 << rx.length) - 1 >= 1e6 / 111 and "ForeignSender" in rx.comment
    assert "restart" in msg.get_signal_by_name("Uptime").comment
    assert Path(default_dbc_path()).read_bytes() == (Path(__file__).resolve().parent.parent / "gateway" / "data" /
                                                     "wheel_gateway.dbc").read_bytes()
