"""``progress=False`` silences every progress bar of each public entry point that has the option.

Every bar goes through :func:`backbone.progress.progress_bar` (``tests/mast3r_sfm_dpp/core/test_progress.py``
checks that no other module creates one); here its tqdm is replaced by one that records each bar, so that a
test sees the bars an entry point makes and whether they were silenced, and stderr is checked to be free of them.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest
from PIL import Image
from tqdm.auto import tqdm

import backbone.progress
from backbone.checkpoint import load_model
from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp import RunConfig, reconstruct, score_pairs
from mast3r_sfm_dpp.classifier.evaluate import EvalConfig, evaluate
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.scene_graph.retrieval import AsmkRetriever
from mast3r_sfm_dpp.sfm.video import VideoConfig, extract_frames
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture
def bars(monkeypatch):
    """``[(desc, silenced)]`` of every bar made while the test runs."""
    made = []

    class Recording(tqdm):
        def __init__(self, *args, **kwargs):
            made.append((kwargs.get("desc"), kwargs.get("disable") is True))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(backbone.progress, "tqdm", Recording)
    return made


def assert_silenced(bars, capsys, *expected: str) -> None:
    """Bars ``expected`` (at least) were made, every bar was silenced, and none reached stderr."""
    names = {desc for desc, _ in bars}
    assert set(expected) <= names, names
    assert all(silenced for _, silenced in bars), bars
    err = capsys.readouterr().err
    assert not any(desc and f"{desc}:" in err for desc in names) and "it/s" not in err, err


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


def test_reconstruct(tiny_checkpoint, prepared_run, tmp_path, bars, capsys):
    """images, pairwise, alignment and export of a run (synthetic artefacts, loaded rather than computed)."""
    scene = make_scene(SyntheticConfig(n_images=3, width=96, height=64, span_deg=40, graph="complete", preset="clean",
                                       seed=4))
    prep = prepared_run(scene, tmp_path)
    config = RunConfig(weights=str(tiny_checkpoint), pairs_file=str(prep.pairs_file),
                       preprocess=PreprocessConfig(size=96), align=AlignConfig(level="coarse", niter1=20),
                       viewer=False, depth_maps=False)
    result = reconstruct(prep.photos, prep.out, config, progress=False)
    assert result.reconstruction.components
    assert_silenced(bars, capsys, "checking images", "coarse", "export")


def test_score_pairs_and_pair_inference(model, tmp_path, bars, capsys):
    rng = np.random.default_rng(0)
    paths = []
    for k in range(2):
        paths.append(tmp_path / f"{k}.png")
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(paths[-1])
    pre = PreprocessConfig(size=96)
    assert len(score_pairs(paths, [(0, 1)], model, preprocess=pre, progress=False)) == 1
    runner = PairInference(model, device="cpu", progress=False)
    runner.encode_images({k: pre.load(p) for k, p in enumerate(paths)})
    assert len(list(runner.iter_pairs([(0, 1)]))) == 1
    assert_silenced(bars, capsys, "encode", "score", "pairs")

    runner = PairInference(model, device="cpu")  # the control: the same bars are shown by default
    runner.encode_images({k: pre.load(p) for k, p in enumerate(paths)})
    assert bars[-1] == ("encode", False)


def test_evaluate(tiny_checkpoint, tmp_path, bars, capsys, caplog):
    """Also: its stages log their time and peak memory (core.timing.stage_timer)."""
    rng = np.random.default_rng(1)
    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(tmp_path / f"{k}.png")
    (tmp_path / "pairs.csv").write_text("image1,image2,label\n0.png,1.png,1\n1.png,0.png,0\n")
    config = EvalConfig(data=[str(tmp_path / "pairs.csv")], out_dir=str(tmp_path / "eval"),
                        weights=str(tiny_checkpoint), size=96)
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp"):
        assert evaluate(config, progress=False)["subsets"]
    assert_silenced(bars, capsys, "encode", "score")
    assert [r.getMessage().split(":")[0] for r in caplog.records if r.getMessage().startswith("stage ")] == [
        "stage network", "stage scoring"]


def test_extract_frames(write_video, tmp_path, bars, capsys):
    video = write_video(tmp_path / "clip.mp4", 6)
    assert extract_frames(video, tmp_path / "frames", VideoConfig(every=1), progress=False).used
    assert_silenced(bars, capsys, "frames")


def test_asmk_similarity(bars, capsys):
    pytest.importorskip("asmk")
    codebook = 10 * np.eye(32, dtype=np.float32)
    tokens = [10 * np.eye(32)[:2] + 0.1, 10 * np.eye(32)[1:3] - 0.1]
    assert AsmkRetriever(codebook).similarity_matrix(tokens, progress=False).shape == (2, 2)
    assert_silenced(bars, capsys, "retrieval descriptors", "retrieval queries")
