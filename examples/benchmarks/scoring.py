"""Benchmark: the ``score`` command and the pairwise stage against the authors' route, part by part, in one run.

Full-size Doppelgangers++ architecture (DGPP_VITL_512) with random weights (timings do not depend on the weight
values), the example renders of ``examples/images`` at 512x384, on each graph of ``--graph``: by default a window
graph (``swin-2``: 12 pairs of 6 images) and a retrieval graph with k = 10 neighbours on all 12 renders (its
similarity from grey thumbnails: random weights give no meaningful encoder retrieval). Both sides run the same
pairs in the same process (``routes.py``; the authors' route once more after ours, in a fresh one): ours is the
whole ``score`` command (and the pairwise stage with ``geometry='all'``), theirs the per-pair symmetric batch of 2
with every head.

Per side and part (read + preprocess, image checks + hashing, encoder, decoders, DG heads, 3D/desc heads,
matching, artefact assembly, writing) it prints seconds, GFLOP and GFLOP/s, then the time outside every part and
the totals' effective GFLOP/s (``parts.py``). Below each table: the time ratio next to the work cap (the FLOP
ratio, what the time ratio would be at equal rates; their quotient is our effective rate over theirs) and the
largest score difference between the sides (float32: should be below 1e-6). The fast CPU mode (int8) runs the
same command with ``--fast-cpu``: its time, its float32-equivalent rate, the guard's probe and the largest score
deviation over *all* the pairs against the guard's bound.

    PYTHONPATH=. python examples/benchmarks/scoring.py                 # full size, both graphs (long: see --budget)
    PYTHONPATH=. python examples/benchmarks/scoring.py --quick         # full size at 224 on 3-4 images, minutes
    PYTHONPATH=. python examples/benchmarks/scoring.py --model small   # a small random network: a smoke test

The authors' route costs most of a full-size run (about 28 s a pair idle): ``--budget S`` stops its pair loop
after S seconds per case and ``--naive-pairs N`` after N pairs; the measured pairs are extrapolated to all of them
(their scores compared on the measured pairs). The machine's speed drifts by several per cent within minutes, so
the authors' route is timed twice, before our side and again after it in a fresh process (the C allocator's
defaults, as their scripts run), and compared as the mean of both (``--no-authors-after``: before only).
``--kernels`` adds the attention-kernel comparison.
    options: --graph G (repeatable) --images N --retrieval-images N --size S --threads T --skip-fast --skip-pairwise
    --skip-score --default-allocator
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from forward import random_model  # same folder
from measure import matmul_peak, timed
from parts import PartProfiler, Profile, module_bindings
from PIL import Image
from routes import PARTS, authors_route, pairwise_stage, profiled, score_command

from backbone.checkpoint import load_model
from backbone.config import DGPP_VITL_512
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.doppelganger import encoder_layer
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.core.allocator import keep_freed_memory
from mast3r_sfm_dpp.core.jsonsafe import read_json
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise import precision
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs, parse_graph
from mast3r_sfm_dpp.sfm.scene_graph.retrieval import similarity_matrix

REPO = Path(__file__).resolve().parents[2]
EXAMPLE_IMAGES = REPO / "examples" / "images"
REFERENCE = Path(os.environ.get("MAST3R_REFERENCE_DIR", REPO.parent / "shared" / "reference"))
"""The reference set (its ``manifest.json`` lists the cases), as in the tests."""
TAU = 0.8
PAIRWISE = PairwiseConfig(geometry="all")
"""The pairwise stage's config here: geometry for every pair."""
SMALL = DGPP_VITL_512.with_(enc_depth=2, dec_embed_dim=128, dec_depth=10, dec_num_heads=4)
"""``--model small``: the full-size layout with a 2-block encoder and 128-wide decoders (seconds per run)."""


def example_images(n: int, size: int) -> tuple[list, list[PreprocessedImage]]:
    """The first ``n`` example renders as image files (for the stage) and prepared at ``size``."""
    files = validate_images(discover_images(EXAMPLE_IMAGES))[0][:n]
    pre = PreprocessConfig(size=size)
    return files, [pre.load(f.path) for f in files]


def graph_files(graph: str, args) -> list:
    """The example renders a graph runs on: ``--retrieval-images`` of them for a retrieval graph, else ``--images``."""
    n = args.retrieval_images if parse_graph(graph)[0] == "retrieval" else args.images
    return validate_images(discover_images(EXAMPLE_IMAGES))[0][:n]


def graph_pairs(graph: str, files) -> list[tuple[int, int]]:
    """The pairs of ``graph`` on ``files``; a retrieval graph ranks by the cosine of 32x24 grey thumbnails."""
    sim = None
    if parse_graph(graph)[0] == "retrieval":
        thumbs = [np.asarray(Image.open(f.path).convert("L").resize((32, 24)), np.float64).ravel() for f in files]
        sim = similarity_matrix(np.stack([t - t.mean() for t in thumbs]))
    return make_pairs(len(files), graph, sim=sim)


