"""Adding photos to a folder and running again into the same OUT: only what changed is recomputed.

Driven from the CLI (``run`` on photo files with synthetic artefacts: see ``tests/mast3r_sfm_dpp/conftest.py``).
A two-component scene is run without one photo of the first component, then with it: the second component's
alignment must come from the align cache (same cache file, untouched; the same cameras bit for bit), the first
is aligned again, and ``report.json`` names the new photo and exactly its pairs.
"""
from __future__ import annotations

import json
import logging

import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=4, width=96, height=64, span_deg=60, graph="swin-2-noncyclic",
                                      preset="clean", components=2, seed=4))


def _components(layout) -> dict[frozenset, str]:
    """Component folder content (cameras.json text) by its set of image names."""
    out = {}
    for comp in layout.components():
        text = comp.cameras_json.read_text()
        out[frozenset(c["name"] for c in json.loads(text)["images"])] = text
    return out


@pytest.mark.slow
def test_a_new_photo_realigns_only_its_component(scene, tmp_path, prepared_run, caplog):
    first_group = [n for n, g in zip(scene.names, scene.group) if g == 0]
    other_group = frozenset(n for n, g in zip(scene.names, scene.group) if g == 1)
    added = first_group[-1]  # the end of a chain: the rest of the component stays connected without it
    before = [n for n in scene.names if n != added]
    prep = prepared_run(scene, tmp_path, names=before)
    assert main([*prep.args, "-q"]) == 0
    layout = OutputLayout(prep.out)
    first = _components(layout)
    assert set(first) == {frozenset(first_group[:-1]), other_group}
    cache_files = {p.name: p.stat().st_mtime_ns for p in layout.align_cache.glob("*.npz")}
    assert len(cache_files) == 2
    assert json.loads(layout.report_json.read_text())["changes"]["previous_run"] is False

    prep = prepared_run(scene, tmp_path, out=prep.out)  # every photo now, same OUT
    with caplog.at_level(logging.INFO):
        assert main(prep.args) == 0
    second = _components(layout)
    assert set(second) == {frozenset(first_group), other_group}
    assert second[other_group] == first[other_group]  # the same cameras, bit for bit
    now = {p.name: p.stat().st_mtime_ns for p in layout.align_cache.glob("*.npz")}
    assert len(now) == 3 and len(set(now) & set(cache_files)) == 2
    assert all(now[name] == mtime for name, mtime in cache_files.items())  # read, not rewritten
    assert "alignment read from the cache" in caplog.text

    changes = json.loads(layout.report_json.read_text())["changes"]
    expected_pairs = {frozenset((a.image_i, a.image_j)) for a in scene.artefacts if added in (a.image_i, a.image_j)}
    assert changes["previous_run"] is True and changes["new_images"] == [added] and changes["removed_images"] == []
    assert {frozenset(p) for p in changes["new_pairs"]} == expected_pairs
    assert f"1 new photo(s) ({added})" in caplog.text and f"{len(expected_pairs)} new pair(s)" in caplog.text
