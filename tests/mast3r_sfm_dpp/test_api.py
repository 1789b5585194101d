"""The library API the README documents: the short top-level names and the paths of earlier releases."""
from __future__ import annotations

import importlib
import re
import subprocess
import sys

import pytest

import mast3r_sfm_dpp

OLD_PATHS = {
    "mast3r_sfm_dpp.pipeline": ["RunConfig", "reconstruct", "reconstruct_from_artefacts", "RunResult"],
    "mast3r_sfm_dpp.scoring": ["score_pairs", "PairScore", "CSV_COLUMNS", "read_scores_csv", "write_scores_csv"],
    "mast3r_sfm_dpp.pairwise.artefact": ["PairArtefact", "ArtefactStore", "pair_key", "FORMAT_VERSION"],
}
NEW_HOMES = {"mast3r_sfm_dpp.pipeline": "mast3r_sfm_dpp.sfm.pipeline",
             "mast3r_sfm_dpp.scoring": "mast3r_sfm_dpp.classifier.scoring",
             "mast3r_sfm_dpp.pairwise.artefact": "mast3r_sfm_dpp.sfm.pairwise.artefact"}


@pytest.mark.parametrize("path", OLD_PATHS)
def test_earlier_paths_warn_and_still_import_the_same_objects(path, monkeypatch):
    monkeypatch.delitem(sys.modules, path, raising=False)  # the warning comes with the first import
    with pytest.warns(DeprecationWarning, match=re.escape(f"{path} is deprecated: import from {NEW_HOMES[path]}")):
        old = importlib.import_module(path)
    new = importlib.import_module(NEW_HOMES[path])
    for name in OLD_PATHS[path]:
        assert getattr(old, name) is getattr(new, name), f"{path}.{name}"


def test_the_top_level_names_come_from_their_homes_not_the_warning_paths():
    homes = set(mast3r_sfm_dpp._API.values())  # where each short name is imported from on first use
    assert not homes & set(OLD_PATHS) and "mast3r_sfm_dpp.sfm.pipeline" in homes


def test_top_level_api():
    for name in mast3r_sfm_dpp.__all__:
        assert getattr(mast3r_sfm_dpp, name) is not None, name
    from mast3r_sfm_dpp import RunConfig, reconstruct, score_pairs  # noqa: F401  (the README's import)
    assert mast3r_sfm_dpp.reconstruct is importlib.import_module("mast3r_sfm_dpp.sfm.pipeline").reconstruct
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mast3r_sfm_dpp.nope  # noqa: B018


def test_importing_the_package_is_cheap():
    code = "import sys, mast3r_sfm_dpp; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"


# --- the entry points check their arguments before any work, naming the argument ---------------------------

def _score(*args, **kwargs):
    from mast3r_sfm_dpp import score_pairs
    return score_pairs(*args, **kwargs)


@pytest.mark.parametrize("args, error, message", [
    (("imgs/0000.jpg", [(0, 1)], None), TypeError, "images must be a list"),
    (([], [(0, 1)], None), ValueError, "images is empty"),
    ((["a.jpg", 3], [(0, 1)], None), TypeError, r"images\[1\]"),
    ((["a.jpg", "b.jpg"], [(0, -1)], None), ValueError, r"pairs\[0\] = \(0, -1\).*negative"),
    ((["a.jpg", "b.jpg"], [(0, 2)], None), ValueError, r"pairs\[0\].*outside 0..1"),
    ((["a.jpg", "b.jpg"], [(1, 1)], None), ValueError, r"pairs\[0\].*itself"),
    ((["a.jpg", "b.jpg"], [(0, 1.0)], None), TypeError, r"pairs\[0\] must be a pair of integer"),
    ((["a.jpg", "b.jpg"], "01", None), TypeError, "pairs must be a list"),
    ((["a.jpg", "b.jpg"], [(0, 1)], "x.pth"), TypeError, "model must be a MASt3R network"),
])
def test_score_pairs_refuses_bad_arguments_naming_them(args, error, message):
    with pytest.raises(error, match=message):
        _score(*args, progress=False)


@pytest.mark.parametrize("edges, images, message", [
    ("abc", None, "edges must be a list"),
    ([("a", "b")], None, r"edges\[0\] must be an Edge"),
    ([("a", "b", "0.9")], None, r"edges\[0\]"),
    ([("a", "b", 0.9)], "ab", "images must be a list"),
    ([("a", "b", 0.9)], [1, 2], r"images\[0\] must be an image name"),
])
def test_filter_graph_refuses_bad_arguments(edges, images, message):
    with pytest.raises(TypeError, match=message):
        mast3r_sfm_dpp.filter_graph(edges, images=images)


def test_filter_graph_still_takes_tuples_and_numpy_scores():
    import numpy as np
    graph = mast3r_sfm_dpp.filter_graph([("a", "b", np.float32(0.9), 100), ["b", "c", 0.95]], tau=0.8,
                                        images=("a", "b", "c", "d"))
    assert graph.components == [["a", "b", "c"]] and "d" in graph.isolated


@pytest.mark.parametrize("kwargs, message", [
    ({"artefacts": "x"}, "artefacts must be a list"),
    ({"artefacts": ["x"]}, r"artefacts\[0\] must be a PairArtefact"),
    ({"images": ["a"]}, "images must be a dict"),
    ({"out": 5}, "out must be an output folder"),
    ({"config": {"tau": 0.5}}, "config must be a RunConfig"),
    ({"names": "ab"}, "names must be a list"),
    ({"aligner": "colmap"}, "aligner must be callable"),
])
def test_reconstruct_from_artefacts_refuses_bad_arguments_before_touching_out(kwargs, message, tmp_path):
    out = tmp_path / "out"
    args = {"artefacts": [], "images": None, "out": out, **kwargs}
    with pytest.raises(TypeError, match=message):
        mast3r_sfm_dpp.reconstruct_from_artefacts(**args)
    assert not out.exists()
