"""``run --backend``: the default back end is the pipeline called directly; the COLMAP ones wrap it."""
from __future__ import annotations

import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.cli import run as run_command
from mast3r_sfm_dpp.integrations.colmap.backend import run_with_backend
from mast3r_sfm_dpp.sfm.pipeline import RunConfig


def test_default_backend_is_the_pipeline_alone(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(run_command, "reconstruct", lambda images, out, config, progress: calls.append(
        (images, out, config.tau, progress)))
    monkeypatch.setattr(run_command, "run_with_backend", lambda *args, **kwargs: pytest.fail("through COLMAP"))
    images, out = tmp_path / "images", tmp_path / "out"
    images.mkdir()
    assert main(["run", str(images), "--out", str(out), "--tau", "0.6", "-q"]) == 0
    assert calls == [(str(images), str(out), 0.6, False)]


def test_colmap_backends_wrap_the_pipeline_not_the_other_way_round(tmp_path):
    with pytest.raises(ValueError, match="mast3r_sfm_dpp.reconstruct"):
        run_with_backend(tmp_path, tmp_path / "out", RunConfig(), "mast3r")
