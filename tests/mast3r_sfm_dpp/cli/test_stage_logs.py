"""``score`` logs each stage's time and peak memory (``core.timing.stage_timer``), as the pipeline's stages do
(``evaluate``'s: ``tests/mast3r_sfm_dpp/test_progress_option.py``; ``filter-db``'s: its own tests)."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.cli import main


@pytest.fixture
def images(tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "images"
    folder.mkdir()
    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / f"{k}.png")
    return folder


def _stages(caplog) -> list[str]:
    return [r.getMessage().split(":")[0] for r in caplog.records if r.getMessage().startswith("stage ")]


def test_score_logs_its_stages(images, tiny_checkpoint, tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp"):
        assert main(["score", str(images), "--weights", str(tiny_checkpoint), "--size", "96",
                     "--out", str(tmp_path / "scores.csv"), "-q"]) == 0
    assert _stages(caplog) == ["stage images", "stage network", "stage scoring"]
    assert all("peak RSS" in r.getMessage() for r in caplog.records if r.getMessage().startswith("stage "))

