"""The library call end to end on a synthetic doppelganger scene (pair artefacts with known geometry).

The generator plants doppelganger edges (partner point maps and matches from a mirrored copy of the
room) with low scores: with the filter on they are dropped and the cameras match the ground truth;
with the filter off the same data folds the reconstruction.
"""
from __future__ import annotations

import json

import pytest

from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, reconstruct_from_artefacts
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=8, width=128, height=96, span_deg=150, graph="swin-2-noncyclic",
                                      preset="clean", doppelgangers=3, seed=3))


def _run(scene, out, filter_enabled):
    cfg = RunConfig(filter_enabled=filter_enabled, viewer=False, align=AlignConfig(level="coarse"))
    return reconstruct_from_artefacts(scene.artefacts, scene.images, out, cfg, names=scene.names)


@pytest.mark.slow
def test_filter_on_gives_true_cameras_and_reports_dropped_edges(scene, tmp_path):
    assert scene.doppelganger_pairs, "the generator planted no doppelganger edge"
    result = _run(scene, tmp_path / "on", filter_enabled=True)
    comps = result.reconstruction.components
    assert len(comps) == 1 and sorted(comps[0].names) == sorted(scene.names)
    metrics = scene.evaluate(comps[0])
    assert metrics["ate_rel"] < 1e-2 and metrics["rre_max"] < 0.5, metrics  # 128x96: integer-pixel matches
    dropped = {frozenset((e.image_i, e.image_j)) for e in result.graph.record.edges if not e.kept}
    assert dropped == {frozenset(p) for p in scene.doppelganger_pairs}
    report = json.loads((tmp_path / "on" / "report.json").read_text())
    assert report["edges"]["dropped"] == len(scene.doppelganger_pairs), report["edges"]
    graph = json.loads((tmp_path / "on" / "scene_graph.json").read_text())
    assert sum(not e["kept"] for e in graph["edges"]) == len(scene.doppelganger_pairs)


@pytest.mark.slow
def test_filter_off_folds_the_scene(scene, tmp_path):
    good = scene.evaluate(_run(scene, tmp_path / "on", True).reconstruction.components[0])
    bad = scene.evaluate(_run(scene, tmp_path / "off", False).reconstruction.components[0])
    print(f"ATE_rel filter on {good['ate_rel']:.2e}, off {bad['ate_rel']:.2e}; "
          f"RRE max on {good['rre_max']:.2f} deg, off {bad['rre_max']:.2f} deg")
    assert bad["ate_rel"] > 100 * max(good["ate_rel"], 1e-4) and bad["ate_rel"] > 0.05


@pytest.mark.slow
def test_a_component_that_cannot_be_aligned_is_reported_not_fatal(tmp_path):
    scene = make_scene(SyntheticConfig(n_images=4, width=128, height=96, components=2, seed=5))
    second = {n for n, g in zip(scene.names, scene.group) if g == 1}
    for art in scene.artefacts:  # point maps behind the cameras, as an untrained network predicts
        if art.image_i in second:
            art.geometry = {k: -v if k.startswith("pts_") else v for k, v in art.geometry.items()}
    result = _run(scene, tmp_path / "out", filter_enabled=True)
    assert [sorted(c.names) for c in result.reconstruction.components] == [sorted(set(scene.names) - second)]
    for name in second:
        assert "alignment of its component failed" in result.reconstruction.unregistered[name]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert set(report["unregistered"]) == second


SPACED = ["IMG 0001.jpg", "Photo (1).jpg", "dir/IMG  0003.jpg", "plain.jpg"]


