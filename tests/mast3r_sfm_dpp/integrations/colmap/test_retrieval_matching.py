"""``colmap --graph retrieval-Na-k``: SIFT matches only the pairs of our retrieval graph, not all N^2.

8 cup photos at 640x480, SIFT at 640, the tiny reference network at 160 for retrieval and scores;
``--tau 0`` keeps every verified pair, so what is checked is the matching graph: fewer pairs than
exhaustive, exactly the listed ones in the database, and still every image registered.
"""
from __future__ import annotations

import json

import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.sfm.export.colmap_model import read_model

pycolmap = pytest.importorskip("pycolmap")

N_IMAGES = 8


def matched_pairs(database) -> set[frozenset]:
    """Unordered name pairs with at least one SIFT match in the database."""
    db = pycolmap.Database.open(str(database))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, matches = db.read_all_matches()
    finally:
        db.close()
    return {frozenset(names[int(i)] for i in pycolmap.pair_id_to_image_pair(p)) for p, m in zip(pair_ids, matches)
            if len(m)}


@pytest.fixture(scope="module")
def cup8(photo_subset):
    return photo_subset("yan2017_cup", N_IMAGES, (640, 480))


@pytest.mark.slow
def test_retrieval_graph_matches_fewer_pairs_and_registers_every_image(cup8, tiny_checkpoint, tmp_path):
    out = tmp_path / "out"
    code = main(["colmap", str(cup8), "--out", str(out), "--weights", str(tiny_checkpoint), "--size", "160",
                 "--max-image-size", "640", "--graph", "retrieval-2-2", "--tau", "0", "--no-viewer", "-q"])
    assert code == 0
    names = sorted(p.name for p in cup8.iterdir())
    listed = {frozenset(line.split()) for line in (out / "match_pairs.txt").read_text().splitlines()}
    assert N_IMAGES - 1 <= len(listed) < N_IMAGES * (N_IMAGES - 1) // 2
    matched = matched_pairs(out / "database.db")
    assert len(matched) >= N_IMAGES - 1 and matched <= listed  # SIFT matched nothing else
    model = read_model(out / "sparse" / "0")
    assert sorted(im.name for im in model.images.values()) == names
    summary = json.loads((out / "summary.json").read_text())
    assert summary["filtered"]["models"][0]["num_images"] == N_IMAGES
    cached = (out / "scores.csv.cache" / "scores-r0.jsonl").read_text().splitlines()
    assert len(cached) == summary["verified_pairs"]  # a rerun would score none of them again


def test_bad_retrieval_string_fails_before_sift(cup8, tiny_checkpoint, tmp_path, capsys):
    code = main(["colmap", str(cup8), "--out", str(tmp_path / "o"), "--weights", str(tiny_checkpoint),
                 "--graph", "retrieval-x", "-q"])
    assert code == 2 and "retrieval-x" in capsys.readouterr().err
    assert not (tmp_path / "o" / "database.db").exists()
