"""``pairwise``: scene graph + pairwise stage into ``OUT/artefacts``, scene-graph record and kept pairs.

Library: :func:`mast3r_sfm_dpp.sfm.pairwise.job.run_pairwise_job` and
:func:`~mast3r_sfm_dpp.sfm.pairwise.job.write_scene_graph`. Runs unchanged under
``torchrun --nproc_per_node=G -m mast3r_sfm_dpp pairwise ...`` (pairs split across the ranks; rank 0
writes the record).
"""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    add_bad_image_option,
    add_device_options,
    add_fast_cpu_option,
    add_graph_options,
    add_preprocess_options,
    add_tau_option,
    add_vote_option,
    add_weights_option,
    preprocess_from_args,
)
from mast3r_sfm_dpp.distributed import DEFAULT_TIMEOUT_S
from mast3r_sfm_dpp.sfm.filter import DEFAULT_MIN_MATCHES, write_scene_graph
from mast3r_sfm_dpp.sfm.pairwise.job import (
    PairwiseJob,
    run_pairwise_job,
)
from mast3r_sfm_dpp.sfm.pairwise.stage import GEOMETRY_POLICIES, PairwiseConfig

HELP = "scene graph + one network pass per pair: artefacts (scores, point maps, matches) and the scene-graph record"

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images")
    p.add_argument("--out", required=True,
                   help="output folder: artefacts/, scene_graph.json/.csv, pairs.txt (kept edges); a rerun resumes")
    add_graph_options(p)
    add_weights_option(p)
    add_tau_option(p)
    add_vote_option(p)
    p.add_argument("--geometry", choices=GEOMETRY_POLICIES, default=PairwiseConfig.geometry,
                   help="which pairs get point maps and matches: kept (score >= tau; default), all, none")
    p.add_argument("--min-matches", type=int, default=DEFAULT_MIN_MATCHES,
                   help=f"the record drops kept pairs with fewer matches (default {DEFAULT_MIN_MATCHES})")
    p.add_argument("--seed", type=int, default=0, help="seed of the retrieval graph's first key image (default 0)")
    add_bad_image_option(p)
    add_preprocess_options(p)
    add_device_options(p)
    add_fast_cpu_option(p)
    p.add_argument("--dist-timeout", type=float, default=DEFAULT_TIMEOUT_S / 3600, metavar="HOURS",
                   help="torchrun only: how long ranks wait for each other (default %(default)g h)")


def job_from_args(args: argparse.Namespace) -> PairwiseJob:
    """The :class:`PairwiseJob` of the command line."""
    stage = PairwiseConfig(tau=args.tau, vote=args.vote, geometry=args.geometry, batch_size=args.batch_size,
                           device=args.device, autocast=args.autocast, fast_cpu=args.fast_cpu)
    return PairwiseJob(images=args.images, out=args.out, weights=args.weights, graph=args.graph,
                       pairs_file=args.pairs, preprocess=preprocess_from_args(args), pairwise=stage,
                       on_bad_image=args.on_bad_image, seed=args.seed, progress=not args.quiet,
                       timeout_s=args.dist_timeout * 3600)


def run(args: argparse.Namespace) -> int:
    output = run_pairwise_job(job_from_args(args))
    if output is None:  # a rank other than 0 under torchrun: rank 0 writes the outputs
        return 0
    graph = write_scene_graph(output, args.out, args.tau, args.min_matches)
    s = output.stats
    sizes = ", ".join(str(len(c)) for c in graph.components) or "none"
    print(f"{len(output.images)} images, {len(output.pairs)} pairs ({output.graph}): {s.computed} computed, "
          f"{s.loaded} already on disk, {s.with_geometry} new with geometry; {sum(graph.kept)} kept at "
          f"tau={args.tau:g}; components: {sizes}; {len(graph.isolated)} isolated; outputs in {args.out}")
    return 0
