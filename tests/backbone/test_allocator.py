"""The allocator setting of the CLI: a large tensor allocated again reuses the pages of the one freed before.

Measured in a fresh interpreter, so that what earlier tests did to this process's heap does not count.
"""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from backbone import allocator

REPO = Path(__file__).resolve().parents[2]
MEASURE = """
import resource, sys, torch
from backbone import allocator
if sys.argv[1] == "on":
    assert allocator.keep_freed_memory() and allocator.keep_freed_memory()  # idempotent
pages = 64 * 2**20 // resource.getpagesize()  # above glibc's largest mmap threshold (32 MiB)

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = torch.empty(pages * resource.getpagesize() // 4)
    t.fill_(1.0)
    del t
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults()  # the heap grows once
print(faults() / pages)
"""


def _fault_ratio(mode: str) -> float:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    done = subprocess.run([sys.executable, "-c", MEASURE, mode], capture_output=True, text=True, timeout=120,
                          env={**env, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}, check=True)
    return float(done.stdout.split()[-1])


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_freed_large_tensors_are_reused():
    assert _fault_ratio("off") > 0.9  # glibc's default: every new 64 MiB tensor is faulted in page by page
    assert _fault_ratio("on") < 0.1  # with the setting, the freed pages are reused


def test_user_settings_win(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", False)
    monkeypatch.setenv("MALLOC_MMAP_MAX_", "65536")
    assert not allocator.keep_freed_memory()
