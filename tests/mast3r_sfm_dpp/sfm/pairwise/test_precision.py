"""The int8 fast CPU mode and its accuracy guard, on the reference pairs with the tiny checkpoint.

The bound is checked on every case of the reference manifest that stores the official four-score, whatever its
size; the guard's logic on the cheapest of them (fewest pixels). The inputs are the case's own preprocessed
images (``img_p``/``img_q``), from which that score was computed. Whether int8 and float32 scores differ at all
depends on the CPU's int8 kernels: only the bound is asserted, and the int8 path is shown to have run by its
quantized modules (or the guard's log line), not by a changed score.
"""
from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from backbone.checkpoint import load_model
from backbone.preprocess import PreprocessConfig, PreprocessedImage, to_uint8
from backbone.quantize import QUANTIZED_PARTS, quantized_copy
from heads.vote import vote_probs
from mast3r_sfm_dpp.classifier.scoring import score_pairs
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise import precision
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts

QLinear = torch.ao.nn.quantized.dynamic.Linear


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


def _stored_input(z, view: str) -> PreprocessedImage:
    """The reference's own preprocessed image ``img_{view}`` (network input of the official scores)."""
    img = torch.from_numpy(z[f"img_{view}"])
    height, width = img.shape[-2:]
    return PreprocessedImage(img, z[f"true_shape_{view}"].astype(np.int32), np.eye(3), (width, height),
                             to_uint8(img))


@pytest.fixture(scope="module")
def cases(reference, manifest) -> list[tuple[str, dict[int, PreprocessedImage], np.lib.npyio.NpzFile]]:
    """(name, {0: p, 1: q}, npz) of every manifest case that stores the official four-score."""
    out = []
    for case in manifest["cases"]:
        z = np.load(reference / case["npz"])
        if "score_four_score" in z.files:
            out.append((case["name"], {0: _stored_input(z, "p"), 1: _stored_input(z, "q")}, z))
    assert out, "no case of the reference manifest stores score_four_score"
    return out


@pytest.fixture(scope="module")
def case(cases) -> tuple[dict[int, PreprocessedImage], np.lib.npyio.NpzFile]:
    """({0: p, 1: q}, npz) of the cheapest case (fewest pixels): for the guard's logic, not the bound."""
    _, images, z = min(cases, key=lambda c: sum(im.img[0, 0].numel() for im in c[1].values()))
    return images, z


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


@pytest.mark.slow
def test_int8_scores_of_the_reference_pair_within_the_bound(model, cases):
    """int8 vs the official float32 score of every reference pair: within MAX_SCORE_DEVIATION."""
    fast = precision.pair_runner(model, fast_cpu=True)
    assert isinstance(fast.model.enc_blocks[0].attn.qkv, QLinear)  # the int8 path is the one that runs
    for name, images, z in cases:
        fast.forget(list(fast.encodings))
        got = precision.probe_scores(fast, images.__getitem__, [(0, 1)], _four)[0]
        official = float(z["score_four_score"])
        assert abs(got - official) <= precision.MAX_SCORE_DEVIATION, f"{name}: int8 {got:.6f} vs {official:.6f}"
        # equal scores are possible (CPU-dependent int8 kernels): logged, not asserted
        print(f"{name}: int8 score {got:.7f}, official float32 {official:.7f}, deviation {abs(got - official):.2g}")


@pytest.mark.slow
def test_guard_accepts_then_refuses(model, case, monkeypatch, caplog):
    images, z = case
    exact = float(z["score_four_score"])
    far = 0.0 if exact >= 0.5 else 1.0  # a tau no bounded deviation can cross
    runner, check = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=far,
                                             fast_cpu=True)
    assert check.probed == 1 and check.accepted and check.flipped == 0
    assert 0 <= check.max_deviation <= precision.MAX_SCORE_DEVIATION
    assert isinstance(runner.model.enc_blocks[0].attn.qkv, QLinear)
    if check.max_deviation == 0:
        pytest.skip("int8 and float32 scores are identical on this CPU: no tau lies between them, the refusal "
                    "cannot be provoked (the acceptance was checked)")

    # tau between the two scores: the pair would change side -> float32, with a warning
    tau = (exact + precision.probe_scores(runner, images.__getitem__, [(0, 1)], _four)[0]) / 2
    with caplog.at_level(logging.WARNING):
        runner2, check2 = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=tau,
                                                   fast_cpu=True)
    assert not check2.accepted and check2.flipped == 1
    assert runner2.model is model and "refused" in caplog.text
    assert set(runner2.encodings) == {0, 1}  # the probe's float32 encodings are kept

    monkeypatch.setattr(precision, "MAX_SCORE_DEVIATION", check.max_deviation / 2)
    _, check3 = precision.guarded_runner(model, images.__getitem__, [(0, 1)], score=_four, tau=far, fast_cpu=True)
    assert not check3.accepted and check3.flipped == 0


def test_fast_mode_refusals(model):
    with pytest.raises(UserError, match="CPU only"):
        precision.pair_runner(model, device="cuda", fast_cpu=True)
    with pytest.raises(UserError, match="autocast"):
        precision.pair_runner(model, autocast=torch.bfloat16, fast_cpu=True)
    runner, check = precision.guarded_runner(model, None, [(0, 1)], score=_four, tau=0.8)
    assert check is None and runner.model is model


