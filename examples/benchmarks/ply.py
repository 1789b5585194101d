"""PLY writing: our structured-array writer against trimesh's exporter, same points, same process.

Prints seconds per write and bytes for 1M coloured points with confidence and image id (the
``points.ply`` layout of :mod:`mast3r_sfm_dpp.sfm.export.ply`), the ratio, and whether trimesh's file
keeps the extra per-vertex properties. Usage: ``python examples/benchmarks/ply.py [--points N]``.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from mast3r_sfm_dpp.sfm.export.ply import PointCloud, ply_bytes


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Best wall seconds over ``repeats``, CPU share of that run, and the last result."""
    best, share, out = float("inf"), 0.0, None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall = time.perf_counter() - w0
        if wall < best:
            best, share = wall, (time.process_time() - c0) / max(wall, 1e-9)
    return best, share, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    n = args.points
    cloud = PointCloud(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 256, (n, 3), dtype=np.uint8),
                       confidence=rng.uniform(1, 10, n).astype(np.float32),
                       image_id=rng.integers(0, 50, n).astype(np.int32))

    ours_s, ours_cpu, ours = timed(lambda: ply_bytes(cloud), args.repeats)

    def with_trimesh() -> bytes:
        pc = trimesh.PointCloud(cloud.xyz, colors=np.concatenate([cloud.rgb, np.full((n, 1), 255, np.uint8)], 1))
        return pc.export(file_type="ply", encoding="binary")

    tm_s, tm_cpu, tm = timed(with_trimesh, args.repeats)
    print(f"{n} points: ours {ours_s:.3f} s ({len(ours) / 1e6:.1f} MB, CPU share {ours_cpu:.2f}); "
          f"trimesh {tm_s:.3f} s ({len(tm) / 1e6:.1f} MB, CPU share {tm_cpu:.2f}); "
          f"trimesh / ours = {tm_s / ours_s:.1f}x")
    header = tm[:tm.index(b"end_header")].decode(errors="replace")
    print("trimesh file keeps confidence / image_id:", "confidence" in header, "/", "image_id" in header)


if __name__ == "__main__":
    main()
