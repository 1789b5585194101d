"""The allocator setting of the CLI: a large tensor allocated again reuses the pages of the one freed before."""
from __future__ import annotations

import platform
import resource

import pytest
import torch

from backbone import allocator

PAGES = 64 * 2**20 // resource.getpagesize()  # a 64 MiB tensor: above glibc's largest mmap threshold (32 MiB)


def _faults_of_a_fresh_tensor() -> int:
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = torch.empty(PAGES * resource.getpagesize() // 4)
    t.fill_(1.0)
    del t
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_freed_large_tensors_are_reused(monkeypatch):
    for name in ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_"):
        monkeypatch.delenv(name, raising=False)
    assert allocator.keep_freed_memory() and allocator.keep_freed_memory()  # idempotent
    _faults_of_a_fresh_tensor()  # the heap grows once
    assert _faults_of_a_fresh_tensor() < PAGES // 10  # then the freed pages are reused, not faulted in again


def test_user_settings_win(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", False)
    monkeypatch.setenv("MALLOC_MMAP_MAX_", "65536")
    assert not allocator.keep_freed_memory()
