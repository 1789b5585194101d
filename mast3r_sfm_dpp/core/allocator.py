"""The C allocator's handling of large blocks, set for a process that runs the network (glibc only).

glibc serves every block above 32 MiB with a fresh ``mmap`` and unmaps it on ``free``. A batched forward pass
allocates many such temporaries (attention, MLP activations of several pairs at 512x384), so every call
makes the kernel map and zero-fill them again, page by page: 18.4 GiB of fresh pages per ``score_pairs`` call on
4 pairs at 512x384 (``examples/benchmarks/allocator.py``, one thread). Served from the heap and never trimmed, the
next call reuses them: no fresh pages, 13 % less CPU time, identical scores. The price: the process keeps its peak
resident memory until it exits (there 4.5 -> 5.0 GiB).

The command-line entry point applies :func:`keep_freed_memory` to its own process; library callers may do the
same, or set ``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=<bytes>`` for the process.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1
"""``mallopt`` parameter: free memory at the top of the heap above this size is given back to the system."""
M_MMAP_MAX = -4
"""``mallopt`` parameter: how many blocks may be served by ``mmap`` at once (0: none)."""
NEVER_TRIM = -1
"""The trim threshold that disables trimming (mallopt(3)); the largest positive one, 2 GiB (an int), would give back
every freed heap top above it, and a pass whose temporaries exceed 2 GiB would fault them afresh again."""


def keep_freed_memory() -> bool:
    """Serve large blocks from the heap and keep freed memory for reuse (module docstring); whether it was set.

    Nothing is changed where the C library is not glibc, or where the user set malloc tunables of their own
    (``glibc.malloc`` in ``GLIBC_TUNABLES``). A process-wide setting: call it from a process's entry point."""
    if "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        log.debug("malloc tunables set by the user (GLIBC_TUNABLES): left as they are")
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # mallopt exists elsewhere (musl) with other semantics
        return False
    ok = mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, NEVER_TRIM) == 1
    log.debug("allocator: large blocks from the heap, freed memory kept: %s", ok)
    return ok