# ---------------------------------------------------------------------------------------------- tables
def table(title: str, sides: Mapping[str, Profile]) -> None:
    """Seconds, GFLOP and GFLOP/s per part and side, the time outside the parts and the totals."""
    def cell(seconds: float, gflop: float) -> str:
        rate = f"{gflop / seconds:8.1f}" if gflop and seconds > 0 else f"{'-':>8s}"
        return f"{seconds:9.2f} {gflop:9.1f} {rate}" if gflop else f"{seconds:9.2f} {'-':>9s} {rate}"

    print(f"\n{title}")
    print(f"{'':32s}" + "".join(f" | {name:^28s}" for name in sides))
    print(f"{'part':32s}" + f" | {'seconds':>9s} {'GFLOP':>9s} {'GFLOP/s':>8s}" * len(sides))
    names = [p for p in PARTS if any(p in s.parts for s in sides.values())]
    for part in names:
        print(f"{part:32s}" + "".join(f" | {cell(s.parts[part].seconds, s.parts[part].gflop)}"
                                      if part in s.parts else f" | {'':28s}" for s in sides.values()))
    print(f"{'outside the parts':32s}" + "".join(f" | {cell(s.outside, 0)}" for s in sides.values()))
    print(f"{'total (effective rate)':32s}" + "".join(f" | {cell(s.total.wall, s.gflop)}" for s in sides.values()))
    print(f"{'  CPU share of the total':32s}" + "".join(f" | {s.total.share:9.2f}{'':19s}" for s in sides.values()))
    for name, s in sides.items():
        fresh = sorted(((p.fresh_mb, k) for k, p in s.parts.items() if p.fresh_mb >= 1), reverse=True)
        if fresh:
            print(f"  memory touched fresh (page faults), {name}: " + ", ".join(f"{k} {mb:.0f} MiB" for mb, k in fresh))


def comparison(ours: Profile, theirs: Profile, label: str) -> None:
    ratio, cap = theirs.total.wall / ours.total.wall, theirs.gflop / ours.gflop
    print(f"  {label}: {ratio:.2f}x the authors' route; work cap (their GFLOP / ours) {cap:.2f}x; ratio / cap "
          f"{ratio / cap:.2f} = our effective rate / theirs ({ours.rate:.1f} / {theirs.rate:.1f} GFLOP/s)")


@contextlib.contextmanager
def probe_record() -> Iterator[list]:
    """Collects ``(FastModeCheck, seconds)`` of every fast-mode probe while the block runs."""
    record, original = [], precision.check_fast_mode

    def check(*args, **kwargs):
        t, out = timed(lambda: original(*args, **kwargs))
        record.append((out, t.wall))
        return out

    bindings = module_bindings(original)
    for module, name in bindings:
        setattr(module, name, check)
    try:
        yield record
    finally:
        for module, name in bindings:
            setattr(module, name, original)


def fast_report(exact: np.ndarray, fast: np.ndarray, probes: list, t_fast: Profile, t_exact: Profile) -> None:
    dev = np.abs(fast - exact)
    flips = int(((fast >= TAU) != (exact >= TAU)).sum())
    for check, seconds in probes:
        print(f"  fast CPU mode: probe of {check.probed} of {len(exact)} pairs ({seconds:.1f} s, both precisions), "
              f"max deviation {check.max_deviation:.2e}, {'accepted' if check.accepted else 'REFUSED'}")
    within = "within" if dev.max() <= precision.MAX_SCORE_DEVIATION else "ABOVE"
    print(f"  fast CPU mode: {t_exact.total.wall / t_fast.total.wall:.2f}x float32; float32-equivalent rate "
          f"{t_exact.gflop / t_fast.total.wall:.1f} GFLOP/s; max |score - float32| over all {len(exact)} pairs "
          f"{dev.max():.2e} ({within} the bound {precision.MAX_SCORE_DEVIATION}; pair {int(dev.argmax())}), {flips} "
          f"pair(s) change side of tau={TAU}")


# ---------------------------------------------------------------------------------------------- cases
def authors_after(theirs: Profile, args, graph: str, case: str) -> Profile:
    """The authors' route on ``graph`` for ``case`` timed again in a fresh process (its C allocator's defaults,
    unlike ours) after our side; the mean of ``theirs`` (timed before) and that run, with both rates printed."""
    if args.no_authors_after:
        return theirs
    command = [sys.executable, __file__, "--authors-only", case, "--graph", graph, "--model", args.model,
               "--size", str(args.size), "--threads", str(args.threads), "--images", str(args.images),
               "--retrieval-images", str(args.retrieval_images)]
    for flag, value in (("--budget", args.budget), ("--naive-pairs", args.naive_pairs)):
        command += [flag, str(value)] if value is not None else []
    run = subprocess.run(command, capture_output=True, text=True, check=True)
    after = Profile.from_json(json.loads(run.stdout.strip().splitlines()[-1]))
    print(f"  authors' route ({case}): {theirs.rate:.1f} GFLOP/s before our side, {after.rate:.1f} after it "
          f"(fresh process); compared below as the mean of both")
    return (theirs + after).scaled(0.5)


