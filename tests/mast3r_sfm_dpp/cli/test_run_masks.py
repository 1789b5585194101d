"""``run --masks DIR`` end to end on synthetic photos with the tiny network: nothing comes from masked pixels."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import gaussian_filter

from mast3r_sfm_dpp.sfm.export.ply import read_ply

REPO = Path(__file__).resolve().parents[3]
SIZE = 224
MASKED = (0, 0, 130, 110)
"""x0, y0, x1, y1 (original pixels, exclusive end) masked in a.png and b.png; c.png has no mask."""


def textured_images(folder: Path, n: int = 3, size: tuple[int, int] = (320, 240)) -> list[str]:
    """``n`` views of one smooth random texture, each shifted by 12 px."""
    rng = np.random.default_rng(0)
    w, h = size
    base = np.stack([gaussian_filter(rng.random((h + 40, w + 12 * n)), 3) for _ in range(3)], -1)
    base = (255 * (base - base.min()) / np.ptp(base)).astype(np.uint8)
    names = []
    for k in range(n):
        name = f"{'abc'[k]}.png"
        Image.fromarray(base[20:20 + h, 12 * k:12 * k + w]).save(folder / name)
        names.append(name)
    return names


def run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "mast3r_sfm_dpp", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("masked")
    images, masks = root / "images", root / "masks"
    images.mkdir(), masks.mkdir()
    textured_images(images)
    for name in ("a.png", "b.png"):
        mask = np.full((240, 320), 255, np.uint8)
        x0, y0, x1, y1 = MASKED
        mask[y0:y1, x0:x1] = 0
        Image.fromarray(mask).save(masks / f"{name}.png")
    return images, masks


@pytest.mark.slow
def test_run_with_masks_exports_no_point_from_masked_pixels(inputs, checkpoint, tmp_path):
    images, masks = inputs
    out = tmp_path / "out"
    proc = run(["-q", "run", str(images), "--out", str(out), "--weights", str(checkpoint), "--size", str(SIZE),
                "--tau", "0", "--level", "coarse", "--no-viewer", "--masks", str(masks)])
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((out / "config.json").read_text())
    assert manifest["config"]["masks"] == str(masks.resolve())
    assert manifest["masks"] == {n: hashlib.sha256((masks / f"{n}.png").read_bytes()).hexdigest()
                                 for n in ("a.png", "b.png")}
    comps = sorted((out / "components").iterdir())
    assert comps
    x0, y0, x1, y1 = MASKED
    seen = {}
    for comp in comps:
        cams = json.loads((comp / "cameras.json").read_text())["images"]
        cloud = read_ply(comp / "points.ply")
        for cam in cams:
            pts = cloud.xyz[cloud.image_id == cam["image_id"]].astype(np.float64)
            w2c = np.linalg.inv(np.array(cam["cam2world"]))
            local = pts @ w2c[:3, :3].T + w2c[:3, 3]
            uv = local @ np.array(cam["K_orig"]).T
            uv = uv[:, :2] / uv[:, 2:]
            # margin of 1.5 px: a network pixel takes the mask value of the original pixel its centre falls on
            inside = (uv[:, 0] > x0 + 1.5) & (uv[:, 0] < x1 - 1.5) & (uv[:, 1] > y0 + 1.5) & (uv[:, 1] < y1 - 1.5)
            seen[cam["name"]] = (len(pts), int(inside.sum()))
    for name in ("a.png", "b.png"):
        if name in seen:
            total, inside = seen[name]
            assert total > 0 and inside == 0, (name, seen)
    assert any(name in seen and seen[name][0] > 0 for name in ("a.png", "b.png"))
    assert seen.get("c.png", (0, 0))[1] > 0, seen  # the unmasked image keeps its points there


@pytest.mark.slow
def test_a_bad_mask_stops_the_run_before_any_work(inputs, tmp_path):
    images, _ = inputs
    masks = tmp_path / "masks"
    masks.mkdir()
    Image.fromarray(np.zeros((100, 100), np.uint8)).save(masks / "b.png.png")  # square mask, 4:3 image
    out = tmp_path / "out"
    proc = run(["run", str(images), "--out", str(out), "--weights", "no-such-weights.pth", "--masks", str(masks)])
    assert proc.returncode != 0
    assert "b.png.png" in proc.stderr and "aspect ratio" in proc.stderr
    assert not out.exists()  # checked before the output folder is touched (and before the weights)
