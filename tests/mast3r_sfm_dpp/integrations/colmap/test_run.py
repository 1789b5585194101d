"""``colmap`` end to end on 4 real photos: SIFT, matching, tiny-checkpoint scores, filtered copy, mapping.

The databases are read back here with plain sqlite3 (COLMAP's documented schema), not with the code
under test.
"""
from __future__ import annotations

import csv
import hashlib
import json
import shutil
import sqlite3
import sys
from contextlib import closing

import numpy as np
import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.export.colmap_model import read_model
from mast3r_sfm_dpp.sfm.export.ply import read_ply

pycolmap = pytest.importorskip("pycolmap")
from mast3r_sfm_dpp.integrations.colmap.database import require_pycolmap  # noqa: E402
from mast3r_sfm_dpp.integrations.colmap.run import ScoringConfig, _reusable_database, database_record  # noqa: E402
from mast3r_sfm_dpp.integrations.colmap.stages import (  # noqa: E402
    MAPPERS,
    ColmapConfig,
    map_database,
)

MAX_PAIR_ID = 2147483647  # COLMAP: pair_id = id1 * 2147483647 + id2 with id1 < id2


def read_only(db) -> sqlite3.Connection:
    return sqlite3.connect(f"file:{db}?immutable=1", uri=True)  # writes nothing, not even -wal/-shm files


