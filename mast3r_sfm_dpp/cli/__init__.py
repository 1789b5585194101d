"""Command line: ``python -m mast3r_sfm_dpp <command>``; one module per command (``HELP``,
``add_arguments(parser)``, ``run(args) -> int``), each a thin layer over library calls."""
from mast3r_sfm_dpp.cli.app import main
from mast3r_sfm_dpp.core.allocator import keep_freed_memory


def entry() -> int:
    """The console script and ``python -m mast3r_sfm_dpp``: a process of its own, so its allocator is set for the
    network's large temporaries (:func:`~mast3r_sfm_dpp.core.allocator.keep_freed_memory`), then :func:`main`.
    In-process callers use :func:`main`, which leaves the process's settings alone."""
    keep_freed_memory()
    return main()


__all__ = ["entry", "main"]
