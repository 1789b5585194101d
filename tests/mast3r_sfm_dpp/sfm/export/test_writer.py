"""export_reconstruction on a synthetic doppelganger scene: every output exists, parses and matches the truth."""
from __future__ import annotations

import csv
import json
import sys

import numpy as np
import pytest
import trimesh

from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.integrations.viewer.demo import truth_reconstruction
from mast3r_sfm_dpp.sfm.export.cameras import read_cameras
from mast3r_sfm_dpp.sfm.export.colmap_model import read_model
from mast3r_sfm_dpp.sfm.export.writer import export_reconstruction
from mast3r_sfm_dpp.sfm.filter import SceneGraphRecord, filter_graph
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

CONFIG = SyntheticConfig(n_images=5, width=64, height=48, components=2, doppelgangers=2, isolated_image=True,
                         graph="swin-2-noncyclic", stride=4, min_matches=10)
HALF_ROOM = np.array(CONFIG.room) / 2


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    scene = make_scene(CONFIG)
    assert len(scene.doppelganger_pairs) == 2
    graph = filter_graph(scene.artefacts, tau=0.8, images=scene.names)
    recon = truth_reconstruction(scene, graph)
    out = tmp_path_factory.mktemp("out")
    export_reconstruction(recon, out, graph.record, conf_threshold=1.5, glb=True, viewer=False,
                          timings={"align": 1.0})
    return scene, graph, recon, OutputLayout(out)


def _pair_set(pairs):
    return {frozenset(p) for p in pairs}


def test_every_output_of_the_layout_exists(exported):
    scene, graph, recon, out = exported
    assert len(recon.components) == 2
    for path in (out.scene_graph_json, out.scene_graph_csv, out.pairs, out.report_json, out.report_png):
        assert path.is_file(), path
    assert [c.root.name for c in out.components()] == ["000", "001"]
    for comp in out.components():
        for path in (comp.points_ply, comp.sparse_ply, comp.cameras_json, comp.scene_glb):
            assert path.is_file(), path
        assert sorted(p.name for p in comp.sparse_model.glob("*.bin")) == ["cameras.bin", "images.bin", "points3D.bin"]
        assert sorted(p.name for p in comp.sparse_text.glob("*.txt")) == ["cameras.txt", "images.txt", "points3D.txt"]
    assert not list(out.root.rglob("*.tmp"))


def test_scene_graph_pairs_and_report_say_which_edges_were_cut(exported):
    scene, graph, recon, out = exported
    doppelgangers = _pair_set(scene.doppelganger_pairs)
    true_edges = _pair_set((a.image_i, a.image_j) for a in scene.artefacts) - doppelgangers
    pairs = [line.split() for line in out.pairs.read_text().splitlines()]
    assert _pair_set(pairs) == true_edges and len(pairs) == len(true_edges)
    record = SceneGraphRecord.read_json(out.scene_graph_json)
    assert _pair_set((e.image_i, e.image_j) for e in record.edges if not e.kept) == doppelgangers
    rows = list(csv.DictReader(out.scene_graph_csv.open()))
    assert len(rows) == len(scene.artefacts) and sum(r["keep"] == "0" for r in rows) == 2
    report = json.loads(out.report_json.read_text())
    assert _pair_set((e["image_i"], e["image_j"]) for e in report["edges"]["dropped_edges"]) == doppelgangers
    truth_groups = [sorted(n for n, g in zip(scene.names, scene.group) if g == k) for k in (0, 1)]
    assert sorted(c["images"] for c in report["components"]) == sorted(truth_groups)
    isolated = scene.names[int(np.flatnonzero(scene.group == -1)[0])]
    assert list(report["unregistered"]) == [isolated]
    assert report["timings"] == {"align": 1.0}


