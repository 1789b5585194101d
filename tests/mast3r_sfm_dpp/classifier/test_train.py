"""Head training on the tiny reference backbone with a synthetic pair set generated here.

True matches are two crops of the same textured image, doppelgangers crops of two different ones.
One uninterrupted run (A) and one run stopped after an epoch and resumed (B, started from a plain
MASt3R checkpoint, i.e. without classifier heads) share one feature cache.
"""
from __future__ import annotations

import colorsys
import json

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.checkpoint import (
    SAFE_GLOBALS,
    load_model,
    read_checkpoint,
    save_checkpoint,
)
from backbone.config import ModelConfig
from mast3r_sfm_dpp.classifier.evaluate import EvalConfig, evaluate
from mast3r_sfm_dpp.classifier.train import (
    CHECKPOINT_NAME,
    CONFIG_NAME,
    HISTORY_NAME,
    LOSS_LOG_NAME,
    TrainConfig,
    _prepare_out_dir,
    _read_history,
    pair_loss,
    train,
)
from mast3r_sfm_dpp.cli import main as cli_main
from mast3r_sfm_dpp.core.errors import UserError

W, H = 48, 32  # network size 48 -> 3 x 2 tokens per image: cheap heads
SOURCES = 8
TRAIN_PAIRS, TEST_PAIRS = 64, 32
EPOCHS, LR = 2, 5e-4
HEADS = ("head3.", "head4.")


