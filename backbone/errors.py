"""Errors the user can fix, for the whole project.

The command line prints the message of a :class:`UserError` and exits with its ``exit_code`` (no
traceback). The network package raises it for bad checkpoints, images and weights names;
:mod:`mast3r_sfm_dpp.core.errors` re-exports it for the pipeline.
"""


class UserError(Exception):
    """Bad input or environment the user can fix (missing file, bad option, offline weights)."""

    exit_code = 2
