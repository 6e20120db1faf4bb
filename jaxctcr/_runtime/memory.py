"""Memory the process no longer uses, handed back to the system between the stages of a long run.

A tiled map's sweep frees each tile's working arrays, but glibc's allocator keeps the freed heap
for the process: the resident size after the sweep stays near its peak, and the final assembly of
the map comes on top of it. :func:`release_freed_memory` runs the garbage collector and then
glibc's ``malloc_trim(0)``, which returns the free pages at the heap's top and inside it. Where
the C library is not glibc (macOS, musl) it only collects: nothing else is changed or promised.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys

_TRIM = None


def _malloc_trim():
    global _TRIM
    if _TRIM is None:
        _TRIM = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                _TRIM = libc.malloc_trim
                _TRIM.argtypes, _TRIM.restype = [ctypes.c_size_t], ctypes.c_int
            except (OSError, AttributeError):    # not glibc: no malloc_trim
                _TRIM = False
    return _TRIM


def release_freed_memory() -> bool:
    """Collect garbage and return the freed heap to the system; True where the allocator could
    (glibc), False where only the collector ran."""
    gc.collect()
    trim = _malloc_trim()
    if not trim:
        return False
    trim(0)
    return True

