"""The README's commands as a newcomer types them.

They work in a root shell (Debian's root has no sudo) as well as for a user, and the files they write
are in .gitignore, so following the README leaves a clean tree. Read without git (a fresh machine may
not have it): the README's `--out/--stats/--json/--report/--record PATH` arguments, against the
root-anchored names and directories that .gitignore lists.
"""

import re
from fnmatch import fnmatch
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# figures the docs quote are regenerated into docs/ on purpose and committed
COMMITTED_OUTPUTS = ("docs/",)


def readme_outputs() -> set[str]:
    text = (ROOT / "README.md").read_text()
    paths = set(re.findall(r"--(?:out|stats|json|report|record)[ =]([^\s`'\")]+)", text))
    paths.add("demo.log")  # scripts/demo's default --out, named in the README's set-up
    placeholder = re.compile(r"^[A-Z_]+$")  # `--stats FILE` in prose
    return {p for p in paths if not p.startswith(("/", "../", *COMMITTED_OUTPUTS)) and "%" not in p
            and not placeholder.match(p)}


def ignored(path: str, patterns: list[str]) -> bool:
    """`path` (relative to the repo) or one of its parent directories matches a .gitignore pattern."""
    parts = path.split("/")
    for i in range(1, len(parts) + 1):
        prefix, is_dir = "/".join(parts[:i]), i < len(parts)
        for pattern in patterns:
            if pattern.endswith("/") and not is_dir:
                continue
            core = pattern.rstrip("/")
            target = prefix if core.startswith("/") or "/" in core else parts[i - 1]
            if fnmatch(target, core.lstrip("/")):
                return True
    return False


def gitignore_patterns() -> list[str]:
    lines = (ROOT / ".gitignore").read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.startswith(("#", "!"))]


def test_readme_finds_the_outputs_it_writes():
    assert {"abs.log", "abs_out.log", "counters.json", "fixed.log", "demo.log"} <= readme_outputs()
    assert any(p.startswith("out/") for p in readme_outputs())


def test_every_file_the_readme_writes_is_ignored():
    patterns = gitignore_patterns()
    assert [p for p in sorted(readme_outputs()) if not ignored(p, patterns)] == []


def test_ignored_reads_gitignore_as_git_does():
    patterns = ["/out/", "*.pyc", "/demo.log"]
    assert ignored("out/abs/report.md", patterns) and ignored("gateway/x.pyc", patterns)
    assert ignored("demo.log", patterns) and not ignored("tests/demo.log", patterns)
    assert not ignored("out", patterns)  # a file named out is not the directory out/
    assert not ignored("abs.log", patterns)


def readme_command_lines() -> list[str]:
    """The lines of the README's shell blocks (fences without a language or sh/bash/console; a ```toml block's
    closing fence must not open a shell block)."""
    lines, lang = [], None
    for line in (ROOT / "README.md").read_text().splitlines():
        if line.startswith("```"):
            lang = line[3:].strip() if lang is None else None
        elif lang in ("", "sh", "bash", "console") and line.strip():
            lines.append(line.strip())
    return lines


def test_readme_commands_work_as_root_and_as_user():
    """No literal sudo (a root shell on Debian has none): root commands use $SUDO, defined before its first use."""
    lines = readme_command_lines()
    assert [ln for ln in lines if re.search(r"(^|[;&|]\s*)sudo\s", ln)] == []
    uses = [i for i, ln in enumerate(lines) if "$SUDO" in ln]
    definition = [i for i, ln in enumerate(lines) if ln.startswith("SUDO=")]
    assert uses and definition and definition[0] < uses[0]
    assert any("modprobe vcan" in lines[i] for i in uses) and any("systemctl enable" in lines[i] for i in uses)
