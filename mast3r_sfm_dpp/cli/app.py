"""Command-line entry point: ``python -m mast3r_sfm_dpp <command> ...``.

Each sub-command lives in :mod:`mast3r_sfm_dpp.cli` as a module with ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; the CLI is a thin layer over library calls.
"""
from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import sys

from mast3r_sfm_dpp.cli.options import add_deprecated_aliases
from mast3r_sfm_dpp.cli.outputs import check_outputs
from mast3r_sfm_dpp.core import __version__
from mast3r_sfm_dpp.core.errors import UserError

# command name -> module in mast3r_sfm_dpp.cli
COMMANDS: dict[str, str] = {
    "run": "run",
    "score": "score",
    "pairwise": "pairwise",
    "align": "align",
    "train": "train",
    "evaluate": "evaluate",
    "geo-eval": "geo_eval",
    "mine-pairs": "mine_pairs",
    "colmap": "colmap",
    "filter-db": "filter_db",
    "view": "view",
    "weights": "weights",
}

log = logging.getLogger("mast3r_sfm_dpp")


def _available_commands(only: str | None = None) -> dict[str, object]:
    """Command modules by name; with ``only``, just that one (keeps start-up cheap, e.g. per torchrun rank)."""
    names = [only] if only is not None else list(COMMANDS)
    return {name: importlib.import_module(f"mast3r_sfm_dpp.cli.{COMMANDS[name]}") for name in names}


class OneLineErrors(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit code 2), like every other user error."""

    def error(self, message: str):
        self.exit(2, f"error: {self.prog}: {message} (see --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = OneLineErrors(
        prog="python -m mast3r_sfm_dpp",
        description="Doppelganger-robust 3D reconstruction: MASt3R-SfM with the Doppelgangers++ edge filter. "
        "A pair is kept iff its score >= tau (higher tau = stricter).",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _add_verbosity(parser, default=False)
    common = argparse.ArgumentParser(add_help=False)
    _add_verbosity(common, default=argparse.SUPPRESS)  # also accepted after the command name
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _available_commands(only).items():
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, parents=[common], allow_abbrev=False)
        mod.add_arguments(p)
        add_deprecated_aliases(p)  # the previous release's spellings of the hand-written options too
        p.set_defaults(_run=mod.run)
    return parser


def _add_verbosity(parser: argparse.ArgumentParser, default) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    group.add_argument("-q", "--quiet", action="store_true", default=default,
                       help="warnings and errors only, no progress bars")


def configure_logging(verbose: bool, quiet: bool) -> None:
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not ("-q" in argv or "--quiet" in argv):
        return _main(argv)
    # tqdm reads TQDM_DISABLE when it is imported, i.e. with the command modules that _main imports; restored
    # afterwards, so that a caller's later subprocesses do not inherit it
    before = os.environ.get("TQDM_DISABLE")
    os.environ["TQDM_DISABLE"] = "1"
    try:
        return _main(argv)
    finally:
        if before is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = before


def _main(argv: list[str]) -> int:
    chosen = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(chosen if chosen in COMMANDS else None)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 1
    configure_logging(args.verbose, args.quiet)
    try:
        check_outputs(args.command, args)
        return int(args._run(args) or 0)
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except OSError as exc:  # disk full, permissions, ...: what and where, not a traceback (-v shows it)
        if args.verbose:
            raise
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return UserError.exit_code
    except KeyboardInterrupt:
        print("interrupted; finished work is kept on disk and a rerun resumes", file=sys.stderr)
        return 130


def os_error_message(exc: OSError) -> str:
    """One line for an operating-system error (disk full, no permission, ...): the file and the system's reason."""
    where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None) or "a file operation"
    reason = f"{exc.strerror} (errno {errno.errorcode.get(exc.errno, exc.errno)})" if exc.strerror else str(exc)
    return f"{where}: {reason}"


if __name__ == "__main__":
    sys.exit(main())
