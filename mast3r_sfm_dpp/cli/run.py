"""``run``: a folder of photos in, a doppelganger-free reconstruction out (library: ``reconstruct``; the COLMAP back
ends wrap it: :func:`~mast3r_sfm_dpp.integrations.colmap.backend.run_with_backend`)."""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    ALIGN_OPTIONS,
    EXPORT_OPTIONS,
    FILTER_OPTIONS,
    KNOWN_CAMERA_OPTIONS,
    MASK_OPTIONS,
    PAIRWISE_OPTIONS,
    VIDEO_OPTIONS,
    add_config_file_option,
    add_option_groups,
    run_config,
)
from mast3r_sfm_dpp.cli.options import add_config_options, apply_options
from mast3r_sfm_dpp.integrations.colmap.backend import (
    BACKENDS,
    ColmapBackendConfig,
    run_with_backend,
)
from mast3r_sfm_dpp.integrations.colmap.stages import set_colmap_verbosity
from mast3r_sfm_dpp.sfm.pipeline import RunResult, reconstruct

HELP = "reconstruct a folder of images with the doppelganger filter (keep a pair iff score >= tau)"
OPTIONS = {"video input": VIDEO_OPTIONS, "pairwise stage": PAIRWISE_OPTIONS, "doppelganger filter": FILTER_OPTIONS,
           "masks": MASK_OPTIONS, "known cameras": KNOWN_CAMERA_OPTIONS, "alignment": ALIGN_OPTIONS,
           "export": EXPORT_OPTIONS}
MAPPER_OPTIONS = ["mapper"]
"""``--mapper``: the COLMAP mapper, the same option as ``colmap --mapper``."""
COLMAP_OPTIONS = ["database.two_view", "database.camera_model"]
"""The other options of the COLMAP back end (:class:`ColmapBackendConfig` fields), prefixed ``--colmap-``."""

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images (jpg, png, ...; other files are skipped and listed), or a video "
                                  "file (mp4, mov, ...: frames go to OUT/frames, see 'video input')")
    p.add_argument("--out", required=True, help="output folder; rerunning with the same folder resumes")
    add_config_file_option(p)
    add_option_groups(p, OPTIONS)
    group = p.add_argument_group("back end")
    group.add_argument("--backend", choices=BACKENDS, default=BACKENDS[0],
                       help="mast3r: MASt3R-SfM alignment; colmap: COLMAP (pycolmap) maps our matches; both: mast3r "
                            f"into OUT, colmap into OUT/colmap, report.json compares them (default: {BACKENDS[0]})")
    add_config_options(group, ColmapBackendConfig, MAPPER_OPTIONS)
    add_config_options(group, ColmapBackendConfig, COLMAP_OPTIONS, prefix="colmap-")


def run(args: argparse.Namespace) -> int:
    config = run_config(args, [path for paths in OPTIONS.values() for path in paths])
    if args.backend == "mast3r":  # the pipeline alone
        result = reconstruct(args.images, args.out, config, progress=not args.quiet)
    else:
        set_colmap_verbosity(args.verbose, args.quiet)
        colmap = apply_options(ColmapBackendConfig(), args, MAPPER_OPTIONS)
        colmap = apply_options(colmap, args, COLMAP_OPTIONS, prefix="colmap-")
        result = run_with_backend(args.images, args.out, config, args.backend, colmap, progress=not args.quiet)
    if result is not None:  # None: a torchrun rank other than 0
        print_summary(result)
    return 0


def print_summary(result: RunResult) -> None:
    recon = result.reconstruction
    sizes = ", ".join(str(len(c.images)) for c in recon.components)
    print(f"{len(recon.components)} component(s) ({sizes} images), {len(recon.unregistered)} unregistered; "
          f"outputs in {result.out.root}")
