"""``align OUT``: filter -> align -> export again from the artefacts of an earlier ``pairwise``/``run`` folder.

No network: try another tau or alignment level in seconds to minutes. Library:
:func:`mast3r_sfm_dpp.sfm.pipeline.align_output`.
"""
from __future__ import annotations

import argparse

from mast3r_sfm_dpp.cli.common import (
    ALIGN_OPTIONS,
    EXPORT_OPTIONS,
    FILTER_OPTIONS,
    KNOWN_CAMERA_OPTIONS,
    MASK_OPTIONS,
    add_option_groups,
    run_config,
)
from mast3r_sfm_dpp.cli.run import print_summary
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pipeline import RunManifest, align_output

HELP = "re-filter, re-align and re-export an output folder from its pair artefacts (no network)"
OPTIONS = {"doppelganger filter": FILTER_OPTIONS, "masks": MASK_OPTIONS, "known cameras": KNOWN_CAMERA_OPTIONS,
           "alignment": ALIGN_OPTIONS,
           "export": EXPORT_OPTIONS}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="output folder of an earlier `pairwise` or `run` (its config.json and artefacts/); "
                               "options not given keep the values saved there")
    add_option_groups(p, OPTIONS)


def run(args: argparse.Namespace) -> int:
    layout = OutputLayout(args.out)
    if not layout.config.is_file():
        RunManifest.read(layout.config)  # the clear error, before the folder is locked (or created)
    with folder_lock(layout.root, "align"):  # the saved options are read from a folder nobody is rewriting
        saved = RunManifest.read(layout.config).config
        config = run_config(args, [path for paths in OPTIONS.values() for path in paths], base=saved)
        print_summary(align_output(args.out, config))
    return 0
