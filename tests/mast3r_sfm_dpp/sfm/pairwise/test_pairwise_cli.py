"""The ``pairwise`` command on the yan2017 cup photos with the tiny reference checkpoint.

The retrieval graph is built on all 64 photos (64 small encodes); the full stage runs on an 8-photo
subset, downscaled, at network size 64 so that it fits the test budget on a loaded 2-core machine.
"""
from __future__ import annotations

import csv
import json
from itertools import combinations

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from backbone.checkpoint import load_model
from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.job import (
    PairwiseJob,
    PreparedImages,
    build_pairs,
    collect_images,
)
from mast3r_sfm_dpp.sfm.pipeline import RunConfig
from mast3r_sfm_dpp.sfm.scene_graph.retrieval import global_descriptor

CUP = "yan2017_cup/images"


@pytest.fixture(autouse=True)
def quiet_and_one_thread(monkeypatch, tmp_path):
    monkeypatch.setenv("TQDM_DISABLE", "1")
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def subset(photo_sets, tmp_path):
    """8 of the 64 cup photos (every 8th), downscaled to 160x120."""
    folder = tmp_path / "cup8"
    folder.mkdir()
    for name in sorted(p.name for p in (photo_sets / CUP).iterdir())[::8]:
        Image.open(photo_sets / CUP / name).resize((160, 120)).save(folder / name, quality=95)
    return folder


@pytest.mark.slow
def test_retrieval_20_10_graph_on_all_64_photos(photo_sets, tiny_checkpoint, tmp_path):
    files, skipped = collect_images(photo_sets / CUP)
    assert len(files) == 64 and not skipped
    model = load_model(tiny_checkpoint)
    runner = PairInference(model, device="cpu", progress=False)
    prepared = PreparedImages(files, PreprocessConfig(size=64))
    job = PairwiseJob(photo_sets / CUP, tmp_path, RunConfig(graph="retrieval-20-10"))
    pairs, graph = build_pairs(files, job, runner, prepared)
    assert graph == "retrieval-20-10" and pairs == sorted(set(pairs)) and all(i < j for i, j in pairs)
    assert 20 * 19 / 2 <= len(pairs) < 64 * 63 / 2
    # each photo is paired with its 10 nearest photos under the encoder-token descriptor (fresh encodes)
    fresh = PairInference(model, device="cpu", progress=False)
    fresh.encode_images({i: prepared[i] for i in range(64)})
    desc = np.stack([global_descriptor(fresh.encodings[i].tokens) for i in range(64)]).astype(np.float64)
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    edges = set(pairs)
    for i in range(64):
        for j in np.argsort(-sim[i], kind="stable")[:10]:
            assert (min(i, j), max(i, j)) in edges
    adjacency = coo_matrix((np.ones(len(pairs)), tuple(np.array(pairs).T)), shape=(64, 64))
    assert connected_components(adjacency, directed=False)[0] == 1  # every photo reaches a key photo


def check_outputs(out, names: list[str], tau: float, min_matches: int = 16) -> list[dict]:
    """The record follows the rule (keep iff score >= tau and enough matches); CSV, pairs.txt and components
    agree with it. Returns the record's edges."""
    record = json.loads((out / "scene_graph.json").read_text())
    edges = record["edges"]
    for e in edges:
        assert e["kept"] == (e["score"] >= tau and (e["num_matches"] is None or e["num_matches"] >= min_matches))
    with open(out / "scene_graph.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["image1"], r["image2"], r["keep"]) for r in rows] == \
        [(e["image_i"], e["image_j"], str(int(e["kept"]))) for e in edges]
    kept = [(e["image_i"], e["image_j"]) for e in edges if e["kept"]]
    assert [tuple(line.split()) for line in (out / "pairs.txt").read_text().splitlines()] == kept
    index = {n: k for k, n in enumerate(names)}  # components = connected components of the kept edges
    ij = np.array([(index[a], index[b]) for a, b in kept]).reshape(-1, 2).T
    n = len(names)
    _, labels = connected_components(coo_matrix((np.ones(ij.shape[1]), tuple(ij)), shape=(n, n)), directed=False)
    groups = sorted((sorted(m for m in names if labels[index[m]] == lab) for lab in set(labels)),
                    key=lambda g: (-len(g), g[0]))
    assert record["components"] == [g for g in groups if len(g) > 1]
    assert set(record["isolated"]) == {g[0] for g in groups if len(g) == 1}
    return edges


@pytest.mark.slow
def test_pairwise_command_on_8_photos(subset, tiny_checkpoint, tmp_path):
    out = tmp_path / "out"
    argv = ["pairwise", str(subset), "--out", str(out), "--graph", "retrieval-20-10", "--weights",
            str(tiny_checkpoint), "--size", "64", "--device", "cpu", "-q"]
    assert main([*argv, "--tau", "0.5"]) == 0
    names = sorted(p.name for p in subset.iterdir())
    edges = check_outputs(out, names, tau=0.5)
    # retrieval-20-10 on 8 photos: every photo is a key, so every pair
    assert sorted((e["image_i"], e["image_j"]) for e in edges) == list(combinations(names, 2))
    store = ArtefactStore(out / "artefacts")
    arts = [store.load(k) for k in store.keys()]
    assert len(arts) == len(edges)
    assert all(a.has_geometry == (a.score >= 0.5) for a in arts)  # point maps and matches for kept pairs only

    # a stricter tau on the same folder: nothing to compute, the record splits the pairs
    stamps = {k: store.path(k).stat().st_mtime_ns for k in store.keys()}
    tau = float(np.median([e["score"] for e in edges]))
    assert main([*argv, "--tau", str(tau)]) == 0
    edges = check_outputs(out, names, tau=tau)
    assert 0 < sum(e["kept"] for e in edges) < len(edges)
    assert {k: store.path(k).stat().st_mtime_ns for k in store.keys()} == stamps


def test_pairwise_command_rejects_bad_graph_before_loading_weights(subset, tmp_path, capsys):
    argv = ["pairwise", str(subset), "--out", str(tmp_path / "out"), "--graph", "swin-x",
            "--weights", str(tmp_path / "missing.pth")]
    assert main(argv) == 2
    assert "unknown scene graph 'swin-x'" in capsys.readouterr().err