@pytest.mark.slow
def test_names_with_spaces_go_through_every_output(tmp_path):
    """Phone-style names (spaces, brackets) through a whole run: the scene graph, pairs.txt (read back),
    the scene graph CSV and the COLMAP models (text read back by our reader, binary by pycolmap if installed)."""
    import csv
    from dataclasses import replace

    from mast3r_sfm_dpp.sfm.export.colmap_model import read_model
    from mast3r_sfm_dpp.sfm.layout import OutputLayout
    from mast3r_sfm_dpp.sfm.scene_graph.graphs import read_pairs_file

    scene = make_scene(SyntheticConfig(n_images=4, width=96, height=72, graph="complete", seed=2))
    rename = dict(zip(scene.names, SPACED))
    arts = [replace(a, image_i=rename[a.image_i], image_j=rename[a.image_j]) for a in scene.artefacts]
    images = {rename[n]: replace(m, name=rename[n]) for n, m in scene.images.items()}
    cfg = RunConfig(viewer=False, align=AlignConfig(level="coarse", niter1=100), depth_maps=False)
    result = reconstruct_from_artefacts(arts, images, tmp_path, cfg, names=SPACED)
    assert sorted(result.reconstruction.components[0].names) == sorted(SPACED)
    layout = OutputLayout(tmp_path)
    lines = layout.pairs.read_text().splitlines()
    assert lines and all(line.count("\t") == 1 for line in lines if " " in line)
    kept = {frozenset((e.image_i, e.image_j)) for e in result.graph.record.edges if e.kept}
    assert {frozenset((SPACED[i], SPACED[j])) for i, j in read_pairs_file(layout.pairs, SPACED)} == kept
    with open(layout.scene_graph_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["image1"], r["image2"]) for r in rows] == [(e.image_i, e.image_j) for e in result.graph.record.edges]
    assert {n for r in rows for n in (r["image1"], r["image2"])} == set(SPACED)
    text = layout.component(0).sparse_text
    assert sorted(im.name for im in read_model(text).images.values()) == sorted(SPACED)
    pycolmap = pytest.importorskip("pycolmap")  # COLMAP's own text reader cuts a name at its first space
    # (measured with pycolmap 4.2.1; the export warns), its binary reader keeps it whole
    binary = layout.component(0).sparse_model
    assert sorted(im.name for im in pycolmap.Reconstruction(str(binary)).images.values()) == sorted(SPACED)


@pytest.mark.parametrize("data, message", [
    ({}, "no config entry"),
    ({"config": {}, "pairs": [[0, 1]]}, "pairs but no input images"),
    ({"config": {}, "inputs": [["a.png", "x"], ["b.png", "y"]], "pairs": [[0, 2]]}, "outside 0..1"),
])
def test_incomplete_manifests_are_refused_naming_the_file(tmp_path, data, message):
    """A hand-edited config.json missing its parts gets a clear error naming it, not a Python one."""
    import json

    from mast3r_sfm_dpp.core.errors import UserError
    from mast3r_sfm_dpp.sfm.pipeline import MANIFEST_VERSION, RunManifest

    path = tmp_path / "config.json"
    path.write_text(json.dumps({"version": MANIFEST_VERSION, **data}))
    with pytest.raises(UserError, match=f"config.json: .*{message}"):
        RunManifest.read(path)


def test_manifests_of_earlier_releases_are_read(tmp_path):
    """Earlier releases kept a copy of tau in ``config.pairwise``: such a manifest still reads, at the run's tau."""
    from mast3r_sfm_dpp.sfm.pipeline import MANIFEST_VERSION, RunManifest

    config = RunConfig(tau=0.7, filter_enabled=False).to_dict()
    config["pairwise"]["tau"] = 0.7
    path = tmp_path / "config.json"
    path.write_text(json.dumps({"version": MANIFEST_VERSION, "config": config, "inputs": [["a.png", "x"],
                                                                                        ["b.png", "y"]],
                                "pairs": [[0, 1]], "producer_id": "p"}))
    manifest = RunManifest.read(path)
    assert manifest.config == RunConfig(tau=0.7, filter_enabled=False) and manifest.pairs == [(0, 1)]
    config["pairwise"]["speed"] = 1  # anything else unknown is still refused
    path.write_text(json.dumps({"version": MANIFEST_VERSION, "config": config}))
    with pytest.raises(Exception, match="unknown key.*speed"):
        RunManifest.read(path)


def test_configs_are_frozen_and_derived_by_replace():
    import dataclasses

    cfg = RunConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.tau = 0.5
    other = dataclasses.replace(cfg, tau=0.5, filter_enabled=False)
    assert (cfg.tau, cfg.pairwise.geometry) == (0.8, "kept") and (other.tau, other.pairwise.geometry) == (0.5, "all")
