"""Process-level tuning for training loops: allocator thresholds and a frozen garbage collector.

A training step allocates and frees the same few dozen MB of activations every time. glibc returns large
freed blocks to the OS (mmap'd blocks, and a trimmed heap top), so the next step page-faults all of it in
again, hundreds of faults a step. Raising the mmap and trim
thresholds keeps that memory mapped; at most `trim_mb` of free heap is kept beyond what was used.

Python's cyclic garbage collector runs every few hundred allocations of tracked objects, and a full
collection walks every object in the process (hundreds of thousands after importing torch, open3d and the
app), and autograd's per-step objects trigger such walks. `frozen_gc()` moves the objects that exist
before the loop out of the collector's view for its duration (they are the long-lived ones: modules,
tensors, the model) and puts them back after.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import sys
from typing import Iterator

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc malloc.h
_DONE: dict[str, bool] = {}


def keep_freed_memory(mmap_mb: int = 64, trim_mb: int = 64) -> bool:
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


@contextlib.contextmanager
def frozen_gc() -> Iterator[None]:
    """Objects alive at entry are left out of garbage collections inside the block (not nestable)."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
