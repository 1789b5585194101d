"""Benchmark: ``score`` and the pairwise stage against the naive per-pair forward, in one process.

Full-size Doppelgangers++ architecture (DGPP_VITL_512) with random weights (timings do not depend on the
weight values), the example renders of ``examples/images`` (6 by default) at 512x384 and a window graph
(``swin-2``: 12 pairs of 6 images). Every figure is a ratio against a baseline run in the same process:

* **naive** = the authors' route: for every unordered pair, the official-style full forward in both orders
  (both images encoded each time, DG heads and 3D/descriptor heads), one pair at a time;
* **score float32** = :func:`~mast3r_sfm_dpp.classifier.scoring.score_pairs` (each image encoded once, both
  orders and several pairs per decoder call, classifier heads only); its scores are compared with the
  scores computed from the naive logits;
* **score fast CPU** = the same with ``fast_cpu=True`` (int8 linears, probe guard included in the time); its
  score deviation from float32 on the benchmark pairs and on the reference pair (tiny reference checkpoint,
  against the official score) is printed next to the speed-up;
* **pairwise** = :func:`~mast3r_sfm_dpp.sfm.pairwise.stage.compute_artefacts` with ``geometry='all'`` (3D heads and
  matching for every pair, artefacts written) against naive forward + the same matching per pair.

Before that, a profile of the parts (encoder, decoders, DG heads, 3D/descriptor heads, matching) prints
GFLOP/s against the float32 matmul peak measured in this process, and the attention kernels are compared
on the model's attention shapes. Every timing prints its CPU share (see ``measure.py``).

    PYTHONPATH=. python examples/benchmarks/scoring.py          # full size: roughly 35 min on an idle 2-core CPU
    PYTHONPATH=. python examples/benchmarks/scoring.py --quick  # 3 images at 224, 3 pairs: roughly 8 min idle

(the naive baseline is about 10 min of the full run: ``--naive-pairs 4`` times it on 4 pairs and scales it).
    options: --images N --window W --size S --threads T --naive-pairs N --skip-fast --skip-pairwise
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from forward import random_model  # same folder
from measure import Timing, gflop_of, matmul_peak, timed

from backbone.checkpoint import load_model
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.doppelganger import encoder_layer
from heads.vote import vote_probs
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.matching import PassDescriptors, match_pair_symmetric
from mast3r_sfm_dpp.sfm.pairwise.precision import (
    MAX_SCORE_DEVIATION,
    PROBE_PAIRS,
    pair_runner,
    positive_probs,
)
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs

REPO = Path(__file__).resolve().parents[2]
EXAMPLE_IMAGES = REPO / "examples" / "images"
REFERENCE = Path(os.environ.get("MAST3R_REFERENCE_DIR", REPO.parent / "shared" / "reference"))
"""The reference set (its ``manifest.json`` lists the cases), as in the tests."""
TAU = 0.8


def example_images(n: int, size: int) -> tuple[list, list[PreprocessedImage]]:
    """The first ``n`` example renders as image files (for the stage) and prepared at ``size``."""
    files = validate_images(discover_images(EXAMPLE_IMAGES))[0][:n]
    pre = PreprocessConfig(size=size)
    return files, [pre.load(f.path) for f in files]


def _shape(im: PreprocessedImage) -> torch.Tensor:
    return torch.as_tensor(im.true_shape)


def naive_forward(model, images, pairs, match: bool) -> tuple[Timing, Timing, np.ndarray, int]:
    """The baseline: per pair, both orders through the full official-style forward (all heads), then (if
    ``match``) the symmetric matching of the pair's two passes, timed apart.

    Returns the forward and matching timings, the (P, 4) positive-class probabilities and the match count.
    """
    forward, matching = Timing(0.0, 0.0, torch.get_num_threads()), Timing(0.0, 0.0, torch.get_num_threads())
    probs, matches = [], 0
    for i, j in pairs:
        t, (logits, outs) = timed(lambda i=i, j=j: _both_orders(model, images[i], images[j]))
        forward = forward + t
        probs.append(positive_probs(logits))
        if match:
            (f1, f2), (b1, b2) = outs  # pass i->j: views (i, j); pass j->i: views (j, i)
            passes = [PassDescriptors(f1["desc"][0], f2["desc"][0], f1["desc_conf"][0], f2["desc_conf"][0]),
                      PassDescriptors(b2["desc"][0], b1["desc"][0], b2["desc_conf"][0], b1["desc_conf"][0])]
            t, (xy, _, _) = timed(lambda passes=passes: match_pair_symmetric(passes))
            matching, matches = matching + t, matches + len(xy)
    return forward, matching, np.stack(probs), matches


@torch.inference_mode()
def _both_orders(model, a: PreprocessedImage, b: PreprocessedImage):
    """(2 orders, 2 heads, 2) logits and the ((res1, res2), (res1, res2)) head outputs of a -> b and b -> a."""
    logits, outs = [], []
    for x, y in ((a, b), (b, a)):
        res1, res2, lg3, lg4 = model(x.img, _shape(x), y.img, _shape(y))
        logits.append(torch.stack((lg3[0], lg4[0])))
        outs.append((res1, res2))
    return torch.stack(logits), outs


def _logits(runner, images, pairs) -> list:
    """What ``score_pairs`` does with a runner: encode every image once, decode the pairs (logits)."""
    runner.encode_images(dict(enumerate(images)))
    return [res.logits for res in runner.run_pairs(pairs)]


def line(label: str, t: Timing, base: Timing | None = None, extra: str = "") -> None:
    ratio = f"  {base.wall / t.wall:5.2f}x vs naive (CPU-time ratio {base.cpu / t.cpu:5.2f}x)" if base else ""
    print(f"{label:34s} {t}{ratio}{extra}", flush=True)


# ---------------------------------------------------------------------------------------------- profile
@torch.inference_mode()
def profile_parts(model, images, peak: float) -> None:
    """Seconds, GFLOP and GFLOP/s of each part on the first two images, against the matmul ``peak``."""
    a, b = images[0], images[1]
    img = torch.cat([a.img, b.img]) if a.img.shape == b.img.shape else a.img
    shape = torch.cat([_shape(a), _shape(b)]) if a.img.shape == b.img.shape else _shape(a)
    tok, pos = model.encode(img, shape)
    t1, p1, t2, p2 = tok[:1], pos[:1], tok[-1:], pos[-1:]
    rows = (torch.cat([t1, t2]), torch.cat([p1, p2]), torch.cat([t2, t1]), torch.cat([p2, p1]))  # both orders
    list1, list2 = model.decode(*rows)
    hw = tuple(a.img.shape[-2:])
    desc = [model.head_3d(1, [t[:1] for t in list1], hw), model.head_3d(2, [t[:1] for t in list2], hw)]
    passes = [PassDescriptors(desc[0]["desc"][0], desc[1]["desc"][0], desc[0]["desc_conf"][0],
                              desc[1]["desc_conf"][0])] * 2
    parts = {
        "encoder (2 images)": lambda: model.encode(img, shape),
        "decoders (1 pair, both orders)": lambda: model.decode(*rows),
        "DG heads (4 calls, 1 pair)": lambda: model.classify(list1, list2),
        "3D/desc heads (2 views)": lambda: (model.head_3d(1, [t[:1] for t in list1], hw),
                                            model.head_3d(2, [t[:1] for t in list2], hw)),
        "matching (1 pair, 4 runs)": lambda: match_pair_symmetric(passes),
    }
    print(f"\nparts at {hw[1]}x{hw[0]} ({torch.get_num_threads()} threads; matmul peak {peak:.0f} GFLOP/s):")
    print(f"{'part':34s} {'seconds':>8s} {'share':>5s} {'GFLOP':>7s} {'GFLOP/s':>8s} {'of peak':>7s} "
          f"{'per CPU-s':>9s}")
    network = 0.0
    for name, fn in parts.items():
        gflop = gflop_of(fn)
        t, _ = timed(fn)
        rate = gflop / t.wall
        cpu_rate = gflop / t.cpu * t.threads  # what the rate would be with every thread busy
        if not name.startswith("matching"):
            network += t.wall
        note = f"  = {t.wall / network:.1%} of the network time above" if name.startswith("matching") else ""
        print(f"{name:34s} {t.wall:8.2f} {t.share:5.2f} {gflop:7.0f} {rate:8.1f} {rate / peak:7.0%} "
              f"{cpu_rate:9.1f}{note}", flush=True)
    print("  (below 60 % of the peak: attention, LayerNorm/GELU/RoPE and the DPT's memory-bound convolutions "
          "and up-samplings run below matmul speed; 'per CPU-s' removes the load of other processes)")
    attention_kernels(model, list1)


@torch.inference_mode()
def attention_kernels(model, list1) -> None:
    """SDPA backends on the model's attention shapes, and the DG head's two layer implementations."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    n = list1[0].shape[1]
    shapes = {"encoder self-attention": (2, 16, n, 64), "decoder attention": (2, 12, n, 64),
              "DG head attention (4N tokens)": (2, 8, 4 * n, 96)}
    print("attention kernels (seconds per call):")
    for name, shp in shapes.items():
        q, k, v = (torch.randn(shp) for _ in range(3))
        cells = []
        for backend in (SDPBackend.FLASH_ATTENTION, SDPBackend.MATH):
            with sdpa_kernel(backend):
                F.scaled_dot_product_attention(q, k, v)
                t, _ = timed(lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v))
            cells.append(f"{backend.name.lower()} {t.wall:.3f} (share {t.share:.2f})")
        t, _ = timed(lambda q=q, k=k, v=v: F.scaled_dot_product_attention(q, k, v))
        print(f"  {name:32s} default {t.wall:.3f} (share {t.share:.2f}); " + "; ".join(cells))
    head = model.head3
    seq = head.token_sequence(list1)
    layer = head.transformer_encoder.layers[0]
    t_fused, ref = timed(lambda: layer(seq))
    t_sdpa, ours = timed(lambda: encoder_layer(layer, seq))
    print(f"  DG layer: fused TransformerEncoderLayer kernel {t_fused.wall:.3f} s (share {t_fused.share:.2f}), "
          f"SDPA layer (used) {t_sdpa.wall:.3f} s (share {t_sdpa.share:.2f}), max |diff| "
          f"{(ref - ours).abs().max().item():.1e}")


