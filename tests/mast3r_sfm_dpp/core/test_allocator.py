"""The allocator setting for network processes: freed large blocks are reused, not mapped and zero-filled again.
Each case runs in a subprocess (the setting is process-wide)."""
from __future__ import annotations

import ctypes.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

GLIBC = hasattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), "gnu_get_libc_version")

# a 64 MiB block (above glibc's 32 MiB mmap ceiling) written, freed and allocated again: the page faults of the
# second round say whether its memory was fresh
PROBE = """
import ctypes, resource, sys
from mast3r_sfm_dpp.core.allocator import keep_freed_memory
applied = keep_freed_memory() if sys.argv[1] == "keep" else None
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
size = int(sys.argv[2])
def round_trip():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p = libc.malloc(size)
    ctypes.memset(p, 1, size)
    libc.free(p)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
round_trip()
print(applied, round_trip())
"""


def _fault_size() -> int:
    """Bytes per page fault of a fresh anonymous mapping: a huge page where the kernel backs every mapping so."""
    try:
        always = "[always]" in Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except OSError:
        always = False
    return (2 << 20) if always else os.sysconf("SC_PAGE_SIZE")


def _probe(mode: str, size: int = 64 << 20, **env: str) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", PROBE, mode, str(size)], check=True, capture_output=True, text=True,
                         env={**os.environ, **env}).stdout.split()
    return out[0], int(out[1])


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_freed_large_blocks_are_reused_without_fresh_pages():
    pages = (64 << 20) // _fault_size()
    default = _probe("default")[1]
    applied, kept = _probe("keep")
    assert default > pages // 2, f"default malloc should map the block afresh ({default} faults of {pages} pages)"
    assert applied == "True"
    assert kept < max(pages // 100, 2), f"the freed block should be reused ({kept} faults of {pages} pages)"


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_the_users_own_malloc_tunables_are_left_alone():
    pages = (64 << 20) // _fault_size()
    applied, faults = _probe("keep", GLIBC_TUNABLES="glibc.malloc.mmap_max=65536")
    assert applied == "False"
    assert faults > pages // 2


@pytest.mark.skipif(not GLIBC, reason="the setting is glibc's")
def test_blocks_above_the_largest_trim_threshold_are_kept_too():
    # mallopt's largest positive trim threshold is 2 GiB: a freed heap top above it would be given back
    size = (2 << 30) + (256 << 20)
    applied, kept = _probe("keep", size)
    assert applied == "True"
    assert kept < max(size // _fault_size() // 100, 2)
