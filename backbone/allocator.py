"""Freed memory kept in the process (glibc): large activations reuse pages instead of faulting in new ones.

glibc serves every allocation above its mmap threshold (32 MiB at most) with freshly mapped pages and unmaps them
on ``free``, so each new tensor of that size costs one kernel page fault per 4 KiB page, zero-filled, on its first
touch. The network allocates such tensors on every call: on the CPU at 512x384 the decoders' MLP activations of a
4-pair call (75 MB), the Doppelgangers++ layers over 3,072 tokens (75-230 MB), the encoder's batch of 4 images
(37-50 MB). Measured with ``examples/benchmarks/scoring.py``'s page-fault column: one DG head call on one pair at
full width faults in 490 MiB by default and none with the settings below; on the small benchmark network at 224 the
DG heads of a ``score`` run went from 603 to 40 MiB and from 3.7-4.3 s to 3.0-3.3 s (loaded 2-core machine, CPU
share 0.33, separate runs). The settings change where memory comes from, not what is computed: outputs are
bit-identical.
"""
from __future__ import annotations

import ctypes
import logging
import os
import platform

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
"""glibc's ``mallopt`` parameters (``malloc.h``)."""
TRIM_BYTES = 1 << 30
"""Free memory at the top of the heap kept for reuse (more is given back to the system)."""
_applied = False


def keep_freed_memory() -> bool:
    """Serve large allocations from the heap and keep up to :data:`TRIM_BYTES` of freed memory (once per process).

    Does nothing (and returns False) where the C library is not glibc, or when the user set glibc's own
    ``MALLOC_MMAP_MAX_`` / ``MALLOC_TRIM_THRESHOLD_`` variables. The process's memory then stays near its peak
    until it ends, which is what a scoring or pairwise run reaches anyway.
    """
    global _applied
    if _applied:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc" or \
            {"MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"} & set(os.environ):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        _applied = bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, TRIM_BYTES))
    except (OSError, AttributeError):  # no such library or symbol: leave the allocator as it is
        return False
    log.debug("allocator: large allocations from the heap, %d MiB of freed memory kept", TRIM_BYTES >> 20)
    return _applied
