"""Keep the arrays of every frame in the heap instead of mapping fresh pages for each.

Every depth frame makes a few dozen numpy arrays of 50-400 KiB that live for one frame. glibc's malloc
serves blocks over its mmap threshold (128 KiB at start) with fresh mappings and gives the top of the
heap back to the system when more than its trim threshold (128 KiB) is free: each frame's arrays then
land on new pages, and the page faults that zero them cost more than the arithmetic (the flying-pixel
filter of a 256 x 212 frame: 0.66 ms with the defaults, 0.14 ms with the heap kept). Raising both
thresholds, as the MALLOC_MMAP_THRESHOLD_ and MALLOC_TRIM_THRESHOLD_ environment variables would, keeps
those blocks in the heap for reuse; the process holds on to at most the trim threshold of free memory.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
"""mallopt(3) parameter numbers (glibc's malloc.h)."""

MMAP_THRESHOLD = 32 << 20
"""Blocks up to this size (bytes) come from the heap: every per-frame array and then some."""

TRIM_THRESHOLD = 64 << 20
"""Free memory at the top of the heap up to this size (bytes) is kept for the next frame's arrays."""


def keep_arrays_in_heap() -> bool:
    """Set glibc's mmap and trim thresholds for this process (and the processes it forks); False where
    there is no glibc (another libc or operating system), where nothing changes."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
