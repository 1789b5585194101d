"""The pair order and the bounded encoder cache of the pairwise stage, on a stand-in runner."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mast3r_sfm_dpp.sfm.pairwise.encodings import EncodingCache, bandwidth, pair_order
from mast3r_sfm_dpp.sfm.pairwise.resources import geometry_pair_bytes
from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs


class FakeEncoding:
    def __init__(self, tokens: int = 256):
        self.tokens = torch.zeros(tokens, 1024)  # 1 MiB
        self.pos = torch.zeros(0, 2, dtype=torch.long)


class FakeRunner:
    """Has the public surface the cache drives: encode_images, forget, encodings."""

    def __init__(self):
        self.encodings: dict = {}
        self.runs: list = []

    def encode_images(self, images: dict) -> None:
        for key in images:
            if key not in self.encodings:
                self.encodings[key] = FakeEncoding()
                self.runs.append(key)

    def forget(self, ids) -> None:
        for key in ids:
            self.encodings.pop(key, None)


def _run(pairs, budget_mb, chunk=8):
    runner = FakeRunner()
    order = pair_order(pairs)
    batches = [[pairs[k] for k in order[s:s + chunk]] for s in range(0, len(order), chunk)]
    cache = EncodingCache(runner, lambda i: i, budget_mb)
    cache.plan(batches)
    for batch in batches:
        cache.ensure(batch)
        assert all(v in runner.encodings for p in batch for v in p)
        cache.forget_unneeded()
    return cache, runner


@pytest.mark.parametrize("graph", ["swin-5", "logwin-4", "complete"])
def test_pair_order_is_a_permutation(graph):
    pairs = make_pairs(40, graph)
    order = pair_order(pairs)
    assert sorted(order) == list(range(len(pairs)))
    assert order == pair_order(pairs)  # deterministic


def test_window_graph_order_keeps_few_images_open():
    rng = np.random.default_rng(0)
    pairs = make_pairs(500, "swin-5")
    shuffled = [pairs[k] for k in rng.permutation(len(pairs))]  # the order must not depend on the input's
    assert bandwidth(shuffled, pair_order(shuffled)) <= 25  # a ring: both ends of the window stay open
    assert bandwidth(shuffled, list(range(len(shuffled)))) > 400


def test_each_image_is_encoded_once_within_the_budget():
    pairs = make_pairs(300, "swin-5")
    cache, runner = _run(pairs, budget_mb=24)  # about 24 encodings of 1 MiB
    assert cache.encoded == len(runner.runs) == 300 and cache.recomputed == 0
    assert cache.peak_bytes <= 40 * 2**20
    assert not runner.encodings  # nothing left once every pair is done


def test_a_budget_below_the_working_set_recomputes_and_counts():
    pairs = make_pairs(60, "swin-10")
    cache, runner = _run(pairs, budget_mb=4)
    assert cache.recomputed > 0 and cache.encoded == len(runner.runs) == 60 + cache.recomputed
    unbounded, _ = _run(pairs, budget_mb=None)
    assert unbounded.encoded == 60 and unbounded.recomputed == 0
    assert "recomputed" in cache.summary()


def test_artefact_size_estimate_matches_the_documented_figure():
    # artefact.py: about 4.0 MB per pair with geometry at 512x384 (float16 points), 6.4 MB with float32
    assert geometry_pair_bytes((384, 512), (384, 512)) == pytest.approx(4.0e6, rel=0.05)
    assert geometry_pair_bytes((384, 512), (384, 512), precision="float32") == pytest.approx(6.4e6, rel=0.05)
