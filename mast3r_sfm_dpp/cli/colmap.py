"""``colmap IMAGES --out OUT``: COLMAP SIFT database, Doppelgangers++ filter of its verified pairs, COLMAP mapping."""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    add_device_options,
    add_preprocess_options,
    add_tau_option,
    add_vote_option,
    add_weights_option,
    scoring_config,
)
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.integrations.colmap.database import require_pycolmap
from mast3r_sfm_dpp.integrations.colmap.run import (
    ColmapRunConfig,
    run_colmap,
)
from mast3r_sfm_dpp.integrations.colmap.stages import (
    CAMERA_MODES,
    MAPPERS,
    ColmapConfig,
    set_colmap_verbosity,
)
from mast3r_sfm_dpp.network import load_network

HELP = ("COLMAP (pycolmap) features and matching, drop verified pairs scored < tau from a copy of the "
        "database, map it with COLMAP")

SIZE_OPTIONS = ["preprocess.size"]
"""The network image size is the only preprocessing option here (the frontend stays the default)."""

log = logging.getLogger(__name__)


def add_scoring_options(p: argparse.ArgumentParser) -> None:
    """Classifier options shared with ``filter-db``."""
    add_weights_option(p)
    add_tau_option(p)
    add_vote_option(p)
    add_preprocess_options(p, SIZE_OPTIONS)
    add_device_options(p)




def prepare(args: argparse.Namespace) -> None:
    """Fail fast without pycolmap; COLMAP's own messages follow -v / -q."""
    require_pycolmap()
    set_colmap_verbosity(bool(getattr(args, "verbose", False)), bool(getattr(args, "quiet", False)))


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ColmapConfig()
    p.add_argument("images", help="folder of images")
    p.add_argument("--out", required=True, help="output folder (database.db, scores.csv, database_filtered.db, "
                                                "sparse/0, 1, ..., report.json, ...)")
    m = p.add_argument_group("COLMAP")
    how = m.add_mutually_exclusive_group()
    how.add_argument("--matcher", choices=("exhaustive", "sequential"), default="exhaustive",
                     help="exhaustive: every pair (default); sequential: each image with the next --overlap")
    how.add_argument("--pairs", metavar="PAIRS", help="match only the pairs of this file ('name1 name2' per line)")
    how.add_argument("--graph", "--scene-graph", dest="scene_graph", metavar="GRAPH",
                     help="match only the pairs of a scene graph: complete, swin-N, logwin-N, oneref-K, or "
                          "retrieval-Na-k (our retrieval on the encoder features; no O(N^2) matching)")
    m.add_argument("--overlap", type=int, default=d.overlap, metavar="N",
                   help=f"sequential matching window (default: {d.overlap})")
    m.add_argument("--max-image-size", type=int, default=d.max_image_size, metavar="PX",
                   help=f"SIFT on images downscaled to this long side (default: {d.max_image_size})")
    m.add_argument("--max-features", type=int, default=d.max_num_features, metavar="N",
                   help=f"SIFT features per image (default: {d.max_num_features})")
    m.add_argument("--camera-mode", choices=CAMERA_MODES, default=d.camera_mode,
                   help="auto: images of equal size and EXIF share a camera (default)")
    m.add_argument("--mapper", choices=MAPPERS, default=d.mapper, help="COLMAP mapper (default: incremental)")
    m.add_argument("--min-model-size", type=int, default=d.min_model_size, metavar="N",
                   help=f"discard models with fewer images (default: {d.min_model_size})")
    m.add_argument("--colmap-seed", type=int, default=d.seed, metavar="N",
                   help=f"random seed of COLMAP (default: {d.seed})")
    m.add_argument("--threads", type=int, default=d.num_threads, metavar="N",
                   help="CPU threads of COLMAP (default: -1, all)")
    m.add_argument("--also-unfiltered", action="store_true",
                   help="also map the unfiltered database into OUT/unfiltered, for comparison")
    p.add_argument("--no-viewer", action="store_true", help="do not write viewer.html")
    p.add_argument("--export-splat", action="store_true",
                   help="also write components/NNN/splat/ (undistorted photos, PINHOLE sparse/0, nerfstudio "
                        "transforms.json) for 3DGS, gsplat and nerfstudio")
    add_scoring_options(p)


def run(args: argparse.Namespace) -> int:
    prepare(args)
    matcher = "pairs" if args.pairs else "scene-graph" if args.scene_graph else args.matcher
    colmap = ColmapConfig(matcher=matcher, overlap=args.overlap, pairs_file=args.pairs, scene_graph=args.scene_graph,
                          max_image_size=args.max_image_size, max_num_features=args.max_features,
                          camera_mode=args.camera_mode, mapper=args.mapper, min_model_size=args.min_model_size,
                          seed=args.colmap_seed, num_threads=args.threads)
    scoring = scoring_config(args, SIZE_OPTIONS)
    with folder_lock(args.out, "colmap"):  # a busy folder stops before the network loads
        model, weights_id = load_network(args.weights, progress=not getattr(args, "quiet", False))
        config = ColmapRunConfig(colmap=colmap, scoring=scoring, weights_id=weights_id,
                                 also_unfiltered=args.also_unfiltered, viewer=not args.no_viewer,
                                 export_splat=args.export_splat)
        result = run_colmap(args.images, args.out, model, config, progress=not getattr(args, "quiet", False))
    s = result.summary
    print(f"{s['verified_pairs']} verified pairs: {s['kept_pairs']} kept, {s['dropped_pairs']} dropped "
          f"(score < tau = {s['tau']:g})")
    for label in ("filtered", "unfiltered"):
        if label in s:
            sizes = [m["num_images"] for m in s[label]["models"]]
            print(f"{label}: {len(sizes)} model(s), images per model {sizes}")
    print(f"outputs in {args.out} (sparse/N: COLMAP models; report.json; summary.json)")
    return 0
