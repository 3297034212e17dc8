"""Keep freed buffers in the process heap so hot loops do not page-fault on every allocation.

glibc serves blocks above M_MMAP_THRESHOLD (128 KiB at start) with fresh mmap pages and
returns them on free; a 128 x 128 x 3 float32 temporary is 192 KiB, so every op of the
L-BFGS objective paid first-touch page faults (measured here: MFT forward 1.36 ms -> 0.52 ms
with the thresholds raised).  PyTorch's CPU tuning guide recommends the same (or jemalloc).
Does nothing where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_done = False


def keep_freed_memory(mmap_threshold: int = 256 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Raise glibc's mmap and trim thresholds once per process; True if applied."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        mallopt = libc.mallopt if libc is not None else None
    except (OSError, AttributeError):
        return False
    if mallopt is None:
        return False
    ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    _done = ok
    return ok