@pytest.mark.slow
def test_score_pairs_fast_cpu(model, case, caplog):
    images, z = case
    prepared = [images[0], images[1]]
    exact = score_pairs(prepared, [(0, 1)], model, progress=False)[0]
    far = 0.0 if exact.score >= 0.5 else 1.0  # a tau no bounded deviation can cross: the guard accepts
    with caplog.at_level(logging.INFO, logger=precision.__name__):
        fast = score_pairs(prepared, [(0, 1)], model, progress=False, fast_cpu=True, tau=far)[0]
    assert abs(exact.score - float(z["score_four_score"])) <= 1e-5
    assert abs(fast.score - exact.score) <= precision.MAX_SCORE_DEVIATION
    assert "fast CPU mode (int8)" in caplog.text  # the guard accepted: the int8 runner scored


@pytest.mark.slow
def test_pairwise_stage_fast_cpu(model, reference, manifest, tmp_path, caplog):
    """run_pairwise with ``fast_cpu``: same artefact set, scores within the bound of float32, geometry present."""
    src = Image.open(reference / manifest["cases"][0]["q"]).convert("RGB").resize((160, 120))
    for k in range(3):
        src.crop((12 * k, 7 * k, 12 * k + 64, 7 * k + 48)).save(tmp_path / f"view{k}.png")
    images = validate_images(discover_images(tmp_path))[0]
    pairs, pre = [(0, 1), (1, 2), (0, 2)], PreprocessConfig(size=64)
    out = {}
    for fast in (False, True):
        store = ArtefactStore(tmp_path / f"store{fast}")
        caplog.clear()
        with caplog.at_level(logging.INFO, logger=precision.__name__):
            arts, stats = compute_artefacts(images, pairs, model, "w", store,
                                            PairwiseConfig(geometry="all", fast_cpu=fast), pre, progress=False)
        assert ("fast CPU mode (int8)" in caplog.text) == fast  # the int8 runner ran exactly when asked
        assert stats.computed == 3 and stats.with_geometry == 3
        out[fast] = np.array([a.score for a in arts])
    assert np.abs(out[True] - out[False]).max() <= precision.MAX_SCORE_DEVIATION
    # whether int8 changes the scores at all depends on the CPU's kernels: not asserted


# ---------------------------------------------------------------------------------------------- probe choice
class _StubRunner:
    """A runner whose (2, 2, 2) logits per pair come from ``logit(pair)`` (positive class of every head)."""

    def __init__(self, logit):
        self.logit, self.encodings, self.model = logit, {}, None

    def encode_images(self, images):
        self.encodings.update(images)

    def forget(self, ids):
        for key in list(ids):
            self.encodings.pop(key, None)

    def run_pairs(self, pairs):
        out = []
        for pair in pairs:
            logits = torch.zeros(2, 2, 2)
            logits[..., 1] = self.logit(pair)
            out.append(SimpleNamespace(logits=logits))
        return out


def _guard_with(monkeypatch, pairs, moved: dict, tau: float = 0.99):
    """The guard on ``pairs`` when int8 moves the pairs of ``moved`` (pair -> logit change) and no other."""
    exact, fast = _StubRunner(lambda p: 0.0), _StubRunner(lambda p: moved.get(p, 0.0))
    monkeypatch.setattr(precision, "pair_runner", lambda model, fast_cpu=False, **kwargs: fast if fast_cpu else exact)
    model = SimpleNamespace(has_dg_heads=True)
    runner, check = precision.guarded_runner(model, lambda i: torch.zeros(1, 3, 16, 16), pairs, score=_four,
                                             tau=tau, fast_cpu=True)
    return runner is fast, check


def test_probe_count_and_spread():
    assert [precision.probe_count(n) for n in (0, 1, 3, 4, 10, 80, 81, 1000)] == [0, 1, 3, 4, 4, 4, 5, 50]
    pairs = [(k, k + 1) for k in range(100)]
    probed = precision.probe_pairs(pairs)
    assert len(probed) == precision.probe_count(100) == 5
    assert probed[0] == pairs[0] and probed[-1] == pairs[-1]  # the whole run, not its first pairs
    assert probed == sorted(set(probed))
    assert precision.probe_pairs(pairs[:3]) == pairs[:3]


def test_guard_refuses_a_deviation_beyond_the_first_pairs(monkeypatch):
    """A pair far from the start of the run that int8 moves by 0.05 is probed, and the run stays float32."""
    pairs = [(k, k + 1) for k in range(40)]
    assert pairs[-1] in precision.probe_pairs(pairs) and pairs[-1] not in pairs[:2]
    used_fast, check = _guard_with(monkeypatch, pairs, {pairs[-1]: 0.2})  # 0.5 -> 0.55
    assert not used_fast and not check.accepted
    assert check.probed == precision.probe_count(40) and check.max_deviation == pytest.approx(0.0498, abs=1e-3)


def test_guard_accepts_deviations_within_the_bound(monkeypatch):
    pairs = [(k, k + 1) for k in range(40)]
    used_fast, check = _guard_with(monkeypatch, pairs, {p: 0.02 for p in pairs})  # 0.5 -> 0.505
    assert used_fast and check.accepted and 0.004 < check.max_deviation <= precision.MAX_SCORE_DEVIATION
    used_fast, check = _guard_with(monkeypatch, pairs, {p: 0.02 for p in pairs}, tau=0.502)  # all cross tau
    assert not used_fast and check.flipped == check.probed