def test_dense_points_lie_on_the_room_walls_and_pass_the_confidence_filter(exported):
    scene, graph, recon, out = exported
    for k, comp in enumerate(out.components()):
        cloud = trimesh.load(comp.points_ply)
        images = recon.components[k].images
        expected = sum(int((im.depth_conf > 1.5).sum()) for im in images)
        assert len(cloud.vertices) == expected > 0
        on_wall = np.max(np.abs(np.asarray(cloud.vertices)) / HALF_ROOM, axis=1)
        np.testing.assert_allclose(on_wall, 1.0, atol=1e-4)
        raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
        assert raw["confidence"].min() > 1.5
        assert set(np.unique(raw["image_id"])) == set(range(len(images)))
        sparse = trimesh.load(comp.sparse_ply)
        assert len(sparse.vertices) == len(recon.components[k].sparse.xyz)


def test_cameras_json_and_colmap_models_match_the_true_cameras(exported):
    scene, graph, recon, out = exported
    index = {n: i for i, n in enumerate(scene.names)}
    for k, comp in enumerate(out.components()):
        cams = read_cameras(comp.cameras_json)
        assert [c.name for c in cams] == recon.components[k].names
        for cam in cams:
            i = index[cam.name]
            np.testing.assert_allclose(cam.cam2world, scene.cam2world[i], atol=1e-12)
            np.testing.assert_allclose(cam.K, scene.K[i], atol=1e-12)
            np.testing.assert_allclose(cam.K_orig, scene.images[cam.name].to_orig @ scene.K[i], atol=1e-12)
            assert cam.size == (CONFIG.width, CONFIG.height) and cam.orig_size == (2 * CONFIG.width, 2 * CONFIG.height)
        binary, text = read_model(comp.sparse_model), read_model(comp.sparse_text)
        by_name = binary.image_by_name()
        assert set(by_name) == set(recon.components[k].names) == set(text.image_by_name())
        for name, image in by_name.items():
            np.testing.assert_allclose(image.center, scene.cam2world[index[name]][:3, 3], atol=1e-9)
            np.testing.assert_allclose(text.image_by_name()[name].center, image.center, atol=1e-9)
        assert len(binary.points3D) == len(recon.components[k].sparse.xyz)


def test_glb_holds_the_cloud_and_one_frustum_per_camera(exported):
    scene, graph, recon, out = exported
    comp = out.component(0)
    glb = trimesh.load(comp.scene_glb)
    dumped = {name: geom for name, geom in glb.geometry.items()}
    assert len(dumped["points"].vertices) == len(trimesh.load(comp.points_ply).vertices)
    images = recon.components[0].images
    assert set(dumped) == {"points", *(im.name for im in images)}
    for image in images:
        node = glb.graph.geometry_nodes[image.name][0]
        transform, _ = glb.graph[node]
        vertices = trimesh.transform_points(dumped[image.name].vertices, transform)
        apex = image.center * [1, -1, -1]  # glTF is y-up: the scene is turned about x
        assert np.min(np.linalg.norm(vertices - apex, axis=1)) < 1e-6


def test_reexport_removes_files_and_components_it_does_not_rewrite(exported, tmp_path, monkeypatch, caplog):
    pytest.importorskip("plotly", reason="writes viewer.html (optional 'viz' extra)")
    scene, graph, recon, _ = exported
    export_reconstruction(recon, tmp_path, graph.record, glb=True, viewer=True)
    out = OutputLayout(tmp_path)
    assert out.viewer.is_file()
    smaller = Reconstruction(recon.components[:1], recon.unregistered)
    monkeypatch.setitem(sys.modules, "plotly", None)  # the 'viz' extra is optional: a warning, not a failure
    export_reconstruction(smaller, tmp_path, None, sparse_only=True, viewer=True)
    assert "plotly is missing" in caplog.text and not out.viewer.exists()
    assert [c.root.name for c in out.components()] == ["000"]
    comp = out.component(0)
    assert not comp.points_ply.exists() and not comp.scene_glb.exists() and comp.sparse_ply.is_file()
    report = json.loads(out.report_json.read_text())
    assert report["components"][0]["num_dense_points"] is None and report["tau"] is None
    # without a record, pairs.txt lists the edges the component was aligned with
    pairs = _pair_set(line.split() for line in out.pairs.read_text().splitlines())
    assert pairs == _pair_set(smaller.components[0].edges)
