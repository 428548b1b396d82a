"""Keep glibc from returning freed heap memory to the OS after every numpy temporary.

Vectorized numpy code allocates and frees many arrays of 100 KB - 10 MB. With glibc's
defaults the heap top is trimmed (and large blocks are mmapped) on free, so the next
allocation page-faults fresh zero pages; on virtual machines a page fault is expensive and
this alone made the correction-layer kernels 3-7x slower (measured: Rodrigues on 30k
rotations 130 ns -> 19 ns per rotation). Raising the trim / mmap thresholds keeps the pages
mapped for reuse. Process-wide, applied once, opt out with ``LIPLAB_MALLOC_TUNING=0``;
a no-op off glibc.
"""

from __future__ import annotations

import os

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_done = False


def tune_malloc() -> bool:
    """Apply the thresholds once; returns True if glibc accepted them."""
    global _done
    if _done:
        return True
    _done = True
    if os.environ.get("LIPLAB_MALLOC_TUNING", "1") in ("0", "false", "no"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = True
    # Blocks up to 32 MB come from the heap (reused); trimming only when 512 MB are free at the top.
    ok &= bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20))  # glibc maximum on 64-bit
    ok &= bool(mallopt(_M_TRIM_THRESHOLD, 512 << 20))
    ok &= bool(mallopt(_M_TOP_PAD, 16 << 20))
    return ok
