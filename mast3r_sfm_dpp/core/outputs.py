"""Up-front checks of output paths: every command calls these before any work, so that a run never
computes for minutes and then fails to write its result.
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from mast3r_sfm_dpp.core.errors import UserError


def check_output_folder(path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """``path`` can be used as an output folder: a writable folder, or creatable in a writable one, and not
    inside (or equal to) any of the folders ``inputs``.

    Raises:
        UserError: naming the folder and the problem.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: output folder is a file, not a folder")
    _check_inputs(path, inputs, "output folder")
    _check_writable(path if path.is_dir() else _existing_parent(path), path, "output folder")
    return path


def check_output_file(path: str | os.PathLike, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """``path`` can be written as an output file: not a folder, its folder writable or creatable, and not
    inside any of the folders ``inputs``.

    Raises:
        UserError: naming the file and the problem.
    """
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: output file is a folder")
    _check_inputs(path, inputs, "output file")
    _check_writable(_existing_parent(path), path, "output file")
    return path


def _existing_parent(path: Path) -> Path:
    """The nearest ancestor of ``path`` that exists (a file there makes the path impossible)."""
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    return parent


def _check_writable(folder: Path, path: Path, what: str) -> None:
    if not folder.is_dir():
        raise UserError(f"{path}: {what} is not writable ({folder} is a file, not a folder)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise UserError(f"{path}: {what} is not writable (no write permission in {folder})")


def _check_inputs(path: Path, inputs: Iterable[str | os.PathLike], what: str) -> None:
    target = path.resolve()
    for folder in inputs:
        root = Path(folder).resolve()
        if root.is_dir() and (target == root or root in target.parents):
            raise UserError(f"{path}: {what} is inside the input folder {folder}; choose a path outside it")
