"""Process-level tuning of glibc's allocator for the policy's short-lived tensors."""

from __future__ import annotations

import ctypes
import ctypes.util

M_TOP_PAD = -2  # glibc mallopt parameter
TOP_PAD_BYTES = 64 << 20


def keep_heap_pages() -> bool:
    """Ask glibc to keep 64 MiB of slack at the top of the heap.

    Sampling allocates and frees tensors of a few hundred KB per operation; with glibc's
    defaults the heap top is trimmed after each free and the next allocation faults in fresh
    zeroed pages, which made 480-row policy calls about 1.8x slower (BENCHMARKS.md). Called
    by the command-line entry points only, never on import. Returns False where the C library
    has no `mallopt` (not glibc).
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_TOP_PAD, TOP_PAD_BYTES))
