"""``score``: Doppelgangers++ scores for a pair list (or all pairs of a folder) into a CSV."""
from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from itertools import combinations

from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.classifier.scoring import write_scores_csv
from mast3r_sfm_dpp.cli.common import (
    FAST_CPU_OPTIONS,
    PREPROCESS_OPTIONS,
    add_device_options,
    add_fast_cpu_option,
    add_kept_pairs_option,
    add_preprocess_options,
    add_tau_option,
    add_vote_option,
    add_weights_option,
    scoring_config,
)
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.distributed import distributed_session
from mast3r_sfm_dpp.integrations.pair_lists import read_pair_list
from mast3r_sfm_dpp.network import load_network
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.scene_graph.graphs import write_pairs_file

HELP = "score image pairs with the Doppelgangers++ classifier (CSV out; keep iff score >= tau)"
ALL_PAIRS_WARNING = 300

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images")
    p.add_argument("--pairs", metavar="PAIRS",
                   help="pair list (names relative to IMAGES): an hloc/COLMAP pairs file ('name1 name2' per line), "
                        "a COLMAP database (.db: every pair with matches or two-view geometry) or a two-column CSV "
                        "(image1,image2; header optional); default: every pair of the folder")
    add_kept_pairs_option(p)
    p.add_argument("--out", required=True, help="CSV to write (atomically at the end); scored pairs are cached in "
                                                "OUT.cache as they finish, so a rerun resumes")
    add_weights_option(p)
    add_tau_option(p)
    add_vote_option(p)
    add_device_options(p)
    add_fast_cpu_option(p)
    add_preprocess_options(p)


def run(args: argparse.Namespace) -> int:
    config = scoring_config(args, PREPROCESS_OPTIONS + FAST_CPU_OPTIONS)  # checks them
    files = discover_images(args.images)
    names = [f.name for f in files]
    if args.pairs:
        pairs = read_pair_list(args.pairs, names)
        if not pairs:
            raise UserError(f"{args.pairs}: the pair list is empty")
    else:
        if len(files) > ALL_PAIRS_WARNING:
            log.warning("scoring all %d pairs of %d images; pass --pairs to score a subset",
                        len(files) * (len(files) - 1) // 2, len(files))
        pairs = list(combinations(range(len(files)), 2))
    used = sorted({i for p in pairs for i in p})
    with stage_timer("images"):
        validate_images([files[i] for i in used], on_error="fail", preprocess=config.preprocess)
    paths = [f.path for f in files]
    with distributed_session(args.device) as session:  # one process unless started by torchrun
        with stage_timer("network"):
            model, wid = load_network(args.weights, progress=not args.quiet)
        on_device = replace(config, pairwise=replace(config.pairwise, device=str(session.device)))
        precision = "int8" if config.pairwise.fast_cpu else config.pairwise.autocast  # fast-mode scores: cached apart
        producer = ScoreCache.producer_id(wid, config.preprocess, precision)
        cache = ScoreCache.beside(args.out, producer, session.info.rank)
        with stage_timer("scoring"):
            scores = session.map_pairs(pairs, lambda share: on_device.score(
                paths, share, model, names=names, progress=session.is_main and not args.quiet, cache=cache))
    if not session.is_main:
        return 0
    write_scores_csv(args.out, scores)
    if args.kept_pairs:
        write_pairs_file(args.kept_pairs, [(s.image1, s.image2) for s in scores if s.keep])
    kept = sum(s.keep for s in scores)
    log.info("wrote %s: %d pairs, %d kept at tau=%.3g", args.out, len(scores), kept, args.tau)
    return 0
