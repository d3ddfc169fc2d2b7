"""The optional parts of the install (pyproject's extras), checked before a command needs them.

The daemon (``run``, ``replay``, ``demo``, ``compile``) needs only the core dependencies; ``fleet`` needs
Dask and pyarrow, the report plots of ``analyze`` and ``fleet analyze`` need matplotlib. A command that
needs what is not installed says so in one line naming the extra, before any work."""
from __future__ import annotations

from importlib.util import find_spec

#: extra -> (the modules it brings, what they are for)
EXTRAS = {
    "fleet": (("distributed", "pyarrow"), "Dask and pyarrow"),
    "report": (("matplotlib",), "matplotlib, for the report's plots"),
}


def missing(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported here (found without importing them)."""
    mods, _ = EXTRAS[extra]
    out = []
    for m in mods:
        try:
            if find_spec(m) is None:
                out.append(m)
        except (ImportError, ValueError):
            out.append(m)
    return out


def require(extra: str, command: str, alternative: str = "") -> None:
    """Raise ``MissingExtra`` (one line: the command, the extra, how to install it) when ``extra`` is
    incomplete here."""
    gone = missing(extra)
    if gone:
        _, what = EXTRAS[extra]
        raise MissingExtra(f"{command} needs the [{extra}] extra ({what}; {', '.join(gone)} not installed): "
                           f"pip install 'can-gateway[{extra}]'" + (f", or {alternative}" if alternative else ""))


class MissingExtra(RuntimeError):
    pass
