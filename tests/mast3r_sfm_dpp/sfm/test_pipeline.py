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
from mast3r_sfm_dpp.synthetic import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=8, width=128, height=96, span_deg=150, graph="swin-2-noncyclic",
                                      preset="clean", doppelgangers=3, seed=3))


def _run(scene, out, filter_enabled):
    cfg = RunConfig(filter_enabled=filter_enabled, viewer=False, align=AlignConfig(level="coarse"))
    return reconstruct_from_artefacts(scene.artefacts, scene.images, out, cfg, names=scene.names)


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


def test_filter_off_folds_the_scene(scene, tmp_path):
    good = scene.evaluate(_run(scene, tmp_path / "on", True).reconstruction.components[0])
    bad = scene.evaluate(_run(scene, tmp_path / "off", False).reconstruction.components[0])
    print(f"ATE_rel filter on {good['ate_rel']:.2e}, off {bad['ate_rel']:.2e}; "
          f"RRE max on {good['rre_max']:.2f} deg, off {bad['rre_max']:.2f} deg")
    assert bad["ate_rel"] > 100 * max(good["ate_rel"], 1e-4) and bad["ate_rel"] > 0.05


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
