"""``geo-eval RECON --geotags tags.csv | --from-exif IMAGES``: inlier ratio of camera centres vs geotags."""
from __future__ import annotations

import argparse
from pathlib import Path

from mast3r_sfm_dpp.cli.options import add_config_options, apply_options
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.geo.evaluate import REPORT_JSON, REPORT_PNG, geo_eval
from mast3r_sfm_dpp.geo.geotags import read_geotags_csv, read_geotags_exif
from mast3r_sfm_dpp.geo.sim3 import Sim3RansacConfig
from mast3r_sfm_dpp.sfm.layout import OutputLayout

HELP = "geo-evaluate a reconstruction: Sim(3) RANSAC of camera centres onto geotags, weighted inlier ratio"
RANSAC_OPTIONS = ["threshold", "max_iterations", "seed"]
"""The :class:`Sim3RansacConfig` fields of the command."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recon", type=Path, metavar="RECON",
                        help="a `run` output folder, a COLMAP sparse model, or a folder of numbered models "
                             "(0/, 1/, ...)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--geotags", type=Path, metavar="CSV",
                        help="geotags as CSV name,lat,lon[,alt] (WGS84 degrees, metres)")
    source.add_argument("--from-exif", type=Path, metavar="IMAGES",
                        help="read geotags from the EXIF GPS of the images in this folder")
    add_config_options(parser, Sim3RansacConfig, RANSAC_OPTIONS)
    parser.add_argument("--out", type=Path, default=None, metavar="DIR",
                        help=f"output folder for {REPORT_JSON} and {REPORT_PNG} "
                             "(default: RECON/geo for a `run` output folder)")


def run(args: argparse.Namespace) -> int:
    if not args.recon.is_dir():
        raise UserError(f"{args.recon}: reconstruction folder not found")
    out = args.out
    if out is None:
        layout = OutputLayout(args.recon)
        if not layout.is_output_folder():
            raise UserError(f"{args.recon}: not a `run` output folder; say where to write with --out DIR")
        out = layout.geo_eval.parent
    if args.threshold <= 0:
        raise UserError(f"--threshold must be positive, got {args.threshold}")
    if args.max_iterations < 1:
        raise UserError(f"--max-iterations must be at least 1, got {args.max_iterations}")
    geotags = read_geotags_csv(args.geotags) if args.geotags else read_geotags_exif(args.from_exif)
    config = apply_options(Sim3RansacConfig(), args, RANSAC_OPTIONS)
    evaluation = geo_eval(args.recon, geotags, out, config)
    for comp in evaluation.components:
        state = (f"{comp.num_inliers}/{comp.num_geotagged} inliers" if comp.evaluated
                 else f"not evaluated ({comp.reason})")
        print(f"component {comp.label}: {comp.num_images} images, {state}")
    print(f"weighted inlier ratio: {evaluation.weighted_inlier_ratio:.4f} (threshold {evaluation.threshold:g} m); "
          f"{len(evaluation.unregistered_geotagged)} geotagged image(s) not registered")
    print(f"report: {Path(out) / REPORT_JSON}, {Path(out) / REPORT_PNG}")
    return 0