def score_case(model, files, pairs, args, profiler: PartProfiler, authors: tuple, graph: str) -> None:
    """Ours (float32 and fast mode) on ``pairs``, beside ``authors`` (what :func:`authors_route` returned, timed
    again after ours: :func:`authors_after`)."""
    names = [f.name for f in files]
    ours, exact = profiled(profiler, score_command(model, EXAMPLE_IMAGES, names, pairs, args.size))
    theirs, naive, _ = authors
    label = f"authors' route ({len(naive)} pairs timed)"
    sides = {"score, float32": ours, label: theirs}
    if not args.skip_fast:
        with probe_record() as probes:
            fast_profile, fast = profiled(profiler, score_command(model, EXAMPLE_IMAGES, names, pairs, args.size,
                                                                  ["--fast-cpu"]), flops=False)
        sides["score, fast CPU mode (int8)"] = fast_profile
    theirs = sides[label] = authors_after(theirs, args, graph, "score")
    table(f"score on {len(pairs)} pairs", sides)
    comparison(ours, theirs, "score, float32")
    diff = np.abs(exact[:len(naive)] - naive).max()
    print(f"  max |score - authors' route| on the {len(naive)} timed pairs: {diff:.1e}")
    if not args.skip_fast:
        fast_report(exact, fast, probes, fast_profile, ours)


def pairwise_case(model, files, pairs, args, profiler: PartProfiler, authors: tuple, graph: str) -> None:
    """Our pairwise stage on ``pairs``, beside ``authors`` (what :func:`authors_route` returned with its config,
    timed again after ours)."""
    ours, arts = profiled(profiler, pairwise_stage(model, files, pairs, PAIRWISE, PreprocessConfig(size=args.size)))
    theirs, _, naive = authors
    theirs = authors_after(theirs, args, graph, "pairwise")
    table(f"pairwise stage (geometry for every pair) on {len(pairs)} pairs",
          {"pairwise stage, float32": ours, f"authors' route ({len(naive)} pairs timed)": theirs})
    comparison(ours, theirs, "pairwise stage")
    mine = arts[:len(naive)]
    print(f"  on the {len(naive)} timed pairs: max |score diff| "
          f"{max(abs(a.score - b.score) for a, b in zip(mine, naive)):.1e}; matches "
          f"{sum(len(a.geometry['xy_i']) for a in mine)} (ours) vs {sum(len(a.geometry['xy_i']) for a in naive)}")


def authors_case(model, files, pairs, args, profiler: PartProfiler, case: str) -> tuple:
    """The authors' route on ``pairs`` for ``case`` ('score', or 'pairwise' with the pairwise stage's config)."""
    return authors_route(model, files, pairs, PreprocessConfig(size=args.size), profiler, args.budget,
                         args.naive_pairs, PAIRWISE if case == "pairwise" else None)


def authors_cases(model, files, pairs, args, profiler: PartProfiler) -> dict[str, tuple]:
    """The authors' route on ``pairs``: for the ``score`` case and the pairwise stage's, unless skipped."""
    skipped = {"score": args.skip_score, "pairwise": args.skip_pairwise}
    return {case: authors_case(model, files, pairs, args, profiler, case) for case, skip in skipped.items()
            if not skip}


# ---------------------------------------------------------------------------------------------- deviation
def reference_scores(variants: Mapping[str, dict]) -> dict[str, dict[str, float]]:
    """Four-vote score of each reference pair (every case of the manifest, tiny reference checkpoint) per variant
    (keyword arguments of ``score_pairs``), with the official score under 'official', keyed ``'NAME at SIZE'``;
    empty without the reference set."""
    if not (REFERENCE / "manifest.json").is_file():
        return {}
    manifest = read_json(REFERENCE / "manifest.json", "reference manifest")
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


