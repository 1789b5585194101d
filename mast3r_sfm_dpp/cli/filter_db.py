"""``filter-db DATABASE --out filtered.db``: a copy of a COLMAP database without the pairs scored < tau."""
from __future__ import annotations

import argparse

from mast3r_sfm_dpp.cli.colmap import SIZE_OPTIONS, add_scoring_options, prepare
from mast3r_sfm_dpp.cli.common import add_kept_pairs_option, scoring_config
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.integrations.colmap.run import filter_db
from mast3r_sfm_dpp.network import load_network
from mast3r_sfm_dpp.sfm.scene_graph.graphs import write_pairs_file

HELP = ("copy a COLMAP database without the verified pairs whose Doppelgangers++ score is < tau "
        "(the original is never modified)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("database", help="COLMAP database (.db) with verified pairs (two_view_geometries)")
    p.add_argument("--out", required=True, help="filtered copy to write (must differ from DATABASE)")
    p.add_argument("--images", help="image folder the database was built from (needed unless --scores)")
    p.add_argument("--scores", metavar="CSV",
                   help="reuse a scores CSV (columns image1, image2, score; e.g. from 'score' or 'colmap') instead "
                        "of running the network; pairs missing from it are kept")
    add_kept_pairs_option(p)
    add_scoring_options(p)


def run(args: argparse.Namespace) -> int:
    prepare(args)
    model = None
    if args.scores is None:
        if args.images is None:
            raise UserError("filter-db needs --images (to score the pairs) or --scores (a scores CSV)")
        model, _ = load_network(args.weights, progress=not getattr(args, "quiet", False))
    result = filter_db(args.database, args.out, scoring_config(args, SIZE_OPTIONS), scores_csv=args.scores,
                       images=args.images, model=model, progress=not getattr(args, "quiet", False))
    if args.kept_pairs:
        write_pairs_file(args.kept_pairs, [(p.image1, p.image2) for p in result.kept])
    print(f"{args.out}: {len(result.kept)} verified pairs kept, {len(result.dropped)} dropped (score < {args.tau:g})")
    return 0
