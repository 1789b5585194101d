"""``pairwise``: scene graph + pairwise stage into ``OUT/artefacts``, the scene-graph record and the run manifest.

Library: :func:`mast3r_sfm_dpp.sfm.pipeline.run_pairwise`. Runs unchanged under
``torchrun --nproc_per_node=G -m mast3r_sfm_dpp pairwise ...`` (pairs split across the ranks; rank 0
writes the record). ``align OUT`` continues from the folder it writes.
"""
from __future__ import annotations

import argparse
import logging

from mast3r_sfm_dpp.cli.common import (
    FILTER_OPTIONS,
    KNOWN_CAMERA_OPTIONS,
    MASK_OPTIONS,
    PAIRWISE_OPTIONS,
    VIDEO_OPTIONS,
    add_config_file_option,
    add_option_groups,
    run_config,
)
from mast3r_sfm_dpp.sfm.filter import SceneGraphRecord
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pipeline import run_pairwise

HELP = "scene graph + one network pass per pair: artefacts (scores, point maps, matches) and the scene-graph record"
OPTIONS = {"pairwise stage": PAIRWISE_OPTIONS, "doppelganger filter (for the record)": FILTER_OPTIONS,
           "masks": MASK_OPTIONS, "known cameras (for a later align)": KNOWN_CAMERA_OPTIONS,
           "video input": VIDEO_OPTIONS}

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of images, or a video file (frames go to OUT/frames)")
    p.add_argument("--out", required=True,
                   help="output folder: artefacts/, scene_graph.json/.csv, pairs.txt (kept edges), config.json; "
                        "a rerun resumes")
    add_config_file_option(p)
    add_option_groups(p, OPTIONS)


def run(args: argparse.Namespace) -> int:
    config = run_config(args, [path for paths in OPTIONS.values() for path in paths])
    output = run_pairwise(args.images, args.out, config, progress=not args.quiet)
    if output is None:  # a rank other than 0 under torchrun: rank 0 writes the outputs
        return 0
    record = SceneGraphRecord.read_json(OutputLayout(args.out).scene_graph_json)
    s = output.stats
    sizes = ", ".join(str(len(c)) for c in record.components) or "none"
    kept = sum(e.kept for e in record.edges)
    print(f"{len(output.images)} images, {len(output.pairs)} pairs ({output.graph}): {s.computed} computed, "
          f"{s.loaded} already on disk, {s.with_geometry} new with geometry; {kept} kept at "
          f"tau={config.tau:g}; {len(record.components)} component(s) ({sizes} images); "
          f"{len(record.isolated)} isolated; outputs in {args.out}")
    return 0
