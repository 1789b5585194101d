"""The COLMAP database as SQLite: read the verified pairs, write a filtered copy (never in place)."""
from __future__ import annotations

import logging
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import closing, contextmanager
from dataclasses import dataclass
from pathlib import Path

from heads.vote import keep
from mast3r_sfm_dpp.core.errors import UserError

log = logging.getLogger(__name__)


INSTALL_HINT = "pip install '.[colmap]' (or: pip install pycolmap)"


# ---------------------------------------------------------------------------------------------- database
def require_pycolmap():
    """The pycolmap module; :class:`UserError` with the install command when it is missing."""
    try:
        import pycolmap
    except ImportError:
        raise UserError(f"COLMAP integration needs pycolmap, which is not installed: {INSTALL_HINT}") from None
    return pycolmap


@dataclass(frozen=True)
class VerifiedPair:
    """A pair of a COLMAP database with a verified two-view geometry (at least one inlier match)."""

    image1: str
    """The first name in sort order (image ids follow the names)."""
    image2: str
    image_id1: int
    image_id2: int
    num_inliers: int

    @property
    def key(self) -> frozenset:
        """Unordered pair of names (the key of :func:`mast3r_sfm_dpp.classifier.scoring.read_scores_csv`)."""
        return frozenset((self.image1, self.image2))


@dataclass
class DatabaseContents:
    """What :func:`read_database` reads: image names and verified pairs."""

    names: dict[int, str]
    """Image id -> name (relative to the image folder)."""
    pairs: list[VerifiedPair]
    """Verified pairs, sorted by names."""


SIDECARS = ("-wal", "-journal")
"""SQLite files beside a database that can hold committed or unfinished writes (COLMAP uses WAL mode)."""


