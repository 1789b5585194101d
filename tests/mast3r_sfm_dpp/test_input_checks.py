"""Every option and input is checked before any work: in the config dataclasses (so the library, the
command line and saved configs are refused alike), for devices, image files, image names and output paths."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.classifier.evaluate import EvalConfig
from mast3r_sfm_dpp.classifier.scoring import ScoringConfig
from mast3r_sfm_dpp.classifier.train import TrainConfig
from mast3r_sfm_dpp.core.config import config_from_dict
from mast3r_sfm_dpp.core.device import available_devices, resolve_device
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.outputs import check_output_file, check_output_folder
from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseJob, run_pairwise_job
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
from mast3r_sfm_dpp.sfm.pipeline import RunConfig

BAD_TAUS = [math.nan, math.inf, -math.inf, 1.5, -0.1, "0.5", True, None]


@pytest.mark.parametrize("tau", BAD_TAUS)
@pytest.mark.parametrize("config", [RunConfig, ScoringConfig])
def test_tau_is_a_finite_number_in_unit_interval(config, tau):
    with pytest.raises(UserError, match=r"tau .*finite number in \[0, 1\]"):
        config(tau=tau)


@pytest.mark.parametrize("tau", [0, 0.0, 0.5, 1, 1.0])
def test_tau_bounds_are_accepted(tau):
    assert ScoringConfig(tau=tau).tau == tau and RunConfig(tau=tau).tau == tau


def test_saved_config_is_checked_too():
    with pytest.raises(UserError, match="tau"):
        config_from_dict(RunConfig, {"tau": 1.5})
    with pytest.raises(UserError, match="batch_size"):
        config_from_dict(RunConfig, {"pairwise": {"batch_size": 0}})
    with pytest.raises(UserError, match="size"):
        config_from_dict(RunConfig, {"preprocess": {"size": 100000}})


@pytest.mark.parametrize("batch_size", [0, -1, 10**6, 2.5])
def test_batch_size_bounds(batch_size, tmp_path):
    for build in (lambda: PairwiseConfig(batch_size=batch_size),
                  lambda: config_from_dict(ScoringConfig, {"pairwise": {"batch_size": batch_size}}),
                  lambda: EvalConfig(data=["x"], out_dir=str(tmp_path), batch_size=batch_size),
                  lambda: TrainConfig(data=["x"], out_dir=str(tmp_path), batch_size=batch_size)):
        with pytest.raises(UserError, match="batch_size"):
            build()


@pytest.mark.parametrize("field,value", [("min_matches", -1), ("conf_threshold", math.nan)])
def test_run_config_values(field, value):
    with pytest.raises(UserError, match=field):
        RunConfig(**{field: value})


@pytest.mark.parametrize("field,value", [("overlap", 0), ("max_image_size", 0), ("max_num_features", 0),
                                         ("num_threads", 0)])
def test_colmap_config_values(field, value):
    with pytest.raises(UserError, match=field):
        ColmapConfig(**{field: value})


def test_colmap_pairs_and_graph_checked_before_sift(tmp_path):
    with pytest.raises(UserError, match="not found"):
        ColmapConfig(matcher="pairs", pairs_file=str(tmp_path / "nope.txt"))
    with pytest.raises(UserError, match="unknown scene graph"):
        ColmapConfig(matcher="scene-graph", scene_graph="bogus")


def test_unavailable_device_names_the_available_ones():
    assert available_devices()[-1] == "cpu"
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device(None) is not None
    for name in ("nodevice", "cuda:99", "mps" if "mps" not in available_devices() else "cuda:99"):
        with pytest.raises(UserError) as err:
            resolve_device(name)
        assert repr(name) in str(err.value) and "available: " in str(err.value) and "cpu" in str(err.value)
    with pytest.raises(UserError, match="cuda:99"):
        PairwiseConfig(device="cuda:99")


def write(folder, name, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(len(name))
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(folder / name)


def test_unpreparable_images_are_skipped_with_the_reason(tmp_path):
    write(tmp_path, "good0.png")
    write(tmp_path, "good1.png")
    write(tmp_path, "thin.png", (1, 2000))
    good, bad = validate_images(discover_images(tmp_path), preprocess=PreprocessConfig(size=224))
    assert [f.name for f in good] == ["good0.png", "good1.png"]
    assert "too elongated" in bad["thin.png"] and "thin.png" in bad["thin.png"]
    with pytest.raises(UserError, match="thin.png"):
        validate_images(discover_images(tmp_path), on_error="fail")


@pytest.mark.parametrize("name", ["tab\there.png", "new\nline.png", " leading.png"])
def test_names_that_cannot_go_into_a_pairs_file(name, tmp_path):
    """Spaces inside a name are fine (pairs files then use a tab); tabs, line breaks and white space at either end
    are not."""
    write(tmp_path, "good0.png")
    write(tmp_path, "good1.png")
    write(tmp_path, name)
    good, bad = validate_images(discover_images(tmp_path))
    assert [f.name for f in good] == ["good0.png", "good1.png"]
    assert "pairs file" in bad[name]


def test_bad_name_refused_before_the_network_loads(tmp_path):
    """With --on-bad-image fail the name is the error, although the weights do not even exist."""
    write(tmp_path / "images", "a\tb.png")
    write(tmp_path / "images", "c.png")
    run = RunConfig(weights=str(tmp_path / "missing.pth"), on_bad_image="fail", pairwise=PairwiseConfig(device="cpu"))
    job = PairwiseJob(tmp_path / "images", tmp_path / "out", run, progress=False)
    with pytest.raises(UserError, match="'a.tb.png'.*pairs file"):  # the name as repr() writes it
        run_pairwise_job(job)


def test_output_paths(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    assert check_output_folder(tmp_path / "new" / "deeper", [images]) == tmp_path / "new" / "deeper"
    with pytest.raises(UserError, match="is a file"):
        check_output_folder(a_file)
    with pytest.raises(UserError, match="not writable"):
        check_output_folder(a_file / "out")
    for inside in (images, images / "out"):
        with pytest.raises(UserError, match="inside the input folder"):
            check_output_folder(inside, [images])
    assert check_output_file(tmp_path / "scores.csv") == tmp_path / "scores.csv"
    with pytest.raises(UserError, match="is a folder"):
        check_output_file(images)
    with pytest.raises(UserError, match="not writable"):
        check_output_file(a_file / "x.csv")


def test_every_mining_threshold_has_a_range():
    from dataclasses import fields

    from mast3r_sfm_dpp.geo.mining import THRESHOLD_RANGES, MiningConfig

    assert set(THRESHOLD_RANGES) == {f.name for f in fields(MiningConfig)}
    for name, (low, high) in THRESHOLD_RANGES.items():
        for bad in (math.nan, math.inf, low - 1, high * 2 + 1):
            with pytest.raises(UserError, match=name):
                MiningConfig(**{name: bad})


def test_artefact_folder_that_is_a_file_is_refused_before_any_work(tmp_path):
    write(tmp_path / "images", "a.png")
    write(tmp_path / "images", "b.png")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "artefacts").write_text("not a folder")
    run = RunConfig(weights=str(tmp_path / "missing.pth"), pairwise=PairwiseConfig(device="cpu"))
    job = PairwiseJob(tmp_path / "images", tmp_path / "out", run, progress=False)
    with pytest.raises(UserError, match="artefacts: output folder is a file"):
        run_pairwise_job(job)
