"""The one decorator every engine kernel uses: numba's njit with an on-disk cache.

``cache=True`` keeps the machine code across starts (numba's cache directory, or NUMBA_CACHE_DIR);
``NUMBA_DISABLE_JIT=1`` runs the very same source as plain Python (coverage, and to check the compiled
code against the interpreted one)."""
import numba

njit = numba.njit(cache=True, nogil=True)
