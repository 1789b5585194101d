"""Benchmark: reciprocal nearest-neighbour matching at 512x384 with 24-d descriptors on the CPU.

Times :func:`fast_reciprocal_nn` (one run) and :func:`match_pair_symmetric` (the four runs of an unordered
pair, what the pairwise stage does) against a naive baseline run in the same process (each iteration scores
the active queries against all pixels of the other image with full rows and ``torch.max``, no memo), and
states the ratio to the network forward of a pair (``shared/docs/performance.md``).

Descriptors are synthetic but behave like real ones: smooth random fields (so that neighbouring pixels have
similar descriptors and the iteration has to walk), image 2 is image 1 shifted, rotated slightly and noised,
with an unrelated region, L2-normalised.

    python examples/benchmarks/matching.py [--repeats 3] [--threads 2]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from mast3r_sfm_dpp.sfm.pairwise.matching import (
    PassDescriptors,
    fast_reciprocal_nn,
    match_pair_symmetric,
    subsample_grid,
)

FORWARD_SECONDS = {"authors, full forward of a symmetric pair (performance.md)": 17.3,
                   "  of which encoder (both images once)": 4.8,
                   "  of which two decoders, both orders": 5.0,
                   "  of which 3D + descriptor heads (4 views)": 4.0}


def smooth_field(height: int, width: int, dim: int, generator: torch.Generator, scale: int = 24) -> torch.Tensor:
    """(dim, height, width) random field with correlation length ~``scale`` px."""
    coarse = torch.randn(1, dim, height // scale + 3, width // scale + 3, generator=generator)
    field = torch.nn.functional.interpolate(coarse, scale_factor=scale, mode="bicubic", align_corners=False)
    return field[0, :, :height, :width]


def synthetic_pair(height: int = 384, width: int = 512, dim: int = 24, seed: int = 0):
    """Two (H, W, D) unit descriptor maps of overlapping views and their (H, W) confidences."""
    g = torch.Generator().manual_seed(seed)
    big = smooth_field(height + 64, width + 64, dim, g) + 0.3 * smooth_field(height + 64, width + 64, dim, g, 4)
    desc1 = big[:, :height, :width]
    theta = torch.tensor(0.05)
    affine = torch.tensor([[torch.cos(theta), -torch.sin(theta), 0.08], [torch.sin(theta), torch.cos(theta), 0.05]])
    grid = torch.nn.functional.affine_grid(affine[None], [1, dim, height, width], align_corners=False)
    desc2 = torch.nn.functional.grid_sample(big[None, :, :height, :width], grid, align_corners=False)[0]
    desc2 = desc2 + 0.2 * torch.randn(desc2.shape, generator=g)
    desc2[:, :, : width // 4] = smooth_field(height, width // 4, dim, g)  # a region image 1 does not see
    def norm(d):
        return torch.nn.functional.normalize(d.permute(1, 2, 0).contiguous(), dim=-1)

    def conf():
        return 1 + torch.rand(height, width, generator=g) * 4

    return norm(desc1), norm(desc2), conf(), conf()


def naive_reciprocal_nn(desc1: torch.Tensor, desc2: torch.Tensor, subsample: int = 8, max_iter: int = 10,
                        rows: int = 512) -> tuple[torch.Tensor, torch.Tensor]:
    """Baseline: same algorithm, NN by full (rows x HW) similarity rows and ``torch.max``; no memo, no dedup."""
    f1, f2 = desc1.reshape(-1, desc1.shape[-1]), desc2.reshape(-1, desc2.shape[-1])
    def nn(q, db):
        return torch.cat([(q[i:i + rows] @ db.T).max(dim=1).indices for i in range(0, len(q), rows)])

    cur = subsample_grid(desc1.shape[0], desc1.shape[1], subsample)
    partner = torch.full_like(cur, -1)
    active = torch.arange(cur.numel())
    for _ in range(max_iter):
        partner[active] = nn(f1[cur[active]], f2)
        back = nn(f2[partner[active]], f1)
        moved = back != cur[active]
        cur[active] = back
        active = active[moved]
        if not active.numel():
            break
    keep = torch.ones_like(cur, dtype=torch.bool)
    keep[active] = False
    return cur[keep], partner[keep]


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Median wall and CPU seconds of ``fn()`` over ``repeats`` calls, and its last result."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    d1, d2, c1, c2 = synthetic_pair()
    d1b, d2b, c1b, c2b = synthetic_pair(seed=1)
    fast_reciprocal_nn(d1, d2)  # warm-up (thread pool, allocator)

    t_fast, c_fast, (xy1, xy2) = timed(lambda: fast_reciprocal_nn(d1, d2), args.repeats)
    t_naive, c_naive, (n1, n2) = timed(lambda: naive_reciprocal_nn(d1, d2), args.repeats)
    w = d1.shape[1]
    ours = set(zip((xy1[:, 1] * w + xy1[:, 0]).tolist(), (xy2[:, 1] * w + xy2[:, 0]).tolist()))
    theirs = set(zip(n1.tolist(), n2.tolist()))
    passes = [PassDescriptors(d1, d2, c1, c2), PassDescriptors(d1b, d2b, c1b, c2b)]
    t_sym, c_sym, (xi, _, _) = timed(lambda: match_pair_symmetric(passes), args.repeats)

    print(f"512x384, d=24, CPU, {torch.get_num_threads()} threads, median of {args.repeats} (wall / CPU seconds; "
          f"load average {os.getloadavg()[0]:.1f})")
    print(f"fast_reciprocal_nn, one run:        {t_fast:7.3f} / {c_fast:7.3f} s  ({len(xy1)} matches)")
    print(f"naive full-row baseline, one run:   {t_naive:7.3f} / {c_naive:7.3f} s  ({len(theirs)} matches, "
          f"{len(ours & theirs) / max(len(ours), len(theirs), 1):.4f} overlap)")
    print(f"speed-up vs naive (wall / CPU):     {t_naive / t_fast:7.1f} / {c_naive / c_fast:7.1f} x")
    print(f"match_pair_symmetric (4 runs):      {t_sym:7.3f} / {c_sym:7.3f} s  ({len(xi)} matches)")
    for name, seconds in FORWARD_SECONDS.items():
        print(f"{name:55s} {seconds:5.1f} s -> symmetric matching = {t_sym / seconds:6.1%} of it")


if __name__ == "__main__":
    main()
