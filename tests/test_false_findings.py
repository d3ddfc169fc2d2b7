"""No false findings on clean simulated logs (benchmarks/false_findings.py at test size).

Eight clean logs across the benchmark's motions and sensor sets (``quick_corpus``): every section of the
analysis must end in "Nothing left to explain" or name what remains as wheel motion, with no effect added.
A failure lists each section with a finding: log, section, effects and the analysis' own text.
"""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import false_findings as bench  # noqa: E402

CASES = bench.quick_corpus()


@pytest.mark.parametrize("case", CASES, ids=[c.label for c in CASES])
def test_clean_log_has_no_finding(case):
    record = bench.analyse_case(case)
    assert record["sections"] or record["error"], f"the analysis of {case.label} gave no section at all"
    found = bench.false_findings([record])
    assert not found, f"{len(found)} false finding(s) on the clean log {case.label}:\n" + "\n".join(
        f"  {f['section']}: effects {f['effects'] or 'none'}; {f['text']}" for f in found)


def test_corpus_spans_motions_and_sensor_sets():
    assert len(CASES) <= 8
    assert len({c.motion for c in CASES}) == len(CASES)
    assert {c.sensors for c in CASES} == set(bench.SENSOR_SETS)
    assert all(c.motion in bench.MOTIONS and c.sensors in bench.MOTIONS[c.motion].sensor_sets for c in CASES)
