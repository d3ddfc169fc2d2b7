import os
from pathlib import Path

import pytest
from hypothesis import settings

# No per-example deadline: the first example of a test may compile (or load) the engine's kernels, and a
# loaded CI machine makes any wall-clock bound a coin toss; speed is measured by benchmarks/, not here.
settings.register_profile("gateway", deadline=None)
settings.load_profile("gateway")

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ.get("GATEWAY_SHARED", ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def db():
    from gateway.codec import load_dbc
    return load_dbc()


@pytest.fixture(scope="session")
def icd_text():
    p = SHARED / "ICD.md"
    if not p.exists():
        pytest.skip(f"ICD not found at {p} (set GATEWAY_SHARED)")
    return p.read_text()
