"""What ``analyze`` says: the summary leads with the metric that applies, a locked wheel is no tyre radius,
the selection rounds only with -v, plots without console warnings, empty panels or hidden lines, and
``replay --calibration`` says what it applied and what it ignored."""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from gateway.analysis import analyze
from gateway.analysis import report as report_mod
from gateway.analysis.report import _f
from gateway.calibration import load_calibration
from gateway.cli import main
from gateway.config import build_config
from gateway.sim import generate_frames, make_scenario, write_log
from gateway.sim.ecu import sensors_for


def sim_log(tmp_path, scenario, wheels=("FL",), duration=None, seed=1, effects=None):
    cfg = build_config(None, wheels)
    p = tmp_path / f"{scenario}.log"
    write_log(p, generate_frames(make_scenario(scenario, duration), sensors_for(cfg, effects or {}), seed=seed))
    return p


def _row(md, w, sensor):
    return next(line for line in md.splitlines() if line.startswith(f"| {w} | {sensor} |"))


def test_motion_limited_summary_leads_with_the_metric_that_applies(tmp_path):
    res = analyze(sim_log(tmp_path, "abs", duration=2.0), tmp_path / "rep", plots=False)
    e = res["wheels"]["FL"]["sincos"]
    assert e["fit_mode"] == "radius"          # the ABS log is motion-limited
    md = (tmp_path / "rep" / "report.md").read_text()
    row = _row(md, "FL", "sincos")
    key = "speed_rms_vs_tonewheel"
    assert f"`{key}`" in row and _f(e["error_before"][key]) in row
    assert _f(e["error_before"]["speed_rms"]) not in row      # not the figure against the one-period reference
    summary = md[md.index("## Summary"):md.index("## Method")]
    assert "Motion-limited (FL sincos" in summary
    # a wheel that is not motion-limited keeps speed_rms
    assert "`speed_rms`" in _row(md, "FL", "encoder")


def test_locked_wheel_is_left_out_of_the_rolling_radius(tmp_path):
    res = analyze(sim_log(tmp_path, "lock", wheels=("FL", "FR", "RL", "RR")), tmp_path / "rep", plots=False)
    for kind, v in res["vehicle"].items():
        g = v["gross_slip"]
        assert "FL" in g["wheels"] and g["excluded_s"] > 0.1, (kind, g)
    cal = load_calibration(tmp_path / "rep" / "calibration.toml")
    for w, c in cal.items():
        assert abs(c.radius_scale - 1.0) < 0.08, (w, c.radius_scale)      # never a locked wheel's -49 %
    assert "**Not rolling**" in (tmp_path / "rep" / "report.md").read_text()


def test_selection_rounds_only_with_verbose(tmp_path):
    log = sim_log(tmp_path, "constant", duration=2.0)
    runner = CliRunner()
    quiet = runner.invoke(main, ["analyze", str(log), "--report", str(tmp_path / "a"), "--no-plots"])
    assert quiet.exit_code == 0, quiet.output
    assert "round 1" not in quiet.stderr and "FL sincos: selecting effects" in quiet.stderr
    loud = runner.invoke(main, ["analyze", str(log), "--report", str(tmp_path / "b"), "--no-plots", "-v"])
    assert loud.exit_code == 0, loud.output
    assert "round 1 sincos_offset" in loud.stderr


def test_replay_says_which_calibration_entries_it_applied_and_ignored(tmp_path):
    cal = tmp_path / "cal.toml"
    cal.write_text("version = 1\n[wheels.FL]\nradius_scale = 0.51\n[wheels.FL.sincos]\noffset_sin = 0.01\n"
                   "[vehicle]\nwheel_speed_vs_ref_delay = 0.1\n")
    log = sim_log(tmp_path, "constant", duration=0.5)
    r = CliRunner().invoke(main, ["replay", str(log), "--out", str(tmp_path / "o.log"), "--wheel", "FL",
                                  "--calibration", str(cal)])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.stderr.splitlines() if x.startswith("calibration "))
    applied, ignored = line.split("; ignored")
    assert "FL sincos" in applied and "radius_scale" not in applied
    assert "FL radius_scale" in ignored and "vehicle.wheel_speed_vs_ref_delay" in ignored


def test_plots_warn_nothing_and_hide_nothing(tmp_path, monkeypatch):
    figs = []
    plt = report_mod._plt()
    monkeypatch.setattr(plt, "close", lambda fig: figs.append(fig))
    log = sim_log(tmp_path, "lock", wheels=("FR",))
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)      # e.g. a legend without artists
        res = analyze(log, tmp_path / "rep", plots=True)
    bare = [report_mod.SENSOR_TITLE[k] for k in ("sincos", "encoder") if not res["wheels"]["FR"][k]["effects"]]
    assert bare
    for fig in figs:
        fig.canvas.draw()
        title = fig.get_suptitle()
        for ax in fig.axes:
            # no empty panel: every axis shows data or says why it has none
            assert ax.lines or ax.texts or ax.collections, title
            for axis in (ax.xaxis, ax.yaxis):
                # an additive offset ('+6e1' in the corner); a x1e-5 multiplier is fine
                assert getattr(axis.get_major_formatter(), "offset", 0) == 0, title
            labels = ax.get_legend_handles_labels()[1]
            if any(f"FR {b}:" in title for b in bare):
                # nothing added: the nominal is the only line, not hidden under an identical "calibrated" one
                assert labels and not any("calibrated" in x or "with selected" in x for x in labels), title
            for line in ax.lines:
                y = np.asarray(line.get_ydata(), float)
                if line.get_linestyle() in ("-", "--") and len(y) > 1:
                    assert np.isfinite(y).all()        # no gaps in a drawn line
        # no panel drawn over another
        boxes = [ax.get_window_extent() for ax in fig.axes]
        for i, a in enumerate(boxes):
            for b in boxes[i + 1:]:
                assert min(a.x1, b.x1) - max(a.x0, b.x0) <= 1 or min(a.y1, b.y1) - max(a.y0, b.y0) <= 1, title
        # no label outside the figure
        r = fig.canvas.get_renderer()
        W, H = fig.bbox.width, fig.bbox.height
        for ax in fig.axes:
            for lab in (ax.xaxis.label, ax.yaxis.label):
                bb = lab.get_window_extent(r)
                assert bb.x0 >= -1 and bb.y0 >= -1 and bb.x1 <= W + 1 and bb.y1 <= H + 1, lab.get_text()
    plt.close("all")


def test_doc_quotes_the_disagreement_frames_in_the_form_the_benchmark_prints():
    root = Path(__file__).resolve().parent.parent
    doc = (root / "docs" / "analysis.md").read_text()
    bench = (root / "benchmarks" / "analysis_braking.py").read_text()
    assert "43 of 181" not in doc
    quoted = re.findall(r"row `latency8ms`: `(fault-9 DIAG frames \d+ -> \d+)`", doc)
    assert quoted, "the latency8ms disagreement figure must be quoted as the benchmark prints it"
    assert "fault-9 DIAG frames " in bench and "benchmarks/analysis_braking.py" in doc
