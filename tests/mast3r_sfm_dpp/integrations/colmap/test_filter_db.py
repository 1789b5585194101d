"""``filter-db``: a filtered copy of an existing COLMAP database; the original stays byte-identical.

The database is built once from 4 real photos (SIFT + exhaustive matching, no network); the copies
are read back with plain sqlite3 (COLMAP's documented schema), not with the code under test.
"""
from __future__ import annotations

import csv
import hashlib
import logging
import sqlite3
from contextlib import closing

import pytest

from mast3r_sfm_dpp.cli import main

pycolmap = pytest.importorskip("pycolmap")
from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig, build_database  # noqa: E402

NAMES = ("0010.jpg", "0011.jpg", "0012.jpg", "0013.jpg")


def table_pairs(db, table: str) -> set[frozenset]:
    """Name pairs of the non-empty rows of ``matches`` or ``two_view_geometries`` (pair_id = id1 * 2^31-1 + id2)."""
    with closing(sqlite3.connect(f"file:{db}?immutable=1", uri=True)) as con:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        rows = con.execute(f"SELECT pair_id FROM {table} WHERE rows > 0").fetchall()
    return {frozenset((names[p // 2147483647], names[p % 2147483647])) for (p,) in rows}


def digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def database(photo_subset):
    """(image folder, database) of 4 consecutive cup photos at 640x480."""
    folder = photo_subset("yan2017_cup", len(NAMES), (640, 480), first=10)
    assert sorted(p.name for p in folder.iterdir()) == list(NAMES)
    db = folder.parent / "colmap.db"
    build_database(folder, db, list(NAMES), ColmapConfig(max_image_size=640))
    verified = table_pairs(db, "two_view_geometries")
    # 4 consecutive, overlapping photos: SIFT + exhaustive matching must verify most of their 6 pairs; fewer is a
    # regression of the database build (a failure, not a reason to skip)
    assert len(verified) >= 4, f"only {len(verified)} verified pairs: {sorted(map(sorted, verified))}"
    return folder, db


def write_scores(path, scores: dict[frozenset, float]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image1", "image2", "score"])
        for pair, score in scores.items():
            w.writerow([*sorted(pair), score])


def test_hand_made_doppelgangers_are_removed_exactly(database, tmp_path, caplog):
    _, db = database
    before = digest(db)
    verified = sorted(table_pairs(db, "two_view_geometries"), key=sorted)
    doppelgangers, unscored = set(verified[:2]), verified[2]
    scores = {p: (0.05 if p in doppelgangers else 0.95) for p in verified if p != unscored}
    scores[frozenset(("0010.jpg", "not_in_db.jpg"))] = 0.0  # ignored: no such pair
    write_scores(tmp_path / "scores.csv", scores)
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp"):
        assert main(["filter-db", str(db), "--scores", str(tmp_path / "scores.csv"),
                     "--out", str(tmp_path / "filtered.db")]) == 0
    assert "stage filter:" in caplog.text and "peak RSS" in caplog.text  # the stage logs its time and memory
    assert digest(db) == before
    assert table_pairs(tmp_path / "filtered.db", "two_view_geometries") == set(verified) - doppelgangers
    assert table_pairs(tmp_path / "filtered.db", "matches") == table_pairs(db, "matches") - doppelgangers
    assert f"1 of {len(verified)} verified pairs have no score" in caplog.text  # the unscored pair is kept


def test_tau_from_the_command_line_decides(database, tmp_path):
    _, db = database
    verified = sorted(table_pairs(db, "two_view_geometries"), key=sorted)
    scores = {p: (0.25, 0.5, 0.75)[k % 3] for k, p in enumerate(verified)}
    write_scores(tmp_path / "scores.csv", scores)
    tau = 0.5  # a score equal to tau is kept
    assert main(["filter-db", str(db), "--scores", str(tmp_path / "scores.csv"), "--tau", str(tau),
                 "--out", str(tmp_path / "f.db"), "--kept-pairs", str(tmp_path / "kept.txt")]) == 0
    assert table_pairs(tmp_path / "f.db", "two_view_geometries") == {p for p, s in scores.items() if s != 0.25}
    lines = [line.split() for line in (tmp_path / "kept.txt").read_text().splitlines()]
    assert all(len(f) == 2 for f in lines)  # hloc / COLMAP pairs format
    assert {frozenset(f) for f in lines} == {p for p, s in scores.items() if s != 0.25}


def test_network_scores_are_written_and_applied(database, tiny_checkpoint, tmp_path, monkeypatch):
    images, db = database
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    before = digest(db)
    assert main(["filter-db", str(db), "--images", str(images), "--weights", str(tiny_checkpoint),
                 "--size", "160", "--out", str(tmp_path / "filtered.db")]) == 0
    with open(tmp_path / "filtered.scores.csv", newline="") as f:
        scores = {frozenset((r["image1"], r["image2"])): float(r["score"]) for r in csv.DictReader(f)}
    assert set(scores) == table_pairs(db, "two_view_geometries")
    assert table_pairs(tmp_path / "filtered.db", "two_view_geometries") == {p for p, s in scores.items() if s >= 0.8}
    assert digest(db) == before


def test_user_errors(database, tmp_path, capsys):
    images, db = database
    assert main(["filter-db", str(db), "--scores", "x.csv", "--out", str(db)]) == 2
    assert "must not overwrite the original" in capsys.readouterr().err
    assert main(["filter-db", str(tmp_path / "none.db"), "--scores", "x.csv", "--out", str(tmp_path / "o.db")]) == 2
    assert "database not found" in capsys.readouterr().err
    assert main(["filter-db", str(db), "--out", str(tmp_path / "o.db")]) == 2
    assert "--images" in capsys.readouterr().err
    (tmp_path / "junk.db").write_bytes(b"not a database at all" * 100)
    assert main(["filter-db", str(tmp_path / "junk.db"), "--scores", "x.csv", "--out", str(tmp_path / "o.db")]) == 2
    assert "not a readable COLMAP database" in capsys.readouterr().err
    assert not (tmp_path / "o.db").exists()
