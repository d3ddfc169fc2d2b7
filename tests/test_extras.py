"""The vehicle computer installs the daemon only: Dask, pyarrow and matplotlib are extras ([fleet], [report]),
the daemon's modules never import them, and a command that needs a missing extra says so in one line naming
it (exit 2) before any work."""
import subprocess
import sys
import tomllib
from pathlib import Path

from click.testing import CliRunner

import gateway.extras as extras
from gateway.cli import main

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("dask", "distributed", "pyarrow", "matplotlib", "bokeh")


def test_core_dependencies_leave_the_fleet_and_the_plots_to_extras():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = " ".join(project["dependencies"])
    assert not [h for h in HEAVY if h in core], core
    opt = project["optional-dependencies"]
    assert any(d.startswith("matplotlib") for d in opt["report"])
    assert any(d.startswith("dask[distributed") for d in opt["fleet"]) and any(d.startswith("pyarrow") for d in opt["fleet"])
    assert "report,fleet" in (ROOT / "scripts" / "bootstrap").read_text()


def test_the_daemon_path_runs_without_the_extras():
    """With every extra's module made unimportable (a daemon-only install), the daemon's modules import and
    the engine replays a log. (With pyarrow installed, python-can's mf4 reader imports it through pandas:
    the check is that nothing needs it, not that nothing touches it.)"""
    code = f"""
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {HEAVY!r}:
            raise ImportError('not installed: ' + name)
sys.meta_path.insert(0, Block())
import gateway.cli, gateway.cli.run, gateway.cli.replay, gateway.cli.demo, gateway.cli.compile
import gateway.daemon, gateway.replay, gateway.engine.api
from click.testing import CliRunner
from gateway.cli import main
r = CliRunner().invoke(main, ['simulate', '--scenario', 'constant', '--duration', '0.3', '--out', sys.argv[1] + '/s.log'])
assert r.exit_code == 0, r.output
r = CliRunner().invoke(main, ['replay', sys.argv[1] + '/s.log', '--out', sys.argv[1] + '/o.log'])
assert r.exit_code == 0, r.output
print('ok', [m for m in sys.modules if m.split('.')[0] in {HEAVY!r}])
"""
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "-c", code, d], capture_output=True, text=True)
    assert p.returncode == 0 and p.stdout.strip() == "ok []", p.stdout + p.stderr[-2000:]


def _without(monkeypatch, *modules):
    real = extras.find_spec
    monkeypatch.setattr(extras, "find_spec", lambda name: None if name in modules else real(name))


def test_analyze_without_matplotlib_names_the_report_extra(monkeypatch, tmp_path):
    _without(monkeypatch, "matplotlib")
    log = tmp_path / "x.log"
    log.write_text("(1.000000) can0 080#0011223344556677\n")
    r = CliRunner().invoke(main, ["analyze", str(log), "--report", str(tmp_path / "r")])
    assert r.exit_code == 2, r.output
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert len(lines) == 1 and "[report]" in lines[0] and "--no-plots" in lines[0], r.output
    assert not (tmp_path / "r").exists()


def test_fleet_without_dask_names_the_fleet_extra(monkeypatch, tmp_path):
    _without(monkeypatch, "distributed")
    for cmd in (["fleet", "analyze", "--no-plots"], ["fleet", "replay"]):
        r = CliRunner().invoke(main, [*cmd, str(tmp_path / "nothing.log"), "--out", str(tmp_path / "o")])
        assert r.exit_code == 2, r.output
        lines = [x for x in r.output.splitlines() if x.strip()]
        assert len(lines) == 1 and "[fleet]" in lines[0] and "distributed" in lines[0], r.output
