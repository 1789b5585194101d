"""Options shared by several commands, generated from :class:`~mast3r_sfm_dpp.sfm.pipeline.RunConfig` fields.

The option groups below are lists of dotted ``RunConfig`` fields; their names, types, choices, defaults and
help come from the dataclasses (:mod:`mast3r_sfm_dpp.cli.options`). ``run`` and ``pairwise`` share
:data:`PAIRWISE_OPTIONS` and :data:`FILTER_OPTIONS`; ``align`` adds :data:`ALIGN_OPTIONS` and
:data:`EXPORT_OPTIONS` to the filter options.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from mast3r_sfm_dpp.classifier.scoring import ScoringConfig
from mast3r_sfm_dpp.cli.options import add_config_options, apply_options, given
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, RunManifest

WEIGHTS_OPTIONS = ["weights"]
PREPROCESS_OPTIONS = ["preprocess.size", "preprocess.frontend"]
DEVICE_OPTIONS = ["pairwise.device", "pairwise.batch_size", "pairwise.autocast"]
ENCODING_OPTIONS = ["pairwise.encoding_budget_mb"]
"""Only where the pairwise stage's encoding cache runs (``run``, ``pairwise``): not offered by ``score``,
``evaluate``, ``colmap`` and ``filter-db``, which would ignore it."""
FAST_CPU_OPTIONS = ["pairwise.fast_cpu"]
VOTE_OPTIONS = ["pairwise.vote"]
TAU_OPTIONS = ["tau"]
GRAPH_OPTIONS = ["graph", "pairs_file", "seed"]
PAIRWISE_OPTIONS = [*WEIGHTS_OPTIONS, *GRAPH_OPTIONS, "on_bad_image", *PREPROCESS_OPTIONS, *VOTE_OPTIONS,
                    "pairwise.geometry", "pairwise.precision", *DEVICE_OPTIONS, *ENCODING_OPTIONS, *FAST_CPU_OPTIONS,
                    "timeout_s"]
FILTER_OPTIONS = [*TAU_OPTIONS, "filter_enabled", "min_matches"]
ALIGN_OPTIONS = ["align.level", "align.init", "align.shared_intrinsics", "align.known_intrinsics", "align.niter1",
                 "align.niter2", "align.fine_solver", "align.ba_depth_sigma", "align.ba_refine_pp", "align.known_poses",
                 "align.device", "align.num_threads"]
KNOWN_CAMERA_OPTIONS = ["intrinsics", "poses", "exif_focal_prior"]
MASK_OPTIONS = ["masks"]
VIDEO_OPTIONS = ["video.fps", "video.every", "video.blur_ratio", "video.duplicate_diff", "video.frames"]
EXPORT_OPTIONS = ["conf_threshold", "sparse_only", "glb", "viewer", "clean_depth", "tsdf_voxel", "depth_maps",
                  "export_splat"]


def add_option_groups(p: argparse.ArgumentParser, groups: dict[str, Sequence[str]]) -> None:
    """One argument group per title, each with the generated options of its ``RunConfig`` fields."""
    for title, paths in groups.items():
        add_config_options(p.add_argument_group(title), RunConfig, paths)


def add_config_file_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="start from the configuration of an earlier run (its OUT/config.json); options given "
                        "here override it")


def run_config(args: argparse.Namespace, paths: Sequence[str], base: RunConfig | None = None) -> RunConfig:
    """The run configuration of the command line: ``base`` (or ``--config``, or the defaults) plus the options given."""
    if base is None:
        config_file = getattr(args, "config", None)
        base = RunManifest.read(config_file).config if config_file is not None else RunConfig()
    config = apply_options(base, args, paths)
    if "weights" in paths and given(args, "weights"):  # other weights asked for: the recorded id no longer applies
        config = replace(config, weights_id=None)
    return known_camera_defaults(config, args, paths)


def known_camera_defaults(config: RunConfig, args: argparse.Namespace, paths: Sequence[str]) -> RunConfig:
    """``--poses FILE`` without ``--known-poses`` holds them fixed (``--poses none``: ignored), and known poses
    without ``--fine-solver`` select the bundle adjustment (which uses them); ``--intrinsics none`` without
    ``--known-intrinsics`` estimates the intrinsics again."""
    align = config.align
    if "poses" in paths and given(args, "poses") and not given(args, "align.known_poses"):
        known_poses = "none" if config.poses is None else "fixed"
        solver = "ba" if known_poses != "none" and not given(args, "align.fine_solver") else align.fine_solver
        align = replace(align, known_poses=known_poses, fine_solver=solver)  # one replace: checked together
    if "intrinsics" in paths and given(args, "intrinsics") and config.intrinsics is None \
            and not given(args, "align.known_intrinsics"):
        align = replace(align, known_intrinsics=False)
    return config if align == config.align else replace(config, align=align)


# ---------------------------------------------------------------------- single groups, for the other commands
def add_weights_option(p: argparse.ArgumentParser) -> None:
    add_config_options(p, RunConfig, WEIGHTS_OPTIONS)


def add_tau_option(p: argparse.ArgumentParser) -> None:
    add_config_options(p, RunConfig, TAU_OPTIONS)


def add_fast_cpu_option(p: argparse.ArgumentParser) -> None:
    add_config_options(p, RunConfig, FAST_CPU_OPTIONS)


def add_vote_option(p: argparse.ArgumentParser) -> None:
    add_config_options(p, RunConfig, VOTE_OPTIONS)


def add_device_options(p: argparse.ArgumentParser) -> None:
    add_config_options(p, RunConfig, DEVICE_OPTIONS)


def add_preprocess_options(p: argparse.ArgumentParser, paths: Sequence[str] = PREPROCESS_OPTIONS) -> None:
    """``--size`` and ``--frontend`` (or those of ``paths``)."""
    add_config_options(p, RunConfig, paths)


def add_kept_pairs_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kept-pairs", metavar="FILE", help="also write the kept pairs (score >= tau) as 'name1 name2' "
                                                          "lines, the pairs format of hloc and COLMAP")


def scoring_config(args: argparse.Namespace, paths: Sequence[str] = PREPROCESS_OPTIONS) -> ScoringConfig:
    """The scoring configuration of ``score``, ``colmap`` and ``filter-db``: their tau, vote and device options
    and those of ``paths`` (preprocessing, fast CPU mode), as the ``RunConfig`` fields they are generated from."""
    run = apply_options(RunConfig(), args, [*TAU_OPTIONS, *VOTE_OPTIONS, *DEVICE_OPTIONS, *paths], only_given=False)
    return ScoringConfig(tau=run.tau, preprocess=run.preprocess, pairwise=run.pairwise)