@torch.inference_mode()
def attention_kernels(model, image: PreprocessedImage) -> None:
    """SDPA backends on the model's attention shapes, and the DG head's two layer implementations."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    tok, pos = model.encode(image.img, torch.as_tensor(image.true_shape))
    list1, _ = model.decode(tok, pos, tok, pos)
    n, c = list1[0].shape[1], model.config
    shapes = {"encoder self-attention": (2, c.enc_num_heads, n, c.enc_embed_dim // c.enc_num_heads),
              "decoder attention": (2, c.dec_num_heads, n, c.dec_embed_dim // c.dec_num_heads),
              "DG head attention (4N tokens)": (2, 8, 4 * n, c.dec_embed_dim // 8)}
    print("\nattention kernels (seconds per call):")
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
    seq = model.head3.token_sequence(list1)
    layer = model.head3.transformer_encoder.layers[0]
    t_fused, ref = timed(lambda: layer(seq))
    t_sdpa, ours = timed(lambda: encoder_layer(layer, seq))
    print(f"  DG layer: fused TransformerEncoderLayer kernel {t_fused.wall:.3f} s (share {t_fused.share:.2f}), "
          f"SDPA layer (used) {t_sdpa.wall:.3f} s (share {t_sdpa.share:.2f}), max |diff| "
          f"{(ref - ours).abs().max().item():.1e}")


# ---------------------------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="224, swin-1 on 3 images and retrieval-1-2 on 4")
    parser.add_argument("--model", choices=("full", "small"), default="full")
    parser.add_argument("--graph", action="append", help="graph string (repeatable); default swin-2 and "
                                                         "retrieval-1-10")
    parser.add_argument("--images", type=int, default=6, help="images of the non-retrieval graphs (default 6)")
    parser.add_argument("--retrieval-images", type=int, default=12, help="images of retrieval graphs (default 12)")
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--budget", type=float, default=None,
                        help="seconds of the authors' pair loop per case; the timed pairs are extrapolated")
    parser.add_argument("--naive-pairs", type=int, default=None, help="at most N pairs of the authors' loop per case")
    parser.add_argument("--skip-fast", action="store_true")
    parser.add_argument("--skip-pairwise", action="store_true")
    parser.add_argument("--skip-score", action="store_true", help="only the pairwise stage")
    parser.add_argument("--no-authors-after", action="store_true",
                        help="time the authors' route before our side only (not again after it)")
    parser.add_argument("--authors-only", choices=("score", "pairwise"),
                        help="only the authors' route of this case on the first graph, its profile printed as JSON "
                             "(the run after our side)")
    parser.add_argument("--kernels", action="store_true", help="also compare the attention kernels")
    parser.add_argument("--default-allocator", action="store_true",
                        help="run our side under the C allocator's defaults too (the command line keeps freed large "
                             "blocks for reuse)")
    args = parser.parse_args()
    if args.quick:
        args.size, args.images, args.retrieval_images = 224, 3, 4
        args.graph = args.graph or ["swin-1", "retrieval-1-2"]
    args.graph = args.graph or ["swin-2", "retrieval-1-10"]
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    start = time.perf_counter()
    model = random_model(DGPP_VITL_512 if args.model == "full" else SMALL)
    if args.authors_only:
        files = graph_files(args.graph[0], args)
        profile, _, _ = authors_case(model, files, graph_pairs(args.graph[0], files), args, PartProfiler(),
                                     args.authors_only)
        print(json.dumps(profile.to_json()))
        return
    peak, t_peak = matmul_peak()
    print(f"{'DGPP_VITL_512' if args.model == 'full' else 'small network'} (random weights, built in "
          f"{time.perf_counter() - start:.0f} s), {args.threads} threads; float32 matmul peak {peak:.0f} GFLOP/s "
          f"(CPU share {t_peak.share:.2f})")
    profiler = PartProfiler()
    cases = []
    for graph in args.graph:
        files = graph_files(graph, args)
        cases.append((graph, files, graph_pairs(graph, files)))
    # the authors' route first, under the C allocator's defaults (their scripts' process); then ours as our command
    # line runs (its entry point keeps freed large blocks for reuse: mast3r_sfm_dpp.core.allocator)
    authors = {}
    for graph, files, pairs in cases:
        print(f"timing the authors' route on {graph} ...", flush=True)
        authors[graph] = authors_cases(model, files, pairs, args, profiler)
    kept = not args.default_allocator and keep_freed_memory()
    print(f"allocator for our side: {'large blocks kept for reuse (as the command line)' if kept else 'default'}")
    for graph, files, pairs in cases:
        h, w = PreprocessConfig(size=args.size).load(files[0].path).shape
        print(f"\n=== graph {graph}: {len(pairs)} pairs of {len(files)} images at {w}x{h} "
              f"({2 * len(pairs) / len(files):.1f} pairs per image)")
        for name, case in (("score", score_case), ("pairwise", pairwise_case)):
            if name in authors[graph]:  # the cases not skipped
                case(model, files, pairs, args, profiler, authors[graph][name], graph)
    if not args.skip_fast:
        print()
        reference_deviation()
    if args.kernels:
        attention_kernels(model, PreprocessConfig(size=args.size).load(discover_images(EXAMPLE_IMAGES)[0].path))


if __name__ == "__main__":
    main()
