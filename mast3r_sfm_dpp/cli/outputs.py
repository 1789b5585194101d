"""The output paths of every command, checked before the command runs (:mod:`mast3r_sfm_dpp.core.outputs`)."""
from __future__ import annotations

import argparse

from mast3r_sfm_dpp.core.outputs import check_output_file, check_output_folder

FOLDER, FILE = "folder", "file"

OUTPUTS: dict[str, list[tuple[str, str]]] = {
    "run": [("out", FOLDER)],
    "pairwise": [("out", FOLDER)],
    "score": [("out", FILE), ("kept_pairs", FILE)],
    "train": [("out", FOLDER), ("cache_dir", FOLDER)],
    "evaluate": [("out", FOLDER)],
    "geo-eval": [("out", FOLDER)],
    "mine-pairs": [("out", FILE)],
    "colmap": [("out", FOLDER)],
    "filter-db": [("out", FILE), ("kept_pairs", FILE)],
    "view": [("output", FILE), ("screenshot", FILE)],
    "weights": [("cache_dir", FOLDER)],
}
"""Command -> (argument, kind) of each path it writes; an argument that was not given is not checked."""

INPUT_FOLDERS = ("images",)
"""Arguments naming input folders: no output folder may lie inside one."""


def check_outputs(command: str, args: argparse.Namespace) -> None:
    """Raise :class:`~mast3r_sfm_dpp.core.errors.UserError` if an output path of ``command`` is unusable."""
    inputs = [getattr(args, name) for name in INPUT_FOLDERS if getattr(args, name, None)]
    for name, kind in OUTPUTS.get(command, []):
        value = getattr(args, name, None)
        if value is None:
            continue
        if kind == FOLDER:
            check_output_folder(value, inputs)
        else:
            check_output_file(value)
