"""``run``: a folder of photos in, a doppelganger-free reconstruction out (library: ``pipeline.reconstruct``)."""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    add_bad_image_option,
    add_device_options,
    add_graph_options,
    add_preprocess_options,
    add_tau_option,
    add_vote_option,
    add_weights_option,
    preprocess_from_args,
)
from mast3r_sfm_dpp.sfm.align.config import LEVELS, AlignConfig
from mast3r_sfm_dpp.sfm.export.writer import DEFAULT_CONF_THRESHOLD
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, reconstruct

HELP = "reconstruct a folder of images with the doppelganger filter (keep a pair iff score >= tau)"

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images (jpg, png, ...); other files are skipped and listed")
    p.add_argument("--out", required=True, help="output folder; rerunning with the same folder resumes")
    add_weights_option(p)
    add_tau_option(p)
    p.add_argument("--no-filter", action="store_true", help="keep every pair whatever its score (plain MASt3R-SfM)")
    add_graph_options(p)
    add_preprocess_options(p)
    add_vote_option(p)
    add_device_options(p)
    p.add_argument("--level", choices=LEVELS, default=AlignConfig.level,
                   help=f"alignment level (default {AlignConfig.level})")
    p.add_argument("--shared-intrinsics", action="store_true", help="one focal/principal point for all images")
    p.add_argument("--conf-threshold", type=float, default=DEFAULT_CONF_THRESHOLD,
                   help=f"export dense points with confidence > this (default {DEFAULT_CONF_THRESHOLD})")
    p.add_argument("--sparse-only", action="store_true", help="export sparse points only")
    p.add_argument("--glb", action="store_true", help="also write a GLB scene (points + camera frusta)")
    p.add_argument("--no-clean", action="store_true",
                   help="keep the dense points that another view sees through (no depth clean-up before points.ply)")
    p.add_argument("--tsdf", type=float, default=None, metavar="VOXEL",
                   help="also fuse the depth maps into mesh.ply / mesh.glb on a TSDF grid of this voxel size "
                        "(world units of each component)")
    p.add_argument("--no-depth-maps", action="store_true",
                   help="do not write the per-image depth/confidence maps (components/NNN/depth/)")
    add_bad_image_option(p)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    return RunConfig(
        weights=args.weights, graph=args.graph, pairs_file=args.pairs, tau=args.tau, filter_enabled=not args.no_filter,
        on_bad_image=args.on_bad_image, preprocess=preprocess_from_args(args),
        pairwise=PairwiseConfig(tau=args.tau, vote=args.vote, batch_size=args.batch_size, device=args.device,
                                autocast=args.autocast),
        align=AlignConfig(level=args.level, shared_intrinsics=args.shared_intrinsics),
        conf_threshold=args.conf_threshold, sparse_only=args.sparse_only, glb=args.glb,
        clean_depth=not args.no_clean, tsdf_voxel=args.tsdf, depth_maps=not args.no_depth_maps)


def run(args: argparse.Namespace) -> int:
    result = reconstruct(args.images, args.out, config_from_args(args), progress=not args.quiet)
    if result is None:  # torchrun rank other than 0
        return 0
    recon = result.reconstruction
    sizes = ", ".join(str(len(c.images)) for c in recon.components)
    print(f"{len(recon.components)} component(s) ({sizes} images), {len(recon.unregistered)} unregistered; "
          f"outputs in {result.out.root}")
    return 0
