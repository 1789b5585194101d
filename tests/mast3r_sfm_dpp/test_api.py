"""The library API the README documents: the short top-level names and the paths of earlier releases."""
from __future__ import annotations

import importlib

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
def test_earlier_paths_still_import_the_same_objects(path):
    old, new = importlib.import_module(path), importlib.import_module(NEW_HOMES[path])
    for name in OLD_PATHS[path]:
        assert getattr(old, name) is getattr(new, name), f"{path}.{name}"


def test_top_level_api():
    for name in mast3r_sfm_dpp.__all__:
        assert getattr(mast3r_sfm_dpp, name) is not None, name
    from mast3r_sfm_dpp import RunConfig, reconstruct, score_pairs  # noqa: F401  (the README's import)
    assert mast3r_sfm_dpp.reconstruct is importlib.import_module("mast3r_sfm_dpp.sfm.pipeline").reconstruct
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mast3r_sfm_dpp.nope  # noqa: B018


def test_importing_the_package_is_cheap():
    import subprocess
    import sys
    code = "import sys, mast3r_sfm_dpp; print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "False"
