"""The one reader of the project's TOML files (configuration, calibration, the analysis' signal map)."""
from __future__ import annotations

import tomllib
from pathlib import Path


def read_toml(path, what: str, error: type[Exception]) -> dict:
    """The TOML file at ``path`` as a dict. A file that cannot be read, is not UTF-8 text or is not valid TOML
    raises ``error`` with one line naming it: ``"<what> <path>: ..."``."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise error(f"{what} {p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise error(f"{what} {p}: not UTF-8 text; expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{what} {p}: not valid TOML: {exc}") from None
