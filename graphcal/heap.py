"""glibc's malloc, tuned where graphcal measured that it matters; nothing happens elsewhere.

Three uses: the association's threads share one arena (graphcal.adjustment), a Dask worker reuses
freed arrays up to 32 MB (graphcal.tiles), and the recording hands the heap's free memory back
before rerun's runtime starts (graphcal.recording). Each caller says what it measured.
"""

from __future__ import annotations

import ctypes

M_MMAP_THRESHOLD = -3  # glibc's malloc.h
M_ARENA_MAX = -8


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc
        return None


def mallopt(param: int, value: int) -> None:
    """glibc's mallopt(param, value)."""
    libc = _libc()
    if libc is not None and hasattr(libc, "mallopt"):
        libc.mallopt(param, value)


def trim() -> None:
    """Hand the heap's free memory back to the system (glibc's malloc_trim)."""
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)
