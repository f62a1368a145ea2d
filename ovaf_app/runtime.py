"""Process-level tuning for CPU training: keep freed tensor memory in the heap between steps.

A training step allocates and frees the same few dozen MB of activations every time. glibc returns large
freed blocks to the OS (mmap'd blocks, and a trimmed heap top), so the next step page-faults all of it in
again: hundreds of faults a step, ~1.5 ms of a ~37 ms step on a 2-core VM. Raising the mmap and trim
thresholds keeps that memory mapped; at most `trim_mb` of free heap is kept beyond what was used.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h
_DONE: dict[str, bool] = {}


def keep_freed_memory(mmap_mb: int = 64, trim_mb: int = 256) -> bool:
    """Apply the allocator settings once per process (glibc Linux only); True if they are in effect."""
    if "ok" in _DONE:
        return _DONE["ok"]
    ok = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = getattr(libc, "mallopt", None)
            if mallopt is not None:
                ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_mb) << 20)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                          int(trim_mb) << 20))
        except OSError:  # another libc (musl): leave the defaults
            ok = False
    _DONE["ok"] = ok
    return ok
