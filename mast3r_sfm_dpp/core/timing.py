"""Time and peak memory of every stage: :func:`stage_timer` logs a stage's wall time, CPU time and peak RSS.

Peak RSS is the process's high-water mark so far (``getrusage``), so a stage's figure is the most the run
held up to its end; the CUDA peak is added when torch has set up CUDA in this process (nothing here imports
torch).
"""
from __future__ import annotations

import contextlib
import logging
import resource
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

log = logging.getLogger(__name__)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB on Linux


def cuda_peak_mb() -> float | None:
    """Peak CUDA memory allocated by torch in this process (MiB; since its last reset), or None without CUDA."""
    torch = sys.modules.get("torch")
    if torch is None or not torch.cuda.is_available() or not torch.cuda.is_initialized():
        return None
    return torch.cuda.max_memory_allocated() / 2**20


def peak_memory() -> str:
    """``'peak RSS 812 MiB'`` (plus ``', CUDA peak 95 MiB'`` once CUDA is in use)."""
    cuda = cuda_peak_mb()
    return f"peak RSS {peak_rss_mb():.0f} MiB" + ("" if cuda is None else f", CUDA peak {cuda:.0f} MiB")


@dataclass
class StageTiming:
    """What :func:`stage_timer` measured (filled in when the stage ends)."""

    name: str
    wall_s: float = 0.0
    """Wall-clock seconds."""
    cpu_s: float = 0.0
    """CPU seconds of the process (every thread)."""
    peak_rss_mb: float = 0.0
    """Peak RSS of the process at the end of the stage (MiB)."""
    cuda_peak_mb: float | None = None
    """Peak CUDA memory at the end of the stage (MiB), None without CUDA."""


@contextlib.contextmanager
def stage_timer(name: str, timings: dict[str, float] | None = None) -> Iterator[StageTiming]:
    """Time the block as stage ``name``: at its end (also on an error) log ``stage NAME: W s wall, C s CPU,
    peak RSS M MiB`` at INFO and, with ``timings``, set ``timings[name]`` to the wall seconds."""
    timing = StageTiming(name)
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        yield timing
    finally:
        timing.wall_s, timing.cpu_s = time.perf_counter() - wall, time.process_time() - cpu
        timing.peak_rss_mb, timing.cuda_peak_mb = peak_rss_mb(), cuda_peak_mb()
        if timings is not None:
            timings[name] = timing.wall_s
        log.info("stage %s: %.2f s wall, %.2f s CPU, %s", name, timing.wall_s, timing.cpu_s, peak_memory())