def _source(k: int) -> np.ndarray:
    """A textured image with its own hue: smooth noise around a saturated base colour."""
    rng = np.random.default_rng(100 + k)
    base = np.array(colorsys.hsv_to_rgb(k / SOURCES, 0.8, 0.8)) * 255
    out = np.empty((3 * H, 3 * W, 3))
    for c in range(3):
        blocks = rng.normal(size=(3 * H // 8, 3 * W // 8))
        out[..., c] = base[c] + 25 * np.kron(blocks, np.ones((8, 8)))
    return np.clip(out, 0, 255).astype(np.uint8)


def _make_pairs(root, name: str, n: int, seed: int, sources: list[np.ndarray]) -> str:
    """``n`` pairs (half true matches) of random crops, as PNG files and a CSV pair file."""
    rng = np.random.default_rng(seed)

    def crop(img: np.ndarray) -> Image.Image:
        y, x = rng.integers(0, img.shape[0] - 2 * H + 1), rng.integers(0, img.shape[1] - 2 * W + 1)
        return Image.fromarray(img[y:y + 2 * H:2, x:x + 2 * W:2])

    rows = []
    for i in range(n):
        label = i % 2
        a = int(rng.integers(SOURCES))
        b = a if label else int((a + 1 + rng.integers(SOURCES - 1)) % SOURCES)
        crop(sources[a]).save(root / f"{name}_{i}a.png")
        crop(sources[b]).save(root / f"{name}_{i}b.png")
        rows.append(f"{name}_{i}a.png,{name}_{i}b.png,{label}\n")
    (root / f"{name}.csv").write_text("image1,image2,label\n" + "".join(rows))
    return str(root / f"{name}.csv")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny_checkpoint, one_thread):
    root = tmp_path_factory.mktemp("train")
    data = root / "pairs"
    data.mkdir()
    sources = [_source(k) for k in range(SOURCES)]
    train_csv = _make_pairs(data, "train", TRAIN_PAIRS, 1, sources)
    test_csv = _make_pairs(data, "test", TEST_PAIRS, 2, sources)
    cache = root / "cache"
    common = dict(data=[train_csv], lr=LR, size=W, cache_dir=str(cache))

    # A: from the tiny DG++ checkpoint with re-initialised heads, uninterrupted
    ckpt_a = train(TrainConfig(out_dir=str(root / "A"), weights=str(tiny_checkpoint), reinit_heads=True,
                               epochs=EPOCHS, **common))

    # B: from a plain MASt3R checkpoint (no head3/head4), one epoch through the CLI, then resumed
    plain = root / "mast3r_plain.pth"
    save_checkpoint(plain, load_model(tiny_checkpoint, require_dg_heads=False))
    cli = ["train", "--data", train_csv, "--weights", str(plain), "--out", str(root / "B"), "--lr", str(LR),
           "--size", str(W), "--cache-dir", str(cache)]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TQDM_DISABLE", "1")
        assert cli_main(cli + ["--epochs", "1"]) == 0
        history_b1 = json.loads((root / "B" / HISTORY_NAME).read_text())
        torch.manual_seed(12345)  # as if in a new process: the RNG state must come from the checkpoint
        assert cli_main(cli + ["--epochs", str(EPOCHS), "--resume"]) == 0
    return dict(root=root, a=ckpt_a, b=root / "B" / CHECKPOINT_NAME, test_csv=test_csv, history_b1=history_b1,
                common=common)


@pytest.mark.slow
def test_training_reduces_the_loss_and_learns(runs, monkeypatch, record_property):
    history = json.loads((runs["a"].parent / HISTORY_NAME).read_text())
    assert [h["epoch"] for h in history] == list(range(EPOCHS))
    assert history[-1]["mean_loss"] < history[0]["mean_loss"] - 0.05
    log_rows = (runs["a"].parent / LOSS_LOG_NAME).read_text().splitlines()
    assert log_rows[0] == "epoch,step,loss,seconds" and len(log_rows) == 1 + EPOCHS * TRAIN_PAIRS // 8
    # features went through the backbone in the first epoch only; later epochs read the cache
    assert [h["pairs_through_backbone"] for h in history] == [TRAIN_PAIRS] + [0] * (EPOCHS - 1)
    entries = list((runs["root"] / "cache").glob("*/*.pt"))
    assert len(entries) == TRAIN_PAIRS
    n, e, d = (H // 16) * (W // 16), 1024, 64  # tokens per image, encoder and decoder widths of the tiny model
    assert all(p.stat().st_size < 4 * 2 * n * (e + 6 * d) + 8192 for p in entries)  # no stray batch storage

    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(runs["root"] / "weights_cache"))
    report = evaluate(EvalConfig(data=[runs["test_csv"]], out_dir=str(runs["root"] / "eval"), weights=str(runs["a"]),
                                 size=W))
    test = report["subsets"]["test"]
    record_property("held_out_ap", test["ap"])
    record_property("mean_loss_per_epoch", [h["mean_loss"] for h in history])
    print(f"held-out AP {test['ap']:.4f}, ROC AUC {test['roc_auc']:.4f}; mean loss per epoch",
          [round(h["mean_loss"], 4) for h in history])
    assert test["num_pairs"] == TEST_PAIRS
    assert test["ap"] >= 0.9, test


@pytest.mark.slow
def test_checkpoint_loads_back_with_only_the_heads_changed(runs, tiny_checkpoint):
    state, config, info = read_checkpoint(runs["a"])
    ref, ref_config, _ = read_checkpoint(tiny_checkpoint)
    assert info.layout == "official" and config == ref_config
    assert set(state) == set(ref)
    heads = [k for k in state if k.startswith(HEADS)]
    assert len(heads) == 80
    for key in state:
        if key.startswith(HEADS):
            assert not torch.equal(state[key], ref[key]), key
        else:
            assert torch.equal(state[key], ref[key]), f"backbone tensor {key} changed"
    model = load_model(runs["a"], require_dg_heads=True)
    assert model.has_dg_heads and not model.training
    with torch.serialization.safe_globals(SAFE_GLOBALS):
        raw = torch.load(runs["a"], map_location="cpu", weights_only=True)
    assert raw["epoch"] == EPOCHS - 1 and raw["args"].train_lr == LR and raw["args"].train_epochs == EPOCHS
    assert ModelConfig.from_constructor_string(raw["args"].model) == ref_config
    assert len(raw["optimizer"]["state"]) == len([k for k in heads if "layer_rn" not in k])


@pytest.mark.slow
def test_resumed_run_equals_the_uninterrupted_one(runs):
    a, _, _ = read_checkpoint(runs["a"])
    b, _, _ = read_checkpoint(runs["b"])
    assert set(a) == set(b)
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"{len(different)} tensors differ, e.g. {different[:3]}"
    # B started from the cache A filled, and its log holds both epochs
    assert runs["history_b1"][0]["pairs_through_backbone"] == 0
    history_b = json.loads((runs["b"].parent / HISTORY_NAME).read_text())
    assert [h["epoch"] for h in history_b] == list(range(EPOCHS))
    history_a = json.loads((runs["a"].parent / HISTORY_NAME).read_text())
    assert [h["mean_loss"] for h in history_b] == [h["mean_loss"] for h in history_a]


@pytest.mark.slow
def test_run_folder_and_option_errors(runs, tmp_path):
    common = runs["common"]
    with pytest.raises(UserError, match="exists: pass --resume"):
        train(TrainConfig(out_dir=str(runs["a"].parent), weights="unused", **common))
    with pytest.raises(UserError, match=r"cannot resume with different options: lr"):
        train(TrainConfig(out_dir=str(runs["a"].parent), weights="unused", resume=True,
                          **{**common, "lr": 1e-3}))
    with pytest.raises(UserError, match="nothing to resume from"):
        train(TrainConfig(out_dir=str(tmp_path / "new"), resume=True, **common))
    with pytest.raises(UserError, match="cannot be combined with augmentations"):
        TrainConfig(out_dir=str(tmp_path), random_crop=True, **common)
    with pytest.raises(UserError, match="unknown loss"):
        TrainConfig(data=["x.csv"], out_dir=str(tmp_path), loss="hinge")


def test_the_earlier_amp_switch_is_autocast_none(tmp_path):
    with pytest.warns(DeprecationWarning, match="autocast=None"):
        old = TrainConfig(data=["x.csv"], out_dir=str(tmp_path), amp=False)
    assert old.autocast is None and "amp" not in old.to_dict()
    with pytest.warns(DeprecationWarning):
        assert TrainConfig(data=["x.csv"], out_dir=str(tmp_path), amp=True).autocast == "bf16"
    saved = {**TrainConfig(["x.csv"], str(tmp_path)).to_dict(), "amp": False}  # an earlier release's float32 run
    assert TrainConfig.from_dict(saved) == TrainConfig(["x.csv"], str(tmp_path), autocast=None)
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"x")
    (tmp_path / CONFIG_NAME).write_text(json.dumps(saved))
    with pytest.raises(UserError, match="cannot resume with different options: autocast"):  # not resumed in bf16
        _prepare_out_dir(TrainConfig(["x.csv"], str(tmp_path), resume=True))
    assert _prepare_out_dir(TrainConfig(["x.csv"], str(tmp_path), resume=True, autocast=None)) == \
        tmp_path / CHECKPOINT_NAME


