"""``run`` on bad input: a clear message naming the problem, a non-zero exit code, no traceback."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

REPO = Path(__file__).resolve().parents[3]


def run_cli(*args, env=None, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(REPO), **(env or {}))
    proc = subprocess.run([sys.executable, "-m", "mast3r_sfm_dpp", "run", *map(str, args), "-q"], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def write_images(folder: Path, n: int, size=(96, 64)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    paths = []
    for k in range(n):
        p = folder / f"im{k}.jpg"
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(p)
        paths.append(p)
    return paths


@pytest.mark.slow
def test_missing_folder(tmp_path):
    proc = run_cli(tmp_path / "nope", "--out", tmp_path / "out")
    assert proc.returncode == 2 and "nope" in proc.stderr


@pytest.mark.slow
def test_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = run_cli(tmp_path / "empty", "--out", tmp_path / "out")
    assert proc.returncode == 2 and "empty" in proc.stderr and "0 valid image" in proc.stderr


@pytest.mark.slow
def test_single_image(tmp_path):
    write_images(tmp_path / "one", 1)
    proc = run_cli(tmp_path / "one", "--out", tmp_path / "out")
    assert proc.returncode == 2 and "1 valid image" in proc.stderr and "at least 2" in proc.stderr


@pytest.mark.slow
def test_corrupt_jpeg_fails_by_option(tmp_path):
    paths = write_images(tmp_path / "imgs", 2)
    (tmp_path / "imgs" / "broken.jpg").write_bytes(paths[0].read_bytes()[:300])
    proc = run_cli(tmp_path / "imgs", "--out", tmp_path / "out", "--on-bad-image", "fail")
    assert proc.returncode == 2 and "broken.jpg" in proc.stderr


@pytest.mark.slow
def test_unwritable_output(tmp_path):
    write_images(tmp_path / "imgs", 2)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = run_cli(tmp_path / "imgs", "--out", blocker / "out")
    assert proc.returncode == 2 and "not writable" in proc.stderr and str(blocker) in proc.stderr


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_weights_missing_offline(tmp_path):
    write_images(tmp_path / "imgs", 2)
    env = {"MAST3R_SFM_DPP_CACHE": str(tmp_path / "cache"),
           "MAST3R_SFM_DPP_URL_DGPP": f"http://127.0.0.1:{_closed_port()}/checkpoint-dg+visym.pth"}
    proc = run_cli(tmp_path / "imgs", "--out", tmp_path / "out", env=env)
    assert proc.returncode == 2
    assert "127.0.0.1" in proc.stderr and str(tmp_path / "cache" / "checkpoint-dg+visym.pth") in proc.stderr


@pytest.mark.slow
def test_everything_dropped_is_explained(tmp_path, tiny_checkpoint):
    write_images(tmp_path / "imgs", 3, size=(224, 224))
    out = tmp_path / "out"
    proc = run_cli(tmp_path / "imgs", "--out", out, "--weights", tiny_checkpoint, "--size", 224, "--tau", 1.0)
    assert proc.returncode == 3
    assert "pair scores: min" in proc.stderr and "tau=1)" in proc.stderr
    assert (out / "scene_graph.json").is_file()  # the evaluated edges are kept for inspection
    assert len(list((out / "artefacts").glob("*/*.npz"))) == 3  # finished work is not lost
