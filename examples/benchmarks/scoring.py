"""Benchmark: pairs/s of the scoring API against the naive baseline, same pairs, same process.

Naive baseline = what the authors' COLMAP-side script does: for every ordered pair a full forward
with both images encoded again (and the 3D/descriptor heads run although only the score is used).
Ours (:func:`mast3r_sfm_dpp.classifier.scoring.score_pairs`): every image encoded once, both orders of a pair
in one decoder call, classifier heads only. Full-size Doppelgangers++ architecture with random
weights (the timing does not depend on the weight values), synthetic images.

    python examples/benchmarks/scoring.py [--images 12] [--k 5] [--size 512] [--naive-pairs N]

``--k``: neighbours per image (a ring graph with about k neighbours each, like a retrieval graph).
``--naive-pairs N`` times the baseline on the first N pairs only and scales its per-pair time (the
baseline is slow on a CPU); the printed line says so.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from forward import random_model  # same folder

from backbone.preprocess import PreprocessedImage
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs


def synthetic_images(n: int, size: int, seed: int = 0) -> list[PreprocessedImage]:
    h, w = (size * 3 // 4) // 16 * 16, size
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        img = torch.from_numpy(rng.uniform(-1, 1, (1, 3, h, w)).astype(np.float32))
        out.append(PreprocessedImage(img=img, true_shape=np.array([[h, w]], np.int32), to_orig=np.eye(3),
                                     orig_size=(w, h), rgb=np.zeros((h, w, 3), np.uint8)))
    return out


@torch.inference_mode()
def naive(model, images, pairs) -> float:
    """Seconds for the baseline on ``pairs``: full forward per ordered pair, both images encoded."""
    t0 = time.perf_counter()
    for i, j in pairs:
        for a, b in ((i, j), (j, i)):
            sa, sb = torch.as_tensor(images[a].true_shape), torch.as_tensor(images[b].true_shape)
            model(images[a].img, sa, images[b].img, sb)
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=12)
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--naive-pairs", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = random_model()
    images = synthetic_images(args.images, args.size)
    pairs = make_pairs(args.images, f"swin-{math.ceil(args.k / 2)}")
    h, w = images[0].shape
    print(f"{len(images)} images {w}x{h}, {len(pairs)} unordered pairs (about {args.k} neighbours each)")

    t0 = time.perf_counter()
    scores = score_pairs(images, pairs, model, progress=False)
    ours = time.perf_counter() - t0
    assert len(scores) == len(pairs)

    subset = pairs[: args.naive_pairs] if args.naive_pairs else pairs
    base = naive(model, images, subset) * len(pairs) / len(subset)
    note = "" if len(subset) == len(pairs) else f" (measured on {len(subset)} pairs, scaled)"
    print(f"scoring API : {ours:8.1f} s  {len(pairs) / ours:.4f} pairs/s")
    print(f"naive       : {base:8.1f} s  {len(pairs) / base:.4f} pairs/s{note}")
    print(f"speed-up    : {base / ours:.2f}x")


if __name__ == "__main__":
    main()
