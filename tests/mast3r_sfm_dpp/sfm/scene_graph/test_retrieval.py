"""Retrieval descriptors and similarity: hand-checkable global descriptors, ASMK on a synthetic codebook."""
from __future__ import annotations

import argparse
import collections
import pickle
import sys

import numpy as np
import pytest
import torch

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs
from mast3r_sfm_dpp.sfm.scene_graph.retrieval import (
    AsmkParams,
    AsmkRetriever,
    Whitening,
    codebook_path_for,
    global_descriptor,
    load_codebook,
    load_whitenings,
    similarity_matrix,
)


def test_global_descriptor_keeps_the_largest_tokens():
    e1, e2 = np.eye(8)[0], np.eye(8)[1]
    tokens = np.concatenate([np.tile(e2, (700, 1)), np.tile(5 * e1, (300, 1))])
    np.testing.assert_allclose(global_descriptor(tokens), e1, atol=1e-7)  # top 300 = the 5*e1 tokens
    # all tokens: weights 5 (x300) and 1 (x700) on the unit vectors e1, e2
    want = np.array([1500.0, 700.0] + [0] * 6) / np.hypot(1500, 700)
    np.testing.assert_allclose(global_descriptor(tokens, top_k=1000), want, atol=1e-7)


def test_global_descriptor_deterministic_and_input_types():
    rng = np.random.default_rng(0)
    tokens = rng.normal(size=(768, 1024)).astype(np.float32)
    d = global_descriptor(tokens)
    assert d.shape == (1024,) and d.dtype == np.float32
    assert abs(np.linalg.norm(d) - 1) < 1e-6
    np.testing.assert_array_equal(d, global_descriptor(tokens.copy()))
    np.testing.assert_array_equal(d, global_descriptor(torch.from_numpy(tokens)[None]))


def test_similarity_matrix_by_hand():
    d = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    r = 1 / np.sqrt(2)
    want = np.array([[1, 0, r], [0, 1, r], [r, r, 1]])
    np.testing.assert_allclose(similarity_matrix(d), want, atol=1e-12)


def _cluster_tokens(rng, base: np.ndarray, noise: float) -> np.ndarray:
    return base + noise * rng.normal(size=base.shape)


