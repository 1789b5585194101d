"""Benchmark: the full-size Doppelgangers++ network (DGPP_VITL_512, random weights) on the CPU at 512x384.

Prints the seconds of each stage (median over ``--repeats`` after one warm-up run that also counts
FLOPs): encoder per image, decoders per ordered pair, 3D + descriptor heads per view, one DG head
call. Then the ratio of "encode each image once + decode k ordered pairs" to "encode both images
for every ordered pair" (what the authors' scripts do) for an image set where every image takes
part in k ordered pairs, and the peak RSS. Yardsticks: ``shared/docs/performance.md``.

    python examples/benchmarks/forward.py [--repeats 3] [--threads 2] [--k 10]

(after ``pip install -e .``, or with ``PYTHONPATH=.`` from the repository root).
"""
from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from measure import gflop_of, matmul_peak  # same folder

from backbone.config import DGPP_VITL_512, ModelConfig
from backbone.model import MASt3R
from mast3r_sfm_dpp.core.timing import peak_rss_mb

AUTHORS_SECONDS = {"encode": 4.8 / 2, "decode": 5.0 / 2, "head_3d": 4.0 / 4, "dg_head": 3.1 / 4}
"""The authors' implementation, same machine class (performance.md), per unit."""


def random_model(config: ModelConfig = DGPP_VITL_512) -> MASt3R:
    """Model (full size by default) with cheap random weights (N(0, 0.02^2), LayerNorm weights 1), in eval mode."""
    with torch.device("meta"):
        model = MASt3R(config)
    model = model.to_empty(device="cpu")
    with torch.no_grad():
        for module in model.modules():
            for name, p in module.named_parameters(recurse=False):
                if isinstance(module, torch.nn.LayerNorm):
                    p.fill_(1.0 if name == "weight" else 0.0)
                else:
                    p.normal_(0.0, 0.02)
    return model.eval()


def measure(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median seconds over ``repeats`` runs, GFLOP of one run counted on a warm-up run)."""
    gflop = gflop_of(fn)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), gflop


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per stage (median), default 3")
    parser.add_argument("--threads", type=int, default=2, help="torch threads, default 2")
    parser.add_argument("--k", type=int, default=10, help="ordered pairs per image for the ratio, default 10")
    parser.add_argument("--height", type=int, default=384)
    parser.add_argument("--width", type=int, default=512)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    start = time.perf_counter()
    model = random_model()
    print(f"model: DGPP_VITL_512, {sum(p.numel() for p in model.parameters()) / 1e6:.1f} M parameters, "
          f"random init {time.perf_counter() - start:.1f} s, {args.threads} threads, {args.height}x{args.width}")
    rate = matmul_peak()[0]
    print(f"matmul rate in this process: {rate:.0f} GFLOP/s (idle machine: about 238)")
    H, W = args.height, args.width
    img = torch.rand(2, 1, 3, H, W) * 2 - 1
    shape = torch.tensor([[H, W]])

    with torch.inference_mode():
        t1, p1 = model.encode(img[0], shape)
        t2, p2 = model.encode(img[1], shape)
        list1, _ = model.decode(t1, p1, t2, p2)
        stages = {
            "encode": ("encoder, per image", lambda: model.encode(img[0], shape)),
            "decode": ("two decoders, per ordered pair", lambda: model.decode(t1, p1, t2, p2)),
            "head_3d": ("3D + descriptor head, per view", lambda: model.head_3d(1, list1, (H, W))),
            "dg_head": ("Doppelgangers++ head, per call", lambda: model.head3(list1)),
        }
        seconds = {}
        print(f"{'stage':34s} {'seconds':>8s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'of matmul':>9s} {'authors s':>9s}")
        for key, (label, fn) in stages.items():
            sec, gflop = measure(fn, args.repeats)
            seconds[key] = sec
            print(f"{label:34s} {sec:8.2f} {gflop:8.0f} {gflop / sec:8.0f} {gflop / sec / rate:9.0%} "
                  f"{AUTHORS_SECONDS[key]:9.2f}")

    k, enc, dec = args.k, seconds["encode"], seconds["decode"]
    naive = 2 * enc + dec  # both images re-encoded for every ordered pair
    once = 2 * enc / k + dec  # every image encoded once, shared by the k ordered pairs it is in
    print(f"per ordered pair, k={k}: encode once + decode {once:.2f} s vs encode both + decode {naive:.2f} s "
          f"-> ratio {naive / once:.2f}x")
    # Scoring an unordered pair as in performance.md: both orders, 4 DG calls, no 3D heads, each image
    # shared by k unordered pairs; naive = two full forwards with both images re-encoded each time.
    dg, head = seconds["dg_head"], seconds["head_3d"]
    scoring_once = 2 * enc / k + 2 * dec + 4 * dg
    scoring_naive = 2 * (2 * enc + dec + 2 * dg + 2 * head)
    print(f"scoring an unordered pair, k={k} pairs per image: {scoring_once:.2f} s vs naive full forwards "
          f"{scoring_naive:.2f} s -> ratio {scoring_naive / scoring_once:.2f}x")
    print(f"peak RSS {peak_rss_mb() / 1024:.2f} GiB")


if __name__ == "__main__":
    main()
