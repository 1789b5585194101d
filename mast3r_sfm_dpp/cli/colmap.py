"""``colmap IMAGES --out OUT``: COLMAP SIFT database, Doppelgangers++ filter of its verified pairs, COLMAP mapping."""
from __future__ import annotations

import argparse
import logging
from dataclasses import replace

from mast3r_sfm_dpp.cli.common import (
    add_device_options,
    add_preprocess_options,
    add_tau_option,
    add_vote_option,
    add_weights_option,
    scoring_config,
)
from mast3r_sfm_dpp.cli.options import add_config_options, apply_options
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.integrations.colmap.database import require_pycolmap
from mast3r_sfm_dpp.integrations.colmap.run import (
    ColmapRunConfig,
    run_colmap,
)
from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig, set_colmap_verbosity
from mast3r_sfm_dpp.network import load_network

HELP = ("COLMAP (pycolmap) features and matching, drop verified pairs scored < tau from a copy of the "
        "database, map it with COLMAP")

SIZE_OPTIONS = ["preprocess.size"]
"""The network image size is the only preprocessing option here (the frontend stays the default)."""
COLMAP_OPTIONS = [*(f"colmap.{name}" for name in ("overlap", "max_image_size", "max_num_features", "camera_mode",
                                                   "mapper", "min_model_size", "seed", "num_threads")),
                  "also_unfiltered"]
"""Extraction, matching and mapping (:class:`ColmapConfig` fields of :class:`ColmapRunConfig`)."""
OUTPUT_OPTIONS = ["viewer", "export_splat"]
"""What else is written (:class:`ColmapRunConfig` fields)."""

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
    # which pairs are matched: three fields of ColmapConfig (matcher, pairs_file, scene_graph) as one choice
    how = m.add_mutually_exclusive_group()
    how.add_argument("--matcher", choices=("exhaustive", "sequential"), default=d.matcher,
                     help=f"exhaustive: every pair; sequential: each image with the next --overlap "
                          f"(default: {d.matcher})")
    how.add_argument("--pairs", metavar="PAIRS", help="match only the pairs of this file ('name1 name2' per line)")
    how.add_argument("--graph", "--scene-graph", dest="scene_graph", metavar="GRAPH",
                     help="match only the pairs of a scene graph: complete, swin-N, logwin-N, oneref-K, or "
                          "retrieval-Na-k (our retrieval on the encoder features; no O(N^2) matching)")
    add_config_options(m, ColmapRunConfig, COLMAP_OPTIONS)
    add_config_options(p, ColmapRunConfig, OUTPUT_OPTIONS)
    add_scoring_options(p)


def run_config(args: argparse.Namespace) -> ColmapRunConfig:
    """The configuration the options ask for (its ``weights_id`` is set once the network is loaded)."""
    matcher = "pairs" if args.pairs else "scene-graph" if args.scene_graph else args.matcher
    base = ColmapRunConfig(colmap=ColmapConfig(matcher=matcher, pairs_file=args.pairs, scene_graph=args.scene_graph),
                           scoring=scoring_config(args, SIZE_OPTIONS))
    return apply_options(base, args, COLMAP_OPTIONS + OUTPUT_OPTIONS, only_given=False)


def run(args: argparse.Namespace) -> int:
    prepare(args)
    config = run_config(args)
    with folder_lock(args.out, "colmap"):  # a busy folder stops before the network loads
        model, weights_id = load_network(args.weights, progress=not getattr(args, "quiet", False))
        config = replace(config, weights_id=weights_id)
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