def _check_database(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: COLMAP database not found")
    return path


def _check_output(database: str | os.PathLike, out: str | os.PathLike) -> tuple[Path, Path]:
    database, out = _check_database(Path(database)), Path(out)
    if out.resolve() == database.resolve():
        raise UserError(f"{out}: the filtered database must not overwrite the original")
    return database, out


def copy_database(src: Path, dst: Path) -> None:
    """Byte copy of a database and of its ``-wal`` / ``-journal`` files (SQLite replays them in the copy)."""
    shutil.copyfile(src, dst)
    for suffix in SIDECARS:
        side = Path(f"{src}{suffix}")
        if side.is_file():
            log.warning("%s has a %s file (a program may still be writing it); copied along", src, suffix)
            shutil.copyfile(side, f"{dst}{suffix}")


def _remove_database(path: Path) -> None:
    for suffix in ("", *SIDECARS, "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


@contextmanager
def scratch_copy(database: str | os.PathLike) -> Iterator[Path]:
    """A temporary byte copy of ``database`` (removed afterwards): pycolmap opens only the copy."""
    database = _check_database(Path(database))
    with tempfile.TemporaryDirectory(prefix="mast3r_colmap_") as tmp:
        copy = Path(tmp) / database.name
        copy_database(database, copy)
        yield copy


COLMAP_TABLES = ("cameras", "images", "matches", "two_view_geometries")
"""Tables every COLMAP database has (pycolmap would silently create them in a file that lacks them)."""


def _check_tables(path: Path, source: Path) -> None:
    """Raise :class:`UserError` naming ``source`` unless ``path`` is an SQLite file with the COLMAP tables."""
    try:
        with closing(sqlite3.connect(f"{path.absolute().as_uri()}?mode=ro", uri=True)) as con:
            tables = {row[0] for row in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    except sqlite3.Error as exc:
        raise UserError(f"{source}: not a readable COLMAP database (SQLite: {exc})") from None
    missing = [t for t in COLMAP_TABLES if t not in tables]
    if missing:
        raise UserError(f"{source}: not a readable COLMAP database (no table {', '.join(missing)}; tables: "
                        f"{', '.join(sorted(tables)) or 'none'})")


@contextmanager
def _open(path: Path, source: Path):
    """pycolmap's database ``path`` (a copy of ``source``, which the messages name)."""
    pycolmap = require_pycolmap()
    _check_tables(path, source)
    try:
        db = pycolmap.Database.open(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeErrors for files that are not databases
        raise UserError(f"{source}: not a readable COLMAP database ({exc})") from None
    try:
        yield db
    finally:
        db.close()


def _read_open(db) -> DatabaseContents:
    pycolmap = require_pycolmap()
    names = {int(im.image_id): im.name for im in db.read_all_images()}
    unusable = {pycolmap.TwoViewGeometryConfiguration.UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE}
    pairs = []
    for pair_id, geometry in zip(*db.read_two_view_geometries()):
        id1, id2 = (int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))
        if geometry.config in unusable or len(geometry.inlier_matches) == 0:
            continue
        if names[id1] > names[id2]:
            id1, id2 = id2, id1
        pairs.append(VerifiedPair(names[id1], names[id2], id1, id2, len(geometry.inlier_matches)))
    pairs.sort(key=lambda p: (p.image1, p.image2))
    return DatabaseContents(names, pairs)


def read_database(database: str | os.PathLike) -> DatabaseContents:
    """Image names and verified pairs of a COLMAP database (read from a scratch copy)."""
    with scratch_copy(database) as copy, _open(copy, Path(database)) as db:
        return _read_open(db)


MAX_IMAGE_ID = 2**31 - 1
"""COLMAP's ``kMaxNumImages``: ``pair_id = MAX_IMAGE_ID * id1 + id2`` with ``id1 < id2``."""


def pair_id_to_image_ids(pair_id: int) -> tuple[int, int]:
    """The two image ids of a COLMAP ``pair_id`` (no pycolmap needed)."""
    return int(pair_id) // MAX_IMAGE_ID, int(pair_id) % MAX_IMAGE_ID


def database_pairs(database: str | os.PathLike) -> list[tuple[str, str]]:
    """Every image pair of a COLMAP database that has matches or a two-view geometry (``rows > 0``), as names
    in sort order (read with sqlite3 from a scratch copy; pycolmap is not needed).

    Raises:
        UserError: naming the file, when it is not a COLMAP database.
    """
    database = Path(database)
    with scratch_copy(database) as copy:
        _check_tables(copy, database)
        with closing(sqlite3.connect(f"{copy.absolute().as_uri()}?mode=ro", uri=True)) as con:
            names = dict(con.execute("SELECT image_id, name FROM images"))
            ids = [row[0] for row in con.execute("SELECT pair_id FROM matches WHERE rows > 0 UNION "
                                                 "SELECT pair_id FROM two_view_geometries WHERE rows > 0")]
    pairs = set()
    for pair_id in ids:
        id1, id2 = pair_id_to_image_ids(pair_id)
        if id1 not in names or id2 not in names:
            raise UserError(f"{database}: pair {pair_id} refers to image id {id1 if id1 not in names else id2}, "
                            "which is not in its images table")
        pairs.add(tuple(sorted((names[id1], names[id2]))))
    return sorted(pairs)


@dataclass
class FilterResult:
    """What :func:`filter_database` did."""

    kept: list[VerifiedPair]
    dropped: list[VerifiedPair]
    """Removed from ``two_view_geometries`` and ``matches``."""


def filter_database(database: str | os.PathLike, out: str | os.PathLike, drop: Iterable[frozenset]) -> FilterResult:
    """Write a copy of ``database`` to ``out`` without the verified pairs in ``drop`` (unordered name pairs).

    The copy is made and edited next to ``out`` and renamed into place at the end; ``database`` itself
    is only read as bytes. Pairs of ``drop`` that are not verified pairs of the database are ignored
    (logged).
    """
    database, out = _check_output(database, out)
    pycolmap = require_pycolmap()
    drop = set(drop)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        copy_database(database, tmp)
        shutil.copymode(database, tmp)  # mkstemp made it private
        with _open(tmp, database) as db:
            contents = _read_open(db)
            dropped = [p for p in contents.pairs if p.key in drop]
            with pycolmap.DatabaseTransaction(db):
                for p in dropped:
                    db.delete_two_view_geometry(p.image_id1, p.image_id2)
                    db.delete_matches(p.image_id1, p.image_id2)
        _remove_database(out)
        os.replace(tmp, out)
    finally:
        _remove_database(tmp)
    unknown = len(drop) - len(dropped)
    if unknown:
        log.info("%d pair(s) to drop are not verified pairs of %s (nothing to remove)", unknown, database)
    log.info("wrote %s: %d verified pairs kept, %d dropped", out, len(contents.pairs) - len(dropped), len(dropped))
    dropped_keys = {p.key for p in dropped}
    return FilterResult([p for p in contents.pairs if p.key not in dropped_keys], dropped)


def decide_pairs(pairs: list[VerifiedPair], scores: dict[frozenset, float], tau: float,
                 source: str = "the scores") -> set[frozenset]:
    """The pairs to drop: scored pairs with ``score < tau``. Pairs without a score are **kept** (warned)."""
    missing = [p for p in pairs if p.key not in scores]
    if missing:
        log.warning("%d of %d verified pairs have no score in %s and are kept (e.g. %s %s)", len(missing),
                    len(pairs), source, missing[0].image1, missing[0].image2)
    return {p.key for p in pairs if p.key in scores and not keep(scores[p.key], tau)}


