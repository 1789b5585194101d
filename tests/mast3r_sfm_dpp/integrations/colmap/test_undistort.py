"""``--export-splat`` with COLMAP's distorted cameras: pycolmap undistorts the photos into a PINHOLE model.

A hand-made SIMPLE_RADIAL model with strong distortion and photos showing one bright dot each, drawn where the
*distorted* camera projects a known 3D point; after the export the dot must sit where the *pinhole* camera of
``splat/sparse/0`` projects that point (independent of the code under test: plain projection formulas).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.integrations.colmap.convert import model_to_component
from mast3r_sfm_dpp.integrations.colmap.undistort import ModelUndistorter
from mast3r_sfm_dpp.sfm.export.colmap_model import component_to_model
from mast3r_sfm_dpp.sfm.export.splat import SplatSource, write_splat

pycolmap = pytest.importorskip("pycolmap")

W, H, F, K1 = 160, 120, 100.0, -0.25
POINT = np.array([1.2, 0.9, 2.0])


def distorted_model(root, photos):
    rec = pycolmap.Reconstruction()
    for k in range(2):
        cam = pycolmap.Camera.create_from_model_id(k + 1, pycolmap.CameraModelId.SIMPLE_RADIAL, F, W, H)
        cam.params = [F, W / 2, H / 2, K1]
        rec.add_camera_with_trivial_rig(cam)
        t = np.array([-0.2 * k, 0.0, 0.0])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"im{k}.png", camera_id=k + 1, image_id=k + 1),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0, 0, 0, 1.0])), t))
        x, y, z = POINT + t
        u, v = x / z, y / z
        r2 = u * u + v * v
        px, py = F * u * (1 + K1 * r2) + W / 2, F * v * (1 + K1 * r2) + H / 2  # corner convention
        assert np.hypot(px - (F * u + W / 2), py - (F * v + H / 2)) > 3  # linking the photos would be wrong
        yy, xx = np.mgrid[0:H, 0:W] + 0.5
        blob = np.exp(-((xx - px) ** 2 + (yy - py) ** 2) / (2 * 1.5**2))
        Image.fromarray(np.repeat((blob * 255).astype(np.uint8)[..., None], 3, -1)).save(photos / f"im{k}.png")
    model_dir = root / "sparse" / "0"
    model_dir.mkdir(parents=True)
    rec.write(str(model_dir))
    return rec


def test_distorted_cameras_give_undistorted_photos_and_pinhole_cameras(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rec = distorted_model(tmp_path, photos)
    component = model_to_component(rec, folder="sparse/0")
    folder = tmp_path / "components" / "000" / "splat"
    folder.parent.mkdir(parents=True)
    write_splat(component, component_to_model(component), folder,
                SplatSource(photos, undistort=ModelUndistorter(tmp_path, photos)))

    model = pycolmap.Reconstruction(str(folder / "sparse" / "0"))
    transforms = json.loads((folder / "transforms.json").read_text())
    for im in model.images.values():
        cam = model.cameras[im.camera_id]
        assert cam.model.name == "PINHOLE"
        np.testing.assert_allclose(im.cam_from_world().matrix(), rec.images[im.image_id].cam_from_world().matrix())
        pixels = np.asarray(Image.open(folder / "images" / im.name).convert("L"), np.float64)
        assert pixels.shape == (cam.height, cam.width)
        fx, fy, cx, cy = cam.params
        x, y, z = im.cam_from_world().matrix() @ np.append(POINT, 1)
        expected = np.array([fx * x / z + cx, fy * y / z + cy])  # corner convention
        yy, xx = np.mgrid[0:cam.height, 0:cam.width] + 0.5
        weight = np.where(pixels > 0.3 * pixels.max(), pixels, 0)
        found = np.array([(weight * xx).sum(), (weight * yy).sum()]) / weight.sum()
        assert np.linalg.norm(found - expected) < 0.5, (found, expected)
        frame = next(f for f in transforms["frames"] if f["file_path"] == f"images/{im.name}")
        assert {**transforms, **frame}["w"] == cam.width
