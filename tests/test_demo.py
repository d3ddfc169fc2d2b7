"""``can-gateway demo`` as a newcomer sees it: numbers from the first table on, each output beside the
truth at its own instant, the last table once, and no sensor frame left unread."""
import re
import time

from click.testing import CliRunner

from gateway.cli import main
from gateway.engine.api import Engine
from gateway.sim import make_scenario

ROW = re.compile(r"^(FL|FR|RL|RR)\s+(\S+) \(\s*(\S+)\)\s+(\S+) \(\s*(\S+)\)\s+(\S+)")


def tables(text):
    """Each printed table as {wheel: (speed, truth, accel, truth_accel, quality)}."""
    out = []
    for block in text.split("\nt = ")[1:]:
        rows = {}
        for line in block.splitlines():
            m = ROW.match(line)
            if m:
                rows[m.group(1)] = tuple(float(x) for x in m.group(2, 3, 4, 5)) + (m.group(6),)
        out.append(rows)
    return out


def test_a_slow_first_compile_still_gives_numbers_in_the_first_table(tmp_path, monkeypatch):
    """The engine is prepared before the ECUs start: a first run's compile (here a warm-up made 3 s slower)
    leaves no frame queued unread, so the first table already shows speeds, and they match the truth at
    the instant each output was made (pairing by the monitor's clock put them beside a later truth)."""
    warm_up = Engine.warm_up

    def slow(self):
        time.sleep(3.0)
        return warm_up(self)

    monkeypatch.setattr(Engine, "warm_up", slow)
    r = CliRunner().invoke(main, ["demo", "--duration", "2", "--out", str(tmp_path / "demo.log")])
    assert r.exit_code == 0, r.output
    assert "engine ready in" in r.output
    got = tables(r.output)
    assert len(got) >= 2
    close, valid = 0, 0
    for i, rows in enumerate(got):
        assert set(rows) == {"FL", "FR", "RL", "RR"}
        for w, (speed, truth, _accel, accel_truth, q) in rows.items():
            if i == 0:      # the first table: every wheel with a usable speed
                assert speed == speed and q in ("0", "1"), (w, rows)
            if q != "0":
                continue
            valid += 1
            # the speed's declared 5 ms delay (and one 2.5 ms frame) at the truth's deceleration
            lag = 0.0075 * abs(accel_truth)
            close += abs(speed - truth) < max(0.5, 0.02 * abs(truth)) + lag
    # a loaded machine can delay the gateway itself for a moment (that table is then late, honestly); a
    # systematic mispairing (the monitor's clock: 0.1-0.6 s late in every table) fails this
    assert valid and close >= 0.8 * valid, (close, valid, got)
    # the final table is printed once, at the scenario's end, with the values before the sensors stopped
    assert r.output.count("t =  2.00 s") == 1
    m = re.search(r"gateway: (\d+) frames in", r.output)
    sc_frames = re.search(r"(\d+) sensor frames", r.output)
    assert m and sc_frames and m.group(1) == sc_frames.group(1)
    assert make_scenario("lock", 2.0).duration == 2.0
