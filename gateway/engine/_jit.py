"""The one decorator every engine kernel uses: numba's njit with an on-disk cache.

``cache=True`` keeps the machine code across starts (numba's cache directory, or NUMBA_CACHE_DIR);
``NUMBA_DISABLE_JIT=1`` runs the very same source as plain Python (coverage, and to check the compiled
code against the interpreted one)."""
import numba

njit = numba.njit(cache=True, nogil=True)

#: kernels that allocate no array (the decode and encode stages): numba's ``_nrt=False`` drops the reference
#: counting of their array arguments and views, an atomic call each, which cost most of a call's time
#: (benchmarks/engine_codec.py, CPU time in a njit loop: decode_frame 220-260 -> 33-84 ns, encode_speed 460 -> 40 ns)
njit_noalloc = numba.njit(cache=True, nogil=True, _nrt=False)
#: their helpers, inlined into the caller at numba's IR level (no call, no argument passing)
njit_noalloc_inline = numba.njit(cache=True, nogil=True, _nrt=False, inline="always")
