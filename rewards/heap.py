"""Keep freed heap memory in the process for reuse (glibc ``mallopt``), for the fast scorer path.

A fast chunk of 4096 candidates allocates ~100 MB of short-lived tensors. With glibc's default
(dynamic) thresholds the heap top is returned to the OS after each chunk and faulted back in, page
by page, by the next one: at G = 4096 that was ~77k minor page faults and ~16 % of the call's CPU
time (kernel time). Raising the trim threshold keeps up to ``trim_bytes`` of freed heap for
reuse; the mmap threshold is pinned at 32 MB (glibc's largest dynamic value), since setting either
threshold turns glibc's dynamic adjustment off. Process-wide and one-way (there is no call that
restores the dynamic thresholds), hence opt-out through ``FAST["keep_heap"]``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 32 << 20
"""Bytes: allocations at least this large still get their own mapping (glibc's dynamic maximum)."""
_done: set[int] = set()


def keep_freed_heap(trim_bytes: int) -> bool:
    """Set glibc's trim threshold to ``trim_bytes`` and the mmap threshold to :data:`MMAP_THRESHOLD`,
    once per process and value. Returns whether the settings took (False off glibc)."""
    if trim_bytes in _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
            libc.mallopt(M_TRIM_THRESHOLD, int(trim_bytes))
        )
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    if ok:
        _done.add(trim_bytes)
    return ok