@pytest.mark.parametrize("content, message", [
    ('[{"epoch": 0,', r"history\.json:1: training history is not valid JSON"),
    ('{"epoch": 0}', r"history\.json: not a training history"),
    ('[{"loss": 1}]', r"history\.json: not a training history"),
])
def test_a_damaged_history_stops_a_resume_naming_the_file(tmp_path, content, message):
    path = tmp_path / HISTORY_NAME
    path.write_text(content)
    with pytest.raises(UserError, match=message):
        _read_history(path, 1)
    path.write_text(json.dumps([{"epoch": 0, "mean_loss": 0.5}, {"epoch": 1, "mean_loss": 0.4}]))
    assert _read_history(path, 1) == [{"epoch": 0, "mean_loss": 0.5}]
    assert _read_history(tmp_path / "absent.json", 1) == []


def test_pair_loss_cross_entropy_and_focal():
    logits = torch.tensor([[[2.0, 0.0], [0.0, 1.0]], [[0.5, 0.5], [-1.0, 3.0]]])  # (B=2, K=2, 2)
    labels = torch.tensor([1, 0])
    p = torch.softmax(logits, -1)
    p_true = torch.stack([p[0, :, 1], p[1, :, 0]])  # probability of each prediction's true class
    expected_ce = -torch.log(p_true).mean()
    assert torch.allclose(pair_loss(logits, labels, "ce"), expected_ce)
    expected_focal = (-(1 - p_true) ** 2 * torch.log(p_true)).mean()
    assert torch.allclose(pair_loss(logits, labels, "focal", gamma=2.0), expected_focal)
    assert torch.allclose(pair_loss(logits, labels, "focal", gamma=0.0), expected_ce)
