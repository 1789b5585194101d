"""``run``: a folder of photos in, a doppelganger-free reconstruction out (library: ``reconstruct``)."""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    ALIGN_OPTIONS,
    EXPORT_OPTIONS,
    FILTER_OPTIONS,
    PAIRWISE_OPTIONS,
    add_config_file_option,
    add_option_groups,
    run_config,
)
from mast3r_sfm_dpp.sfm.pipeline import RunResult, reconstruct

HELP = "reconstruct a folder of images with the doppelganger filter (keep a pair iff score >= tau)"
OPTIONS = {"pairwise stage": PAIRWISE_OPTIONS, "doppelganger filter": FILTER_OPTIONS,
           "alignment": ALIGN_OPTIONS, "export": EXPORT_OPTIONS}

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images (jpg, png, ...); other files are skipped and listed")
    p.add_argument("--out", required=True, help="output folder; rerunning with the same folder resumes")
    add_config_file_option(p)
    add_option_groups(p, OPTIONS)


def run(args: argparse.Namespace) -> int:
    config = run_config(args, [path for paths in OPTIONS.values() for path in paths])
    result = reconstruct(args.images, args.out, config, progress=not args.quiet)
    if result is not None:  # None: a torchrun rank other than 0
        print_summary(result)
    return 0


def print_summary(result: RunResult) -> None:
    recon = result.reconstruction
    sizes = ", ".join(str(len(c.images)) for c in recon.components)
    print(f"{len(recon.components)} component(s) ({sizes} images), {len(recon.unregistered)} unregistered; "
          f"outputs in {result.out.root}")
