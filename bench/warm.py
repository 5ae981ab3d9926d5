"""Warm this machine's memory before timing anything.

On this VM the host backs guest pages lazily: the first touch of memory that
the guest has never used costs up to 8 s per GB (measured: 8.5 s for a fresh
1 GB array, then 0.2 s for the next one). A benchmark round that reaches a
new memory peak pays that on whichever stage allocates first, which is noise,
not the code's cost. Touching (and releasing) most of the free memory once at
the start moves that part of it out of every timing. (It is not all of it:
with the warm-up, 1e6-face rounds still varied by 2x from run to run.)
"""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["warm_memory"]


def warm_memory(max_gb: float = 12.0, share: float = 0.6) -> float:
    """Touch up to ``max_gb`` GB (at most ``share`` of the free memory) once.

    Returns the seconds it took. All of it is held at once (chunks freed one by
    one would reuse the same pages) and released before returning.
    """
    try:
        free = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):  # not Linux: nothing to do
        return 0.0
    total = int(min(max_gb * 2**30, share * free))
    chunk = 2**28
    start = time.perf_counter()
    held = []
    for _ in range(total // chunk):
        block = np.empty(chunk, dtype=np.uint8)
        block[::4096] = 1  # one write per page
        held.append(block)
    del held
    return time.perf_counter() - start
