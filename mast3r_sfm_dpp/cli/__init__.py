"""Command line: ``python -m mast3r_sfm_dpp <command>``; one module per command (``HELP``,
``add_arguments(parser)``, ``run(args) -> int``), each a thin layer over library calls."""
from mast3r_sfm_dpp.cli.app import main

__all__ = ["main"]