def test_global_similarity_separates_two_scenes_and_drives_the_graph():
    rng = np.random.default_rng(1)
    scenes = [rng.normal(size=(400, 64)) for _ in range(2)]
    tokens = [_cluster_tokens(rng, scenes[i // 4], 0.5) for i in range(8)]
    sim = similarity_matrix(np.stack([global_descriptor(t) for t in tokens]))
    same = np.equal.outer(np.arange(8) // 4, np.arange(8) // 4)
    assert sim[same & ~np.eye(8, dtype=bool)].min() > sim[~same].max()
    pairs = make_pairs(8, "retrieval-2-2", sim=sim, seed=3)
    assert sum((i < 4) != (j < 4) for i, j in pairs) == 1  # only the two key images link the scenes


# ---------------------------------------------------------------------- ASMK
def test_asmk_missing_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "asmk", None)
    with pytest.raises(UserError, match=r"pip install \.\[retrieval\]"):
        AsmkRetriever(np.eye(4, dtype=np.float32)).similarity_matrix([np.eye(4)] * 2)


def test_asmk_scores_by_hand():
    """One-hot codebook, residual sign patterns chosen by hand, single assignment on both sides.

    Word kernel: s = 1 - 2 * hamming / 32, kept if s >= 0, cubed; image score = sum over the query's words
    / (sqrt(#words query) * sqrt(#words database image)). (32 dimensions: asmk packs bits in 32-bit
    words, so narrower descriptors would be padded.)
    """
    pytest.importorskip("asmk")
    dim = 32
    codebook = 10 * np.eye(dim, dtype=np.float32)
    rng = np.random.default_rng(4)
    sa, sb = rng.choice([-1.0, 1.0], dim), rng.choice([-1.0, 1.0], dim)
    flip = lambda s, k: np.concatenate([-s[:k], s[k:]])  # noqa: E731
    word = lambda w, sign: 10 * np.eye(dim)[w] + 0.1 * sign  # noqa: E731
    x = np.stack([word(0, sa), word(1, sb)])
    y = np.stack([word(0, sa)])
    z = np.stack([word(0, flip(sa, 8)), word(1, flip(sb, 16))])  # s = 0.5 -> 0.125 and s = 0 -> 0
    w = np.stack([word(2, sa)])
    retr = AsmkRetriever(codebook, params=AsmkParams(multiple_assignment_query=1))
    sim = retr.similarity_matrix([x, y, z, w])
    r = 1 / np.sqrt(2)
    want = np.array([[1, r, 0.125 / 2, 0],
                     [r, 1, 0.125 * r, 0],
                     [0.125 / 2, 0.125 * r, 1, 0],
                     [0, 0, 0, 1]])
    np.testing.assert_allclose(sim, want, atol=1e-6)
    # rows are queries, columns database images: reordering the images reorders both
    perm = [2, 0, 3, 1]
    np.testing.assert_allclose(retr.similarity_matrix([[x, y, z, w][i] for i in perm]), sim[np.ix_(perm, perm)],
                               atol=1e-12)


def test_asmk_default_params_separate_scenes():
    pytest.importorskip("asmk")
    rng = np.random.default_rng(2)
    dim, words = 16, 64
    codebook = rng.normal(size=(words, dim)).astype(np.float32)
    def scene(word_ids):
        return codebook[word_ids] + 0.3 * rng.normal(size=(len(word_ids), dim))
    a, b = scene(rng.choice(32, 40)), scene(32 + rng.choice(32, 40))
    images = [a + 0.01 * rng.normal(size=a.shape), a + 0.01 * rng.normal(size=a.shape),
              b + 0.01 * rng.normal(size=b.shape), b + 0.01 * rng.normal(size=b.shape), a.copy(), a.copy()]
    sim = AsmkRetriever(codebook).similarity_matrix(images)
    same = np.equal.outer([0, 0, 1, 1, 0, 0], [0, 0, 1, 1, 0, 0])
    assert sim[same].min() > 3 * sim[~same].max()
    np.testing.assert_array_equal(sim[4], sim[5])  # exact duplicates score identically
    np.testing.assert_array_equal(sim[:, 4], sim[:, 5])
    ident = Whitening(np.zeros((1, dim)), np.eye(dim))  # identity whitening changes nothing
    np.testing.assert_allclose(AsmkRetriever(codebook, ident, ident).similarity_matrix(images), sim, atol=1e-12)


def test_asmk_selects_tokens_by_whitened_norm():
    white = Whitening(np.zeros((1, 3)), np.diag([10.0, 0.1, 1.0]))
    tokens = np.array([[1.0, 0, 0], [0, 5.0, 0], [0, 0, 2.0]])  # raw norms 1, 5, 2; whitened 10, 0.5, 2
    retr = AsmkRetriever(np.eye(3, dtype=np.float32), prewhiten=white, top_k=2)
    np.testing.assert_allclose(retr.local_descriptors(tokens), [[10, 0, 0], [0, 0, 2]])


def test_retrieval_files(tmp_path):
    mean, proj = np.arange(4.0)[None], np.diag([1.0, 2, 3, 4])
    ckpt = tmp_path / "demo_retrieval_trainingfree.pth"
    torch.save({"model": {"prewhiten.m": torch.tensor(mean), "prewhiten.p": torch.tensor(proj)},
                "args": argparse.Namespace(hdims=[], nfeat=300, prewhiten=True)}, ckpt)
    pre, post, args = load_whitenings(ckpt)
    assert post is None and args["nfeat"] == 300
    np.testing.assert_array_equal(pre(np.ones((1, 4))), [[1, 0, -3, -8]])
    assert codebook_path_for(ckpt) == tmp_path / "demo_retrieval_codebook.pkl"
    centroids = np.arange(12, dtype=np.float32).reshape(3, 4)
    codebook_path_for(ckpt).write_bytes(pickle.dumps(centroids))
    np.testing.assert_array_equal(load_codebook(codebook_path_for(ckpt)), centroids)
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps(collections.OrderedDict(a=1)))
    with pytest.raises(UserError, match="refused global collections.OrderedDict"):
        load_codebook(evil)
    torch.save({"model": {}, "args": argparse.Namespace(hdims=[1024])}, tmp_path / "mlp.pth")
    with pytest.raises(UserError, match="hidden layers"):
        load_whitenings(tmp_path / "mlp.pth")
