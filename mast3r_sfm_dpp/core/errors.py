"""User-facing errors: the CLI prints their message and exits with their code (no traceback).

:class:`UserError` is defined by the network package (:mod:`backbone.errors`) so that ``backbone/`` needs
nothing from this package; it is the same class here.
"""
from backbone.errors import UserError

__all__ = ["UserError", "NothingToDo"]


class NothingToDo(UserError):
    """The job cannot continue with what it was given (e.g. every edge dropped by the filter)."""

    exit_code = 3


class NothingFound(NothingToDo):
    """Like :class:`NothingToDo`, found before the job wrote any record of it (e.g. COLMAP found no verified
    pair): an output folder keeps its previous results."""