def sql_pairs(db, table: str) -> set[frozenset]:
    """Unordered name pairs with at least one (inlier) match in ``matches`` or ``two_view_geometries``."""
    with closing(read_only(db)) as con:
        names = dict(con.execute("SELECT image_id, name FROM images"))
        where = "rows > 0" + (" AND config > 1" if table == "two_view_geometries" else "")  # 0/1: undefined/degenerate
        ids = [r[0] for r in con.execute(f"SELECT pair_id FROM {table} WHERE {where}")]
    return {frozenset((names[p // MAX_PAIR_ID], names[p % MAX_PAIR_ID])) for p in ids}


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def cup_run(photo_subset, tiny_checkpoint, tmp_path_factory):
    images = photo_subset("yan2017_cup", 4, (640, 480))  # 0000.jpg .. 0003.jpg
    out = tmp_path_factory.mktemp("colmap_out")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path_factory.mktemp("cache")))
        code = main(["colmap", str(images), "--out", str(out), "--weights", str(tiny_checkpoint), "--size",
                     "160", "--max-image-size", "640", "--also-unfiltered", "--no-viewer"])
    assert code == 0
    return images, out


@pytest.mark.slow
def test_filtered_copy_holds_exactly_the_pairs_scored_at_least_tau(cup_run):
    _, out = cup_run
    with open(out / "scores.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    scores = {frozenset((r["image1"], r["image2"])): float(r["score"]) for r in rows}
    verified = sql_pairs(out / "database.db", "two_view_geometries")
    assert len(verified) >= 3 and set(scores) == verified  # every verified pair was scored, none else
    kept = {k for k, s in scores.items() if s >= 0.8}
    assert sql_pairs(out / "database_filtered.db", "two_view_geometries") == kept
    # dropped pairs lose their raw matches too; the rest of the database is untouched
    dropped = verified - kept
    assert sql_pairs(out / "database_filtered.db", "matches") == sql_pairs(out / "database.db", "matches") - dropped
    for table in ("images", "keypoints", "descriptors", "cameras"):
        with closing(read_only(out / "database.db")) as a, closing(read_only(out / "database_filtered.db")) as b:
            query = f"SELECT * FROM {table} ORDER BY 1"
            assert a.execute(query).fetchall() == b.execute(query).fetchall()
    assert [r["keep"] == "1" for r in rows] == [float(r["score"]) >= 0.8 for r in rows]


def connected(names: list[str], edges: set[frozenset]) -> bool:
    seen, todo = {names[0]}, [names[0]]
    while todo:
        a = todo.pop()
        for b in names:
            if b not in seen and frozenset((a, b)) in edges:
                seen.add(b)
                todo.append(b)
    return seen == set(names)


def kept_groups(names: list[str], edges: set[frozenset]) -> list[set[str]]:
    """Connected groups of ``names`` through ``edges`` (singletons included)."""
    groups: list[set[str]] = []
    for name in names:
        if not any(name in g for g in groups):
            groups.append({b for b in names if b == name or connected([name, b], edges)})
    return groups


def test_models_are_mapped_from_the_kept_pairs_only_and_exported(cup_run):
    images, out = cup_run
    report = json.loads((out / "report.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    folders = sorted(p.name for p in (out / "sparse").iterdir())
    assert folders == [str(k) for k in range(len(report["components"]))]
    kept = sql_pairs(out / "database_filtered.db", "two_view_geometries")
    # what the input implies: the tiny checkpoint keeps 5 of the 6 verified pairs of these 4 overlapping photos
    # (scores 0.76-0.81 at tau 0.8), which connect all 4; the filtered run must then map at least one model
    groups = kept_groups(sorted(p.name for p in images.iterdir()), kept)
    assert any(len(g) >= 3 for g in groups), f"the kept pairs connect no 3 images ({groups}): nothing to check"
    assert report["components"], "the kept pairs connect >= 3 images but the filtered run mapped no model"
    sizes = []
    for k, comp in enumerate(report["components"]):
        model = read_model(out / "sparse" / str(k))
        names = sorted(im.name for im in model.images.values())
        assert names == sorted(comp["images"]) and len(names) >= 3
        assert connected(names, kept)  # COLMAP could only chain images through pairs left in the copy
        assert len(read_ply(out / comp["folder"] / "sparse.ply")) == len(model.points3D)
        sizes.append(len(names))
    assert sizes == sorted(sizes, reverse=True)
    assert [m["num_images"] for m in summary["filtered"]["models"]] == sizes
    assert report["edges"]["evaluated"] == summary["verified_pairs"]
    assert report["edges"]["dropped"] == summary["dropped_pairs"] == summary["verified_pairs"] - len(kept)
    # the unfiltered database maps the 4 overlapping photos (whatever the random scores of the tiny weights)
    assert max(m["num_images"] for m in summary["unfiltered"]["models"]) >= 3


def test_exported_cameras_match_the_colmap_model(cup_run):
    _, out = cup_run
    for sub in (out, out / "unfiltered"):
        report = json.loads((sub / "report.json").read_text())
        for k, comp in enumerate(report["components"]):
            rec = pycolmap.Reconstruction(str(sub / "sparse" / str(k)))
            cams = json.loads((sub / comp["folder"] / "cameras.json").read_text())["images"]
            assert len(cams) == rec.num_reg_images()
            for cam in cams:
                image = rec.find_image_with_name(cam["name"])
                camera = rec.cameras[image.camera_id]
                np.testing.assert_allclose(np.array(cam["cam2world"])[:3, 3], image.projection_center(), atol=1e-9)
                f, cx, cy = camera.params[:3]  # SIMPLE_RADIAL / SIMPLE_PINHOLE: f, cx, cy (corner origin)
                np.testing.assert_allclose(np.array(cam["K"]), [[f, 0, cx - 0.5], [0, f, cy - 0.5], [0, 0, 1]])


@pytest.mark.parametrize("mapper", MAPPERS)
def test_mapping_works_on_a_copy_and_leaves_the_database_byte_identical(cup_run, tmp_path, mapper):
    images, out = cup_run
    before = sha256(out / "database.db")
    models = map_database(out / "database.db", images, tmp_path / "sparse", ColmapConfig(mapper=mapper))
    assert sha256(out / "database.db") == before  # pycolmap's mapper alone would write into it
    assert len(models) == len(list((tmp_path / "sparse").iterdir())) >= 1
    assert sorted(im.name for im in read_model(tmp_path / "sparse" / "0").images.values()) == sorted(
        p.name for p in images.iterdir())  # 4 overlapping photos: one model of all four


def test_missing_pycolmap_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)
    with pytest.raises(UserError, match=r"pip install '\.\[colmap\]'"):
        require_pycolmap()


def test_bad_configs_are_user_errors():
    with pytest.raises(UserError, match="matcher"):
        ColmapConfig(matcher="vocabtree")
    with pytest.raises(UserError, match="pairs file"):
        ColmapConfig(matcher="pairs")


@pytest.mark.slow
def test_rerun_reuses_the_database_only_for_its_recorded_options(cup_run, tiny_checkpoint, tmp_path, monkeypatch):
    """Same images and options: database.db reused as it is; another image set: rebuilt; and the rerun's
    folder holds only its own results (no unfiltered/ without --also-unfiltered)."""
    images, out = cup_run
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    record = json.loads((copy / "database.json").read_text())
    assert [n for n, _ in record["images"]] == sorted(p.name for p in images.iterdir())
    assert record["max_image_size"] == 640 and record["matcher"] == "exhaustive"
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    command = ["-q", "colmap", "--out", str(copy), "--weights", str(tiny_checkpoint), "--size", "160",
               "--max-image-size", "640", "--no-viewer"]
    before = sha256(copy / "database.db")
    assert main([*command, str(images)]) == 0
    assert sha256(copy / "database.db") == before and not (copy / "unfiltered").exists()
    three = tmp_path / "three"
    three.mkdir()
    for path in sorted(images.iterdir())[:3]:
        (three / path.name).write_bytes(path.read_bytes())
    assert main([*command, str(three)]) == 0
    with closing(read_only(copy / "database.db")) as con:
        assert sorted(r[0] for r in con.execute("SELECT name FROM images")) == sorted(p.name for p in three.iterdir())
    summary = json.loads((copy / "summary.json").read_text())
    assert summary["images"] == 3 and summary["filtered"]["num_registered"] <= 3
    assert len(json.loads((copy / "database.json").read_text())["images"]) == 3


def test_database_record_changes_with_every_option_that_shapes_the_database(tmp_path):
    from mast3r_sfm_dpp.sfm.images import ImageFile

    files = [ImageFile(tmp_path, "a.jpg", (8, 8), "1" * 64), ImageFile(tmp_path, "b.jpg", (8, 8), "2" * 64)]
    base = ColmapConfig()
    record = database_record(files, base, ScoringConfig(), "w")
    (tmp_path / "database.db").write_bytes(b"db")
    (tmp_path / "database.json").write_text(json.dumps(record))
    assert _reusable_database(tmp_path, database_record(files, base, ScoringConfig(), "w"))
    assert _reusable_database(tmp_path, database_record(files, ColmapConfig(mapper="global", min_model_size=5),
                                                        ScoringConfig(), "w"))  # mapping options: a copy is mapped
    others = [ColmapConfig(max_num_features=1024), ColmapConfig(max_image_size=640), ColmapConfig(camera_mode="single"),
              ColmapConfig(matcher="sequential"), ColmapConfig(seed=3)]
    for config in others:
        assert not _reusable_database(tmp_path, database_record(files, config, ScoringConfig(), "w")), config
    renamed = [files[0], ImageFile(tmp_path, "c.jpg", (8, 8), "2" * 64)]
    edited = [files[0], ImageFile(tmp_path, "b.jpg", (8, 8), "3" * 64)]
    for changed in (renamed, edited, files[:1]):
        assert not _reusable_database(tmp_path, database_record(changed, base, ScoringConfig(), "w"))
    (tmp_path / "database.json").unlink()  # a database whose options nobody recorded is rebuilt
    assert not _reusable_database(tmp_path, record)
