"""The old path of the synthetic generator: it warns on import and still serves the same objects."""
from __future__ import annotations

import importlib
import sys

import pytest

import mast3r_sfm_dpp.testing as testing


def test_old_path_warns_and_still_works(monkeypatch):
    monkeypatch.delitem(sys.modules, "mast3r_sfm_dpp.synthetic", raising=False)
    with pytest.warns(DeprecationWarning, match="mast3r_sfm_dpp.testing"):
        old = importlib.import_module("mast3r_sfm_dpp.synthetic")
    for name in testing.__all__:
        assert getattr(old, name) is getattr(testing, name)
    scene = old.make_scene(old.SyntheticConfig(n_images=3, width=64, height=48, stride=4, min_matches=5))
    assert scene.names == ["img_000.png", "img_001.png", "img_002.png"] and len(scene.artefacts) >= 2
