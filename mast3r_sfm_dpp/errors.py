"""User-facing errors: the CLI prints their message and exits with their code (no traceback)."""


class UserError(Exception):
    """Bad input or environment the user can fix (missing file, bad option, offline weights)."""

    exit_code = 2


class NothingToDo(UserError):
    """The job cannot continue with what it was given (e.g. every edge dropped by the filter)."""

    exit_code = 3
