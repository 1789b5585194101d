"""Full-size (ViT-L/512) network: opt in with ``MAST3R_FULLSIZE_TESTS=1`` (a few minutes on a 2-core CPU, ~4 GB).

The official weights cannot be downloaded here, so the model has seeded random weights; what is checked is
what does not depend on the weights: a checkpoint in the official layout round-trips to exactly the
official state-dict listing, and "encode once, decode many" with batching (the pairwise stage's path)
gives the same logits and point maps as one pair at a time at the real size and token grid (32 x 24).
"""
from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from backbone.checkpoint import load_model, save_checkpoint
from backbone.config import DGPP_VITL_512
from backbone.inference import PairInference
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig

pytestmark = pytest.mark.fullsize

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "images"


@pytest.fixture(scope="module")
def fullsize_checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = MASt3R(DGPP_VITL_512)
    path = save_checkpoint(tmp_path_factory.mktemp("fullsize") / "checkpoint-random-dgpp.pth", model)
    del model
    return path


def test_official_layout_round_trips_to_the_listing(fullsize_checkpoint, reference, manifest):
    with open(reference / manifest["full_size_state_dicts"]["dpp"], newline="") as f:
        rows = {r["key"]: r for r in csv.DictReader((line for line in f if not line.startswith("#")), delimiter="\t")}
    model = load_model(fullsize_checkpoint)
    state = model.state_dict()
    assert set(state) == set(rows)
    for key, row in rows.items():
        assert tuple(state[key].shape) == tuple(int(s) for s in row["shape"].split(",")), key


def test_batched_encode_once_equals_one_pair_at_a_time(fullsize_checkpoint):
    model = load_model(fullsize_checkpoint)
    images = [PreprocessConfig(size=512).load(EXAMPLES / f"view_{k:02d}.jpg") for k in range(3)]
    assert images[0].img.shape[-2:] == (384, 512)
    pairs = [(0, 1), (1, 2)]
    batched = PairInference(model, device="cpu", batch_size=2, progress=False)
    batched.encode_images(dict(enumerate(images)))
    together = {(r.i, r.j): r for r in batched.run_pairs(pairs, geometry=True)}
    for i, j in pairs:
        alone = PairInference(model, device="cpu", batch_size=1, progress=False)
        alone.encode_images({i: images[i], j: images[j]})
        (single,) = alone.run_pairs([(i, j)], geometry=True)
        torch.testing.assert_close(together[(i, j)].logits, single.logits, rtol=1e-4, atol=1e-4)
        for view in ("ii", "ji", "jj", "ij"):
            for name in ("pts3d", "conf", "desc"):
                torch.testing.assert_close(getattr(getattr(together[(i, j)].geometry, view), name),
                                           getattr(getattr(single.geometry, view), name), rtol=1e-4, atol=1e-4)
