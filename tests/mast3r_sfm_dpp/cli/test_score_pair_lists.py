"""``score --pairs`` reads the pair lists of other tools; ``score/filter-db --kept-pairs`` write hloc pairs files.

Driven from the CLI with the tiny reference network on 4 small photos: the pairs scored must be exactly the
pairs of the given list, whatever its format (hloc pairs, two-column CSV with and without header, a COLMAP
database built by pycolmap's SIFT), and the kept-pairs file must list exactly the CSV rows with score >= tau.
"""
from __future__ import annotations

import csv
import sqlite3
from contextlib import closing
from itertools import combinations

import pytest

from mast3r_sfm_dpp.cli import main

N_IMAGES = 4


@pytest.fixture(scope="module")
def photos(photo_subset):
    return photo_subset("yan2017_cup", N_IMAGES, size=(320, 240))


def _score(folder, out, checkpoint, *extra) -> int:
    return main(["score", str(folder), "--weights", str(checkpoint), "--size", "224", "--batch-size", "1",
                 "--out", str(out), "-q", *extra])


def _csv_rows(path) -> dict[frozenset, float]:
    with open(path, newline="") as f:
        return {frozenset((r["image1"], r["image2"])): float(r["score"]) for r in csv.DictReader(f)}


def _pairs_file(path) -> set[frozenset]:
    lines = [line.split() for line in path.read_text().splitlines() if line.strip()]
    assert all(len(fields) == 2 for fields in lines)
    return {frozenset(fields) for fields in lines}


def _db_pairs(db) -> set[frozenset]:
    """Pairs of the non-empty matches / two-view geometry rows, read with plain sqlite3."""
    with closing(sqlite3.connect(f"file:{db}?immutable=1", uri=True)) as con:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        rows = con.execute("SELECT pair_id FROM matches WHERE rows > 0 UNION "
                           "SELECT pair_id FROM two_view_geometries WHERE rows > 0").fetchall()
    return {frozenset((names[p // 2147483647], names[p % 2147483647])) for (p,) in rows}


@pytest.mark.slow
def test_pair_lists_of_other_tools_and_kept_pairs_out(photos, tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    names = sorted(p.name for p in photos.iterdir())
    every = [frozenset(p) for p in combinations(names, 2)]
    out = tmp_path / "scores.csv"

    hloc = tmp_path / "pairs-netvlad.txt"  # hloc's format: 'name1 name2', one pair per line
    chosen = every[:4]
    hloc.write_text("".join(f"{' '.join(sorted(p))}\n" for p in chosen))
    assert _score(photos, out, tiny_checkpoint, "--pairs", str(hloc), "--tau", "0") == 0
    scores = _csv_rows(out)
    assert set(scores) == set(chosen)

    # the same pairs as CSV, with and without header (extension and content detected): same scores (cache)
    tau = sorted(scores.values())[len(scores) // 2]
    for name, header in (("with_header.csv", "image1,image2\n"), ("no_header.txt", "")):
        listed = tmp_path / name
        listed.write_text(header + "".join(f"{','.join(sorted(p))}\n" for p in chosen[::-1]))
        kept = tmp_path / f"kept_{name}.txt"
        assert _score(photos, out, tiny_checkpoint, "--pairs", str(listed), "--tau", str(tau),
                      "--kept-pairs", str(kept)) == 0
        again = _csv_rows(out)
        assert again == scores  # the dropped pairs keep their scores in the CSV
        assert _pairs_file(kept) == {p for p, s in scores.items() if s >= tau}
        assert 0 < len(_pairs_file(kept)) < len(scores)

    # a COLMAP database: every pair with matches or a two-view geometry
    pytest.importorskip("pycolmap")
    from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig, build_database

    db = tmp_path / "database.db"
    build_database(photos, db, names, ColmapConfig(max_image_size=320))
    expected = _db_pairs(db)
    assert expected
    assert _score(photos, out, tiny_checkpoint, "--pairs", str(db), "--tau", "0") == 0
    assert set(_csv_rows(out)) == expected


def test_malformed_pair_lists_name_the_file_and_line(photos, tmp_path, capsys):
    names = sorted(p.name for p in photos.iterdir())
    cases = {
        "bad.csv": (f"image1,image2\n{names[0]},{names[1]}\n{names[2]}\n", ":3:"),
        "unknown.txt": (f"{names[0]} {names[1]}\n{names[0]} nope.jpg\n", ":2:"),
        "three.txt": (f"{names[0]} {names[1]} {names[2]}\n", ":1:"),
    }
    for name, (text, where) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        assert main(["score", str(photos), "--pairs", str(path), "--out", str(tmp_path / "s.csv")]) == 2
        err = capsys.readouterr().err
        assert f"{path}{where}" in err, err
    not_db = tmp_path / "fake.db"
    not_db.write_text("hello")
    assert main(["score", str(photos), "--pairs", str(not_db), "--out", str(tmp_path / "s.csv")]) == 2
    assert f"{not_db}: not a readable COLMAP database" in capsys.readouterr().err
    assert not (tmp_path / "s.csv").exists()
