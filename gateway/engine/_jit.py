"""The decorators every engine kernel uses: numba's njit with an on-disk cache.

``cache=True`` keeps the machine code across starts; ``NUMBA_DISABLE_JIT=1`` runs the very same source as
plain Python (coverage, and to check the compiled code against the interpreted one).

The cache lives in one directory per version of the compiled code's source (a hash of the modules that
define kernels or the constants they use: ``KERNEL_SOURCES``),
under ``NUMBA_CACHE_DIR`` when set (the systemd unit's CacheDirectory), else ``$XDG_CACHE_HOME/can-gateway``
or ``~/.cache/can-gateway``. Numba checks only the file that defines a function, so a kernel whose callee
in another file changed would otherwise run stale machine code.
"""
import hashlib
import os
from pathlib import Path

import numba

_PACKAGE = Path(__file__).resolve().parent.parent


#: the modules whose source the machine code depends on (kernels, and the constants they read)
KERNEL_SOURCES = ("engine/*.py", "estimators/*.py", "calibration.py", "sincos_model.py", "faults.py", "codec.py")


def source_stamp() -> str:
    """A short hash of the kernels' source: a new one after any edit of it or an install of another version."""
    h = hashlib.sha1()
    for p in sorted(q for pattern in KERNEL_SOURCES for q in _PACKAGE.glob(pattern)):
        h.update(str(p.relative_to(_PACKAGE)).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "can-gateway")
    return Path(base) / f"numba-{source_stamp()}"


if not getattr(numba.config, "_gateway_cache_set", False):
    numba.config.CACHE_DIR = str(cache_dir())
    numba.config._gateway_cache_set = True

njit = numba.njit(cache=True, nogil=True)

#: kernels that allocate no array (the per-frame path): numba's ``_nrt=False`` drops the reference
#: counting of their array arguments and views, an atomic call each, which cost most of a call's time
#: (benchmarks/engine_codec.py, CPU time in a njit loop: decode_frame 220-260 -> 33-84 ns, encode_speed 460 -> 40 ns)
njit_noalloc = numba.njit(cache=True, nogil=True, _nrt=False)
#: their helpers, inlined into the caller at numba's IR level (no call, no argument passing)
njit_noalloc_inline = numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
