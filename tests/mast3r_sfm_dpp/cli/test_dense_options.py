"""The dense-output options of ``run`` and ``align`` (``--tsdf``, ``--no-clean-depth``, ``--no-depth-maps``)."""
from __future__ import annotations

from mast3r_sfm_dpp.cli import align as align_cli
from mast3r_sfm_dpp.cli import run as run_cli
from mast3r_sfm_dpp.cli.app import build_parser
from mast3r_sfm_dpp.cli.common import run_config

COMMANDS = {"run": run_cli, "align": align_cli}


def test_run_and_align_options_reach_the_config():
    for command in ("run", "align"):
        paths = [path for paths in COMMANDS[command].OPTIONS.values() for path in paths]
        head = ["run", "imgs", "--out", "o"] if command == "run" else ["align", "o"]
        args = build_parser(command).parse_args([*head, "--tsdf", "0.02", "--no-clean-depth", "--no-depth-maps"])
        cfg = run_config(args, paths)
        assert cfg.tsdf_voxel == 0.02 and cfg.clean_depth is False and cfg.depth_maps is False
        cfg = run_config(build_parser(command).parse_args(head), paths)
        assert cfg.tsdf_voxel is None and cfg.clean_depth is True and cfg.depth_maps is True