# ---------------------------------------------------------------------------------------------- deviation
def reference_scores(variants: Mapping[str, dict]) -> dict[str, dict[str, float]]:
    """Four-vote score of each reference pair (every case of the manifest, tiny reference checkpoint) per variant
    (keyword arguments of ``score_pairs``), with the official score under 'official', keyed ``'NAME at SIZE'``;
    empty without the reference set."""
    if not (REFERENCE / "manifest.json").is_file():
        return {}
    manifest = json.loads((REFERENCE / "manifest.json").read_text())
    tiny = load_model(REFERENCE / manifest["checkpoint"])
    out = {}
    for case in manifest["cases"]:
        paths = [REFERENCE / case["p"], REFERENCE / case["q"]]
        pre = PreprocessConfig(size=case["size"])
        got = out[f"{case['name']} at {case['size']}"] = {
            "official": float(np.load(REFERENCE / case["npz"])["score_four_score"])}
        got.update({name: score_pairs(paths, [(0, 1)], tiny, preprocess=pre, progress=False, **kwargs)[0].score
                    for name, kwargs in variants.items()})
    return out


def reference_deviation() -> None:
    """int8 vs float32 on the reference pair, against the official score."""
    scores = reference_scores({"float32": {}, "int8": {"fast_cpu": True}})
    if not scores:
        print(f"reference pair: {REFERENCE} not found, skipped")
    for label, got in scores.items():
        official, exact, fast = got["official"], got["float32"], got["int8"]
        print(f"reference pair {label} (tiny checkpoint): official {official:.6f}, float32 {exact:.6f} "
              f"(|diff| {abs(exact - official):.1e}), int8 {fast:.6f} (|diff| {abs(fast - official):.1e}); "
              f"same side of tau={TAU}: {(fast >= TAU) == (official >= TAU)}")


