"""Replace-on-success: staged results replace every result name of the folder on success, and nothing at all
on failure; caches, kept names and the user's files are never touched."""
from __future__ import annotations

import pytest

from mast3r_sfm_dpp.core.errors import NothingFound, NothingToDo, UserError
from mast3r_sfm_dpp.core.lock import LOCK_NAME
from mast3r_sfm_dpp.core.staging import REPLACED, STAGING, staged_output

RESULTS = ("config.json", "report.json", "components", "sparse", "unfiltered", "database.db")


def previous(root):
    """A folder with an earlier command's results, a cache and a file of the user's."""
    (root / "components" / "000").mkdir(parents=True)
    (root / "components" / "000" / "points.ply").write_text("old points")
    (root / "unfiltered" / "sparse").mkdir(parents=True)
    (root / "unfiltered" / "sparse" / "x").write_text("old unfiltered")
    for name in ("config.json", "report.json", "database.db"):
        (root / name).write_text(f"old {name}")
    (root / "artefacts").mkdir()
    (root / "artefacts" / "a.npz").write_text("cache")
    (root / "notes.txt").write_text("mine")
    return root


def test_commit_replaces_and_removes_every_other_result(tmp_path, tree_digest):
    root = previous(tmp_path)
    with staged_output(root, "run", RESULTS, manifest="config.json") as stage:
        (stage.path("components") / "000").mkdir(parents=True)
        (stage.path("components") / "000" / "points.ply").write_text("new points")
        stage.path("config.json").write_text("new config")
        stage.path("report.json").write_text("new report")
        stage.keep("database.db")
        assert (root / LOCK_NAME).exists() and (root / "report.json").read_text() == "old report.json"
    assert tree_digest(root).keys() == {"artefacts", "artefacts/a.npz", "notes.txt", "components", "components/000",
                                        "components/000/points.ply", "config.json", "report.json", "database.db"}
    assert (root / "components" / "000" / "points.ply").read_text() == "new points"
    assert (root / "config.json").read_text() == "new config"
    assert (root / "database.db").read_text() == "old database.db"  # kept: reused unchanged
    assert not (root / "unfiltered").exists()  # an earlier option set's output: gone


@pytest.mark.parametrize("error", [UserError("bad"), RuntimeError("crash"), KeyboardInterrupt()])
def test_any_error_leaves_the_folder_byte_identical(tmp_path, tree_digest, error):
    root = previous(tmp_path)
    before = tree_digest(root)
    with pytest.raises(type(error)), staged_output(root, "run", RESULTS, manifest="config.json") as stage:
        stage.path("config.json").write_text("half-written run")
        stage.path("components").mkdir()
        raise error
    assert tree_digest(root) == before


def test_nothing_to_do_is_a_result_and_is_committed(tmp_path):
    root = previous(tmp_path)
    with pytest.raises(NothingToDo), staged_output(root, "align", RESULTS, manifest="config.json") as stage:
        stage.path("config.json").write_text("tau too high")
        raise NothingToDo("no connected pair left")
    assert (root / "config.json").read_text() == "tau too high"
    assert not (root / "components").exists() and not (root / "report.json").exists()


def test_nothing_to_do_before_any_manifest_leaves_the_folder_byte_identical(tmp_path, tree_digest):
    """COLMAP finding no verified pair stops before it describes anything: the earlier run stays whole."""
    root = previous(tmp_path)
    before = tree_digest(root)
    with pytest.raises(NothingFound), staged_output(root, "colmap", RESULTS, manifest="config.json") as stage:
        stage.path("database.db").write_text("new database")
        raise NothingFound("no verified image pair")
    assert tree_digest(root) == before


def test_nested_calls_share_one_staging_and_the_outer_commits(tmp_path):
    root = previous(tmp_path)
    with staged_output(root, "run", RESULTS) as outer:
        with staged_output(root, "pairwise", RESULTS) as inner:
            assert inner is outer
            inner.path("config.json").write_text("from the inner call")
        assert (root / "config.json").read_text() == "old config.json"  # not yet
    assert (root / "config.json").read_text() == "from the inner call"


def test_leftovers_of_an_interrupted_command_are_removed(tmp_path, caplog):
    root = previous(tmp_path)
    (root / STAGING / "components").mkdir(parents=True)
    (root / REPLACED).mkdir()
    with staged_output(root, "run", RESULTS) as stage:
        assert list(stage.root.iterdir()) == []
        stage.keep("components")
        stage.keep("unfiltered")
        for name in ("config.json", "report.json", "database.db"):
            stage.keep(name)
    assert not (root / STAGING).exists() and not (root / REPLACED).exists() and "interrupted" in caplog.text
    assert (root / "components" / "000" / "points.ply").read_text() == "old points"
