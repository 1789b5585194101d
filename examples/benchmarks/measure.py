"""Timing helpers of the benchmarks: wall and CPU seconds with the CPU share, FLOP counts, the matmul peak.

The CPU share (process CPU seconds / wall seconds / torch threads) says how much of the machine the process
got: on a loaded machine a figure with share 0.3 is about three times slower than on an idle one, and the
ratios of two timings taken in the same process stay readable as long as their shares are alike.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.flop_counter import (
    FlopCounterMode,
    register_flop_formula,
    sdpa_flop_count,
)


@register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu, get_raw=False)
def _sdpa_cpu_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """The CPU attention kernel is not in the flop counter's table: same count as the CUDA kernels."""
    return sdpa_flop_count(query_shape, key_shape, value_shape)


@dataclass(frozen=True)
class Timing:
    """One timed run."""

    wall: float
    """Wall-clock seconds."""
    cpu: float
    """Process CPU seconds."""
    threads: int
    """Torch threads during the run."""

    @property
    def share(self) -> float:
        """CPU seconds / wall seconds / threads (1.0 = every thread busy all the time)."""
        return self.cpu / self.wall / self.threads if self.wall > 0 else 0.0

    def __add__(self, other: Timing) -> Timing:
        return Timing(self.wall + other.wall, self.cpu + other.cpu, self.threads)

    def scaled(self, factor: float) -> Timing:
        """The timing of ``factor`` times the work (a measured subset extrapolated)."""
        return Timing(self.wall * factor, self.cpu * factor, self.threads)

    def __str__(self) -> str:
        return f"{self.wall:8.2f} s (CPU share {self.share:4.2f})"


def timed(fn: Callable[[], Any], sync: Callable[[], None] = lambda: None) -> tuple[Timing, Any]:
    """Run ``fn`` once: its :class:`Timing` and its result (``sync`` waits for an accelerator)."""
    sync()
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    sync()
    return Timing(time.perf_counter() - w0, time.process_time() - c0, torch.get_num_threads()), out


def gflop_of(fn: Callable[[], Any]) -> float:
    """GFLOP of one call of ``fn`` (PyTorch's flop counter: matrix products, convolutions, attention)."""
    counter = FlopCounterMode(display=False)
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # the fused transformer-layer kernel is invisible to the counter
    try:
        with counter:
            fn()
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return counter.get_total_flops() / 1e9


def matmul_peak(n: int = 2048, repeats: int = 5, device: str | torch.device = "cpu",
                dtype: torch.dtype = torch.float32, sync: Callable[[], None] = lambda: None) -> tuple[float, Timing]:
    """This process's ``n``-cubed matrix-multiply rate in GFLOP/s on ``device`` (the machine yardstick)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    a @ b
    t, _ = timed(lambda: [a @ b for _ in range(repeats)], sync)
    return 2 * n**3 * repeats / t.wall / 1e9, t
