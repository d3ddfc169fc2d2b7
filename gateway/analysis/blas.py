"""One BLAS thread while ``analyze`` runs.

The analysis' linear algebra is many small products (a few thousand to 75,000 rows by 2-100 columns). numpy's
and scipy's bundled OpenBLAS split each over every core and spin-wait between them; on a machine whose other
core is busy (a fleet worker per core, a shared CI host) that costs far more than it saves: ``B.T @ B`` of
75,000 x 24 took 170 ms of CPU with two threads on this 2-core VM under load, 10 ms with one (the same
result). Dask's workers start with ``OPENBLAS_NUM_THREADS=1`` for the same reason; ``single_blas_thread``
does it for any caller, for the duration of the analysis only (the previous counts are restored).

OpenBLAS is reached through the libraries already loaded into the process (``/proc/self/maps``); without
them (another BLAS, another OS) nothing is changed.
"""
from __future__ import annotations

import contextlib
import ctypes

_NAMES = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
          ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
          ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
          ("openblas_set_num_threads", "openblas_get_num_threads"))


def _controls():
    """(set, get) of every OpenBLAS loaded into this process."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return []
    out = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _NAMES:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                out.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return out


@contextlib.contextmanager
def single_blas_thread():
    """Run the block with one BLAS thread, then restore the previous thread counts."""
    import numpy  # noqa: F401  (numpy's and scipy's BLAS loaded, so that both are found)
    import scipy.linalg  # noqa: F401
    saved = []
    for set_n, get_n in _controls():
        try:
            n = int(get_n())
            set_n(1)
            saved.append((set_n, n))
        except Exception:       # an unexpected library: leave it as it is
            continue
    try:
        yield
    finally:
        for set_n, n in saved:
            try:
                set_n(n)
            except Exception:
                pass
