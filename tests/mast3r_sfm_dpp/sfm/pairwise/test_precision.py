"""The int8 fast CPU mode and its accuracy guard, on the reference pair with the tiny checkpoint."""
from __future__ import annotations

import logging

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from backbone.checkpoint import load_model
from backbone.preprocess import PreprocessConfig
from backbone.quantize import QUANTIZED_PARTS, quantized_copy
from heads.vote import vote_probs
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise import precision
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, run_pairwise

QLinear = torch.ao.nn.quantized.dynamic.Linear


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.fixture(scope="module")
def case(reference, manifest):
    case = next(c for c in manifest["cases"] if c["size"] == 224)
    pre = PreprocessConfig(size=224)
    images = {0: pre.load(reference / case["p"]), 1: pre.load(reference / case["q"])}
    return images, np.load(reference / case["npz"])


def _four(p: np.ndarray) -> np.ndarray:
    return vote_probs(p, "four")[0]


def test_quantized_copy_shares_floats_and_leaves_the_original(model):
    q = quantized_copy(model)
    for part in QUANTIZED_PARTS:
        linears = [m for m in q.get_submodule(part).modules() if type(m) is nn.Linear]
        assert not linears, f"{part}: float linears left"
        assert any(isinstance(m, QLinear) for m in q.get_submodule(part).modules())
        assert not any(isinstance(m, QLinear) for m in model.get_submodule(part).modules())
    assert type(q.downstream_head1.head_local_features.fc1) is nn.Linear  # 3D/descriptor heads stay float32
    assert type(q.head3.proj) is nn.Linear and type(q.head4.feat_proj) is nn.Linear
    assert q.enc_blocks[0].norm1.weight is model.enc_blocks[0].norm1.weight
    assert q.head3.transformer_encoder.layers[0].self_attn.in_proj_weight is \
        model.head3.transformer_encoder.layers[0].self_attn.in_proj_weight


def test_int8_scores_of_the_reference_pair_within_the_bound(model, case):
    """int8 vs the official float32 score of the reference pair: within MAX_SCORE_DEVIATION, yet not identical."""
    images, z = case
    fast = precision.pair_runner(model, fast_cpu=True)
    got = precision.probe_scores(fast, images.__getitem__, [(0, 1)], _four)[0]
    official = float(z["score_four_score"])
    assert abs(got - official) <= precision.MAX_SCORE_DEVIATION
    assert got != official  # the int8 path really ran


def test_guard_accepts_then_refuses(model, case, monkeypatch, caplog):
    images, z = case
    runner, check = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=0.8,
                                             fast_cpu=True)
    exact = float(z["score_four_score"])
    assert check.probed == 1 and check.accepted and check.flipped == 0
    assert 0 < check.max_deviation <= precision.MAX_SCORE_DEVIATION
    assert isinstance(runner.model.enc_blocks[0].attn.qkv, QLinear)

    # tau between the two scores: the pair would change side -> float32, with a warning
    tau = (exact + precision.probe_scores(runner, images.__getitem__, [(0, 1)], _four)[0]) / 2
    with caplog.at_level(logging.WARNING):
        runner2, check2 = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=tau,
                                                   fast_cpu=True)
    assert not check2.accepted and check2.flipped == 1
    assert runner2.model is model and "refused" in caplog.text
    assert set(runner2.encodings) == {0, 1}  # the probe's float32 encodings are kept

    monkeypatch.setattr(precision, "MAX_SCORE_DEVIATION", check.max_deviation / 2)
    _, check3 = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=0.8, fast_cpu=True)
    assert not check3.accepted and check3.flipped == 0


def test_fast_mode_refusals(model):
    with pytest.raises(UserError, match="CPU only"):
        precision.pair_runner(model, device="cuda", fast_cpu=True)
    with pytest.raises(UserError, match="autocast"):
        precision.pair_runner(model, autocast=torch.bfloat16, fast_cpu=True)
    runner, check = precision.guarded_runner(model, None, [(0, 1)], score=_four, tau=0.8)
    assert check is None and runner.model is model


def test_score_pairs_fast_cpu(model, case):
    images, z = case
    prepared = [images[0], images[1]]
    exact = score_pairs(prepared, [(0, 1)], model, progress=False)[0]
    fast = score_pairs(prepared, [(0, 1)], model, progress=False, fast_cpu=True)[0]
    assert abs(exact.score - float(z["score_four_score"])) <= 1e-5
    assert 0 < abs(fast.score - exact.score) <= precision.MAX_SCORE_DEVIATION


def test_pairwise_stage_fast_cpu(model, reference, manifest, tmp_path):
    """run_pairwise with ``fast_cpu``: same artefact set, scores within the bound of float32, geometry present."""
    src = Image.open(reference / manifest["cases"][0]["q"]).convert("RGB").resize((160, 120))
    for k in range(3):
        src.crop((12 * k, 7 * k, 12 * k + 64, 7 * k + 48)).save(tmp_path / f"view{k}.png")
    images = validate_images(discover_images(tmp_path))[0]
    pairs, pre = [(0, 1), (1, 2), (0, 2)], PreprocessConfig(size=64)
    out = {}
    for fast in (False, True):
        store = ArtefactStore(tmp_path / f"store{fast}")
        arts, stats = run_pairwise(images, pairs, model, "w", store, PairwiseConfig(geometry="all", fast_cpu=fast),
                                   pre, progress=False)
        assert stats.computed == 3 and stats.with_geometry == 3
        out[fast] = np.array([a.score for a in arts])
    assert np.abs(out[True] - out[False]).max() <= precision.MAX_SCORE_DEVIATION
    assert not np.array_equal(out[True], out[False])
