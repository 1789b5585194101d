"""The allocator setting of the command line (:mod:`mast3r_sfm_dpp.core.allocator`) against glibc's defaults.

The setting is process-wide and cannot be undone, so each side runs in a child process of this one, back to back:
``score_pairs`` (full-size random weights, seed 0) on 4 pairs of the example renders at 512x384, once to warm up,
then timed. Printed per side: CPU and wall seconds of the timed call, the memory it page-faulted in fresh, the
peak RSS, and the largest score difference between the sides (the setting must not change a score).

    PYTHONPATH=. python examples/benchmarks/allocator.py               # one thread (about 8 minutes)
    PYTHONPATH=. python examples/benchmarks/allocator.py --threads 2
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

PAIRS = [(0, 1), (1, 2), (2, 3), (0, 2)]


def child(keep: bool, threads: int, size: int) -> dict:
    """One side, in this process."""
    from mast3r_sfm_dpp.core.allocator import keep_freed_memory
    applied = keep_freed_memory() if keep else False
    import torch
    from forward import random_model  # same folder
    from scoring import example_images

    from mast3r_sfm_dpp.classifier.scoring import score_pairs

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    _, images = example_images(4, size)
    model = random_model()

    def timed_call() -> tuple[float, float, float, list]:
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        wall, cpu = time.perf_counter(), time.process_time()
        scores = score_pairs(images, PAIRS, model, progress=False)
        fresh = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) * resource.getpagesize() / 2**30
        return time.process_time() - cpu, time.perf_counter() - wall, fresh, [list(map(float, s.probs)) for s in scores]

    timed_call()
    cpu, wall, fresh, probs = timed_call()
    return {"applied": applied, "cpu_s": cpu, "wall_s": wall, "fresh_gib": fresh, "probs": probs,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, "share": cpu / wall / threads}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--child", choices=("keep", "default"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child == "keep", args.threads, args.size)))
        return
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; score_pairs on {len(PAIRS)} pairs at "
          f"{args.size}, {args.threads} thread(s), full-size random weights")
    rows = {}
    for side in ("default", "keep"):
        env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
        out = subprocess.run([sys.executable, __file__, "--child", side, "--threads", str(args.threads), "--size",
                              str(args.size)], check=True, stdout=subprocess.PIPE, text=True, env=env).stdout
        rows[side] = r = json.loads(out.strip().splitlines()[-1])
        label = "glibc defaults" if side == "default" else f"freed memory kept (applied: {r['applied']})"
        print(f"  {label:38s} CPU {r['cpu_s']:7.1f} s  wall {r['wall_s']:7.1f} s (CPU share {r['share']:.2f})  "
              f"fresh pages {r['fresh_gib']:6.2f} GiB  peak RSS {r['peak_rss_gib']:.2f} GiB", flush=True)
    a, b = rows["default"], rows["keep"]
    diff = max(abs(x - y) for pa, pb in zip(a["probs"], b["probs"]) for x, y in zip(pa, pb))
    print(f"CPU time kept / default: {b['cpu_s'] / a['cpu_s']:.3f}; wall: {b['wall_s'] / a['wall_s']:.3f}; "
          f"max |score difference| {diff:.1e}; load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