def score_deviation(label: str, got: np.ndarray, ref: np.ndarray) -> str:
    flips = int(((got >= TAU) != (ref >= TAU)).sum())
    margin = float(np.abs(ref - TAU).min())
    return (f"  {label}: max |score diff| {np.abs(got - ref).max():.2e}, {flips} of {len(ref)} pairs change side "
            f"of tau={TAU} (closest score to tau: {margin:.3f} away)")


# ---------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 images at 224, 3 pairs (sanity check)")
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--window", type=int, default=2, help="swin-W graph (default 2: 12 pairs of 6 images)")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--naive-pairs", type=int, default=None,
                        help="time the naive baseline on the first N pairs only and scale it (it is slow)")
    parser.add_argument("--skip-fast", action="store_true")
    parser.add_argument("--skip-pairwise", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.images, args.window, args.size = 3, 1, 224
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    model = random_model()
    files, images = example_images(args.images, args.size)
    pairs = make_pairs(len(images), f"swin-{args.window}")
    h, w = images[0].shape
    peak, t_peak = matmul_peak()
    print(f"DGPP_VITL_512 (random weights), {len(images)} example images at {w}x{h}, swin-{args.window}: "
          f"{len(pairs)} pairs, {args.threads} threads; float32 matmul peak {peak:.0f} GFLOP/s "
          f"(CPU share {t_peak.share:.2f})")
    profile_parts(model, images, peak)

    subset = pairs[: args.naive_pairs] if args.naive_pairs else pairs
    t_naive, t_match, naive_probs, matches = naive_forward(model, images, subset, not args.skip_pairwise)
    scale = len(pairs) / len(subset)
    t_naive, t_match = t_naive.scaled(scale), t_match.scaled(scale)
    note = "" if len(subset) == len(pairs) else f"  (measured on {len(subset)} pairs, scaled to {len(pairs)})"
    print()
    line("naive forward (all heads)", t_naive, extra=note)

    t_score, scores = timed(lambda: score_pairs(images, pairs, model, tau=TAU, progress=False))
    exact = np.array([s.score for s in scores])
    line("score, float32", t_score, t_naive)
    print(score_deviation("vs naive", exact[: len(subset)], vote_probs(naive_probs, "four")[0]))
    if not args.skip_fast:
        t_fast, fast = timed(lambda: score_pairs(images, pairs, model, tau=TAU, progress=False, fast_cpu=True))
        line("score, fast CPU mode (int8)", t_fast, t_naive, f"  ({t_score.wall / t_fast.wall:.2f}x vs float32)")
        t_setup, fast_runner = timed(lambda: pair_runner(model, fast_cpu=True))
        t_steady, _ = timed(lambda: _logits(fast_runner, images, pairs))
        line("  steady state (runner built)", t_steady, t_naive,
             f"  ({t_score.wall / t_steady.wall:.2f}x vs float32; one-time costs per run: int8 copy "
             f"{t_setup.wall:.1f} s + float32 probe of {PROBE_PAIRS} pairs)")
        print(score_deviation("vs float32", np.array([s.score for s in fast]), exact)
              + f"; guard bound {MAX_SCORE_DEVIATION}")
        reference_deviation()
    if not args.skip_pairwise:
        t_base = t_naive + t_match
        print()
        line("naive forward + matching", t_base, extra=f"  (matching {t_match.wall:.1f} s = "
                                                        f"{t_match.wall / t_naive.wall:.1%} of the forward; "
                                                        f"{matches} matches on {len(subset)} pairs)")
        pairwise(model, files, images, pairs, t_base, args.skip_fast)


def pairwise(model, files, images, pairs, t_base: Timing, skip_fast: bool) -> None:
    """The stage with geometry for every pair against naive forward + matching (``t_base``)."""
    for label, fast in (("pairwise stage, float32", False), ("pairwise stage, fast CPU mode", True))[:2 - skip_fast]:
        with tempfile.TemporaryDirectory() as tmp:
            config = PairwiseConfig(geometry="all", fast_cpu=fast)
            t, (arts, stats) = timed(lambda tmp=tmp, config=config: compute_artefacts(
                files, pairs, model, "random", ArtefactStore(Path(tmp)), config,
                PreprocessConfig(size=images[0].shape[1]), progress=False, prepared=images))
        line(label, t, t_base, f"  ({stats.with_geometry} pairs with geometry, "
                               f"{sum(len(a.geometry['xy_i']) for a in arts)} matches)")


if __name__ == "__main__":
    main()
