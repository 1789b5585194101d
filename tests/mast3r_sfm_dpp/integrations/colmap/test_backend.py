"""The COLMAP back end on our own matches (``run --backend colmap|both``), on exact synthetic pair artefacts.

Ground truth: the synthetic scene's cameras (poses and intrinsics), its match pixels and its
network -> original pixel map (``u1 = (u + 0.5) k - 0.5``, so a COLMAP keypoint is ``(u + 0.5) k``).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from mast3r_sfm_dpp.integrations.colmap import backend
from mast3r_sfm_dpp.integrations.colmap.backend import (
    ColmapAligner,
    ColmapBackendConfig,
)
from mast3r_sfm_dpp.integrations.colmap.database import read_database
from mast3r_sfm_dpp.integrations.colmap.match_database import (
    MatchDatabaseConfig,
    write_match_database,
)
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.export.colmap_model import read_model
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, reconstruct_from_artefacts
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

pycolmap = pytest.importorskip("pycolmap")
TAU = 0.5  # true edges score 0.95, doppelgangers 0.1


@pytest.fixture(scope="module", autouse=True)
def quiet_colmap():
    pycolmap.logging.minloglevel = 2


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=6, width=256, height=192, preset="clean", doppelgangers=1))


def test_database_holds_merged_keypoints_and_matches(scene, tmp_path):
    path = tmp_path / "db.db"
    stats = write_match_database(scene.artefacts, scene.images, path, MatchDatabaseConfig(two_view="assume"))
    db = pycolmap.Database.open(str(path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        assert sorted(ids) == scene.names
        for name in scene.names:
            pixels = np.concatenate([a.geometry["xy_i"] for a in scene.artefacts if a.image_i == name]
                                    + [a.geometry["xy_j"] for a in scene.artefacts if a.image_j == name])
            expected = np.unique(pixels, axis=0)
            kp = db.read_keypoints(ids[name])[:, :2]
            assert len(expected) < len(pixels)  # pixels matched in several pairs became one keypoint
            np.testing.assert_allclose(np.sort(kp, axis=0), np.sort((expected + 0.5) * 2.0, axis=0), atol=1e-4)
        for art in scene.artefacts:
            m = db.read_matches(ids[art.image_i], ids[art.image_j])
            kp_i, kp_j = db.read_keypoints(ids[art.image_i])[:, :2], db.read_keypoints(ids[art.image_j])[:, :2]
            got = {(tuple(a), tuple(b)) for a, b in zip(kp_i[m[:, 0]] / 2 - 0.5, kp_j[m[:, 1]] / 2 - 0.5)}
            assert got == {(tuple(a), tuple(b)) for a, b in zip(art.geometry["xy_i"].astype(np.float32),
                                                                 art.geometry["xy_j"].astype(np.float32))}
    finally:
        db.close()
    assert stats.verified_pairs == len(scene.artefacts) and stats.images == len(scene.names)


@pytest.mark.slow
@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_colmap_backend_reconstructs_the_synthetic_scene(scene, tmp_path, mapper):
    out = tmp_path / "out"
    cfg = RunConfig(tau=TAU, viewer=False)
    pinhole = MatchDatabaseConfig(camera_model="SIMPLE_PINHOLE")  # the synthetic cameras' model
    result = reconstruct_from_artefacts(scene.artefacts, scene.images, out, cfg, names=scene.names,
                                        aligner=ColmapAligner(out, ColmapBackendConfig(mapper=mapper,
                                                                                       database=pinhole)))
    recon = result.reconstruction
    assert len(recon.components) == 1 and sorted(recon.components[0].names) == scene.names
    comp = recon.components[0]
    metrics = scene.evaluate(comp)
    assert metrics["ate_rel"] < 0.01 and metrics["rre_med"] < 0.3, metrics
    assert metrics["focal_med"] < 0.002, metrics
    assert metrics["depth_own"] < 0.01, metrics  # the scaled MASt3R depth maps of points.ply
    assert comp.stats["mean_track_length"] > 2.5  # tracks across pairs, not two-view points
    # the doppelganger pair was dropped before COLMAP saw it
    verified = {p.key for p in read_database(out / "database.db").pairs}
    assert frozenset(scene.doppelganger_pairs[0]) not in verified
    assert verified == {frozenset((a.image_i, a.image_j)) for a in scene.artefacts
                        if (a.image_i, a.image_j) not in scene.doppelganger_pairs}
    # the run layout: component folder, COLMAP model at the original resolution, report
    folder = out / "components" / "000"
    for name in ("points.ply", "sparse.ply", "cameras.json"):
        assert (folder / name).stat().st_size > 0
    model = read_model(folder / "sparse")
    assert {(c.width, c.height) for c in model.cameras.values()} == {(512, 384)}
    assert read_model(out / "sparse" / "0").images.keys() == model.images.keys()
    report = json.loads((out / "report.json").read_text())
    assert report["num_registered"] == len(scene.names) and report["edges"]["dropped"] == 1


def test_shared_intrinsics_give_one_camera(scene, tmp_path):
    out = tmp_path / "out"
    cfg = RunConfig(tau=TAU, viewer=False, align=AlignConfig(shared_intrinsics=True))
    reconstruct_from_artefacts(scene.artefacts, scene.images, out, cfg, names=scene.names,
                               aligner=ColmapAligner(out, ColmapBackendConfig(
                                   database=MatchDatabaseConfig(camera_mode="per_image"))))
    assert len(read_model(out / "sparse" / "0").cameras) == 1


@pytest.fixture
def synthetic_pairwise(scene, monkeypatch):
    """``run_with_backend`` with the synthetic scene as the pairwise predictor (its exact artefacts)."""
    def from_scene(images, out, config, progress=True, aligner=None):
        return reconstruct_from_artefacts(scene.artefacts, scene.images, out, config, names=scene.names,
                                          aligner=aligner)

    monkeypatch.setattr(backend, "reconstruct", from_scene)


@pytest.mark.slow
def test_both_backends_are_compared_in_the_reports(scene, tmp_path, synthetic_pairwise):
    out = tmp_path / "out"
    cfg = RunConfig(tau=TAU, viewer=False, sparse_only=True, align=AlignConfig(level="coarse"))
    second = backend.run_with_backend("unused", out, cfg, "both")
    assert second.out.root == out / "colmap"
    assert (out / "components" / "000" / "cameras.json").is_file() and (out / "colmap" / "sparse" / "0").is_dir()
    for report_path in (out / "report.json", out / "colmap" / "report.json"):
        backends = json.loads(report_path.read_text())["backends"]
        assert backends["mast3r"]["registered"] == backends["colmap"]["registered"] == len(scene.names)
        assert backends["colmap"]["mean_reprojection_error_px"] < 1.0
        agreement = backends["centre_agreement"]
        assert agreement["common_images"] == len(scene.names)
        # both recover the true cameras, so they agree with each other after Sim(3)
        assert agreement["rms_relative"] < 0.02, agreement
    assert json.loads((out / "colmap" / "report.json").read_text())["backend"]["mapper"] == "incremental"


@pytest.mark.slow
def test_colmap_backend_alone_records_itself(tmp_path, synthetic_pairwise):
    out = tmp_path / "out"
    result = backend.run_with_backend("unused", out, RunConfig(tau=TAU, viewer=False, sparse_only=True), "colmap",
                                      ColmapBackendConfig(mapper="global"))
    report = json.loads((out / "report.json").read_text())
    assert report["backend"]["name"] == "colmap" and report["backend"]["mapper"] == "global"
    assert "backends" not in report and result.report == report
