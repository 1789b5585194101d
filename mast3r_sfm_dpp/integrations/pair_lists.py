"""Pair lists of other tools as index pairs: hloc pairs files, COLMAP databases, two-column CSVs.

:func:`read_pair_list` detects the format: a COLMAP database (``.db`` or an SQLite header: every pair with
matches or a two-view geometry), a CSV (``.csv``, or a first data line with a comma: ``image1,image2`` with or
without that header, extra columns ignored), else an hloc / COLMAP pairs file (``name1 name2`` per line).
"""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.pair_columns import current_names
from mast3r_sfm_dpp.integrations.colmap.database import database_pairs
from mast3r_sfm_dpp.sfm.scene_graph.graphs import Pair, read_pairs_file

SQLITE_HEADER = b"SQLite format 3\x00"
CSV_HEADER = ("image1", "image2")


def pair_list_format(path: str | os.PathLike) -> str:
    """``'database'``, ``'csv'`` or ``'pairs'`` (see the module docstring).

    Raises:
        UserError: the file cannot be read.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError as exc:
        raise UserError(f"{path}: cannot read pair list ({exc.strerror or exc})") from None
    if path.suffix.lower() == ".db" or head.startswith(SQLITE_HEADER):
        return "database"
    if path.suffix.lower() == ".csv":
        return "csv"
    first = next((line for line in head.decode("utf-8", "replace").splitlines()
                  if line.strip() and not line.lstrip().startswith("#")), "")
    return "csv" if "," in first else "pairs"


def read_pair_list(path: str | os.PathLike, names: list[str]) -> list[Pair]:
    """The pairs of ``path`` (any format of the module docstring) as sorted index pairs into ``names``.

    Self pairs and duplicates (in either order) are dropped.

    Raises:
        UserError: naming the file (and the line) for a malformed entry or a name not in ``names``.
    """
    path = Path(path)
    kind = pair_list_format(path)
    if kind == "pairs":
        return read_pairs_file(path, names)
    if kind == "database":
        named = [(1, a, b) for a, b in database_pairs(path)]
        return _index_pairs(path, named, names, where=lambda line: f"{path}: pair")
    return _index_pairs(path, _csv_pairs(path), names, where=lambda line: f"{path}:{line}:")


def _csv_pairs(path: Path) -> list[tuple[int, str, str]]:
    """``(line, name1, name2)`` of a two-column CSV (header ``image1,image2`` optional, extra columns ignored:
    a scores CSV or a ``scene_graph.csv`` is a pair list too)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read pair list ({exc})") from None
    out = []
    first = True
    for lineno, row in enumerate(csv.reader(io.StringIO(text)), 1):
        cells = [c.strip() for c in row]
        if not any(cells) or cells[0].startswith("#"):
            continue
        if first and tuple(current_names([c.lower() for c in cells[:2]])) == CSV_HEADER:  # image_i,image_j too
            first = False
            continue
        first = False
        if len(cells) < 2 or not cells[0] or not cells[1]:
            raise UserError(f"{path}:{lineno}: expected 'image1,image2', got {','.join(row)!r}")
        out.append((lineno, cells[0], cells[1]))
    return out


def _index_pairs(path: Path, named: list[tuple[int, str, str]], names: list[str], where) -> list[Pair]:
    index = {name: i for i, name in enumerate(names)}
    pairs = set()
    for lineno, a, b in named:
        for name in (a, b):
            if name not in index:
                raise UserError(f"{where(lineno)} unknown image {name!r} (not among the {len(names)} input images)")
        i, j = index[a], index[b]
        if i != j:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)
