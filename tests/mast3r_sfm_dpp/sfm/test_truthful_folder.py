"""Failures leave a truthful folder: a new run's results replace the previous ones only when it ends (a failed
rerun leaves them as they were, a run that keeps nothing leaves its scene-graph record and nothing of the old
run), and OS errors during a write (disk full, permissions) end with one clear line and no partial file."""
from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.core.errors import NothingToDo
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, reconstruct_from_artefacts


def previous_run(root: Path) -> OutputLayout:
    """An output folder as a successful earlier run left it (files with recognisable contents)."""
    layout = OutputLayout(root)
    comp = layout.component(0)
    comp.sparse_text.mkdir(parents=True)
    for path in (comp.points_ply, comp.cameras_json, comp.sparse_text / "cameras.txt", layout.report_json,
                 layout.report_png, layout.viewer, layout.pairs, layout.scene_graph_csv, layout.geo_eval):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("old run")
    layout.scene_graph_json.write_text(json.dumps({"old": True}))
    layout.artefacts.mkdir()
    (layout.artefacts / "ab").mkdir()
    (layout.artefacts / "ab" / "ab00.npz").write_bytes(b"cached")
    return layout


def test_results_are_every_command_s_but_not_the_caches(tmp_path):
    layout = previous_run(tmp_path / "out")
    names = {p.name for p in layout.results()}
    assert {"config.json", "components", "report.json", "viewer.html", "geo", "sparse", "database.db",
            "unfiltered", "summary.json", "colmap"} <= names
    assert not names & {"artefacts", "align_cache", "scores.csv.cache"}


def scored_only(name_i: str, name_j: str, p: float) -> PairArtefact:
    return PairArtefact(name_i, name_j, name_i * 8, name_j * 8, (48, 64), (48, 64), np.full(4, p, np.float32), p)


def test_failed_rerun_leaves_no_stale_result(tmp_path):
    """Everything dropped by the filter: the new scene graph is written, the old components, report and
    viewer are gone, the cache stays."""
    layout = previous_run(tmp_path / "out")
    arts = [scored_only("a.png", "b.png", 0.1), scored_only("b.png", "c.png", 0.2)]
    with pytest.raises(NothingToDo, match="no connected pair"):
        reconstruct_from_artefacts(arts, None, layout.root, RunConfig(tau=0.9, viewer=False),
                                   names=["a.png", "b.png", "c.png"])
    record = json.loads(layout.scene_graph_json.read_text())
    assert "old" not in record and len(record["edges"]) == 2
    for stale in (layout.components_dir, layout.report_json, layout.report_png, layout.viewer, layout.geo_eval):
        assert not stale.exists(), stale
    assert layout.pairs.read_text().strip() == ""  # rewritten: no kept edge
    assert (layout.artefacts / "ab" / "ab00.npz").read_bytes() == b"cached"


def test_no_filter_never_mentions_tau(tmp_path):
    """--no-filter: nothing kept because no pair has matches; the message is about matches, not tau."""
    arts = [scored_only("a.png", "b.png", 0.1)]
    arts[0].geometry = None
    with pytest.raises(NothingToDo) as err:
        reconstruct_from_artefacts(arts, None, tmp_path / "out", RunConfig(filter_enabled=False, viewer=False),
                                   names=["a.png", "b.png"])
    assert "tau" not in str(err.value) and "filter off" in str(err.value) and "matches" in str(err.value)


def test_disk_full_leaves_no_partial_file(tmp_path):
    target = tmp_path / "scores.csv"

    def write(f):
        f.write(b"half of the file")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError) as err:
        atomic_write_bytes(target, write)
    assert err.value.errno == errno.ENOSPC and err.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EDQUOT])
def test_cli_reports_os_errors_in_one_line(code, tmp_path, monkeypatch, capsys):
    meta, pairs, out = tmp_path / "meta.csv", tmp_path / "pairs.txt", tmp_path / "mined" / "pairs.npy"
    meta.write_text("name,lat,lon,heading,hfov_deg\na.jpg,45.0,7.0,0,60\nb.jpg,45.00001,7.0,0,60\n")
    pairs.write_text("a.jpg b.jpg\n")

    def fail(fd):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)
    assert main(["mine-pairs", "--metadata", str(meta), "--pairs", str(pairs), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and os.strerror(code) in err and str(out.parent) in err
    assert not out.parent.exists() or not any(p.suffix == ".tmp" for p in out.parent.iterdir())


def test_failed_pairwise_rerun_leaves_the_previous_results(tmp_path, tree_digest):
    """A new run that fails early (here: its weights are missing) leaves the earlier result as it was."""
    from PIL import Image

    from mast3r_sfm_dpp.core.errors import UserError
    from mast3r_sfm_dpp.sfm.pipeline import run_pairwise

    layout = previous_run(tmp_path / "out")
    images = tmp_path / "images"
    images.mkdir()
    for k in range(2):
        Image.new("RGB", (64, 48), (40 * k, 90, 120)).save(images / f"im{k}.png")
    before = tree_digest(layout.root)
    with pytest.raises(UserError, match="missing.pth"):
        run_pairwise(images, layout.root, RunConfig(weights=str(tmp_path / "missing.pth")), progress=False)
    assert tree_digest(layout.root) == before
