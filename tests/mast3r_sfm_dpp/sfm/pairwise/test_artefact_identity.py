"""What an artefact is: the pair of the request (not the names that last wrote a content-keyed file), and
weights identified by their content (not by path, size and timestamp).

Tiny reference checkpoint, 64x48 images: each pair costs a fraction of a second.
"""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.checkpoint import load_model, save_checkpoint
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.network import weights_id
from mast3r_sfm_dpp.sfm.filter import filter_graph
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts

pytestmark = pytest.mark.usefixtures("one_thread")

PRE = PreprocessConfig(size=64)
PAIRS = [(0, 1), (0, 2), (1, 2)]


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.fixture
def twins(tmp_path):
    """a.png and b.png are byte-identical, c.png differs."""
    rng = np.random.default_rng(1)
    folder = tmp_path / "images"
    folder.mkdir()
    Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / "a.png")
    shutil.copy(folder / "a.png", folder / "b.png")
    Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / "c.png")
    return validate_images(discover_images(folder))[0]


def test_identical_images_keep_their_own_names(model, twins, tmp_path):
    """(a, c) and (b, c) share one file; a rerun must still report both edges under their own names."""
    store = ArtefactStore(tmp_path / "store")
    config = PairwiseConfig(device="cpu", geometry="all")
    first, _ = compute_artefacts(twins, PAIRS, model, "tiny", store, config, PRE, progress=False)
    second, stats = compute_artefacts(twins, PAIRS, model, "tiny", store, config, PRE, progress=False)
    assert stats.loaded == len(PAIRS) and stats.computed == 0
    asked = [(twins[i].name, twins[j].name) for i, j in PAIRS]
    for arts in (first, second):
        assert [(a.image_i, a.image_j) for a in arts] == asked
    graph = filter_graph(second, tau=0.0, min_matches=0, images=[f.name for f in twins])
    reasons = [e.reason for e in graph.record.edges]
    assert "duplicate pair" not in reasons
    assert sorted((e.image_i, e.image_j) for e in graph.record.edges) == sorted(asked)
    first_graph = filter_graph(first, tau=0.0, min_matches=0, images=[f.name for f in twins])
    assert graph.kept == first_graph.kept


def test_tampered_artefact_is_recomputed(model, twins, tmp_path, caplog):
    """A file whose meta is mistyped is reported and recomputed on the next run (the network runs again)."""
    store = ArtefactStore(tmp_path / "store")
    config = PairwiseConfig(device="cpu")
    compute_artefacts(twins, PAIRS[2:], model, "tiny", store, config, PRE, progress=False)
    (key,) = store.keys()
    arrays = dict(np.load(store.path(key)))
    arrays["meta"] = np.array(str(arrays["meta"]).replace('"has_geometry": false', '"has_geometry": "no"')
                              .replace('"has_geometry": true', '"has_geometry": "yes"'))
    np.savez(store.path(key), **arrays)
    _, stats = compute_artefacts(twins, PAIRS[2:], model, "tiny", store, config, PRE, progress=False)
    assert stats.computed == 1
    assert "has_geometry" in caplog.text and "recomputing pair" in caplog.text
    store.load(key)  # rewritten, valid again


@pytest.mark.slow
def test_weights_id_follows_content_not_timestamp(tiny_checkpoint, tmp_path, monkeypatch):
    """A retrained checkpoint copied over the old one, size and mtime kept, gets a new id."""
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "weights.pth"
    shutil.copy(tiny_checkpoint, path)
    old = weights_id(path)
    assert old == file_sha256(path)
    assert weights_id(path) == old  # memoised
    stat = path.stat()
    model = load_model(path)
    with torch.no_grad():
        model.head4.proj.bias.add_(1.0)  # "retrained" classifier head
    retrained = tmp_path / "retrained.pth"
    save_checkpoint(retrained, model)
    shutil.copyfile(retrained, path)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert path.stat().st_mtime_ns == stat.st_mtime_ns
    new = weights_id(path)
    assert new != old and new == file_sha256(path)


def test_weights_id_of_a_legacy_file_is_its_hash(tmp_path, monkeypatch):
    """A non-zip (legacy pickle) file has no cheap fingerprint: it is hashed every time."""
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "legacy.pth"
    torch.save({"w": torch.zeros(3)}, path, _use_new_zipfile_serialization=False)
    stat = path.stat()
    first = weights_id(path)
    torch.save({"w": torch.ones(3)}, path, _use_new_zipfile_serialization=False)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert weights_id(path) != first and weights_id(path) == file_sha256(path)
