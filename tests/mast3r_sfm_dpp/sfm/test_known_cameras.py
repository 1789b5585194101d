"""Known cameras as input (:mod:`mast3r_sfm_dpp.sfm.known_cameras`): COLMAP text models written by pycolmap and
JSON files read back against the synthetic truth (network resolution, pixel centres); every malformed file is
refused naming the file and the line; EXIF focal lengths in network pixels."""
from __future__ import annotations

import json
import logging
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm import camera_files
from mast3r_sfm_dpp.sfm import known_cameras as kc
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.images import ImageFile
from mast3r_sfm_dpp.sfm.pipeline import RunConfig
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=4, width=96, height=64, span_deg=60, seed=3))


def _photos(scene, folder: Path) -> list[ImageFile]:
    """One blank photo per image at the original size (the known-camera checks read only the header)."""
    folder.mkdir(parents=True, exist_ok=True)
    for name in scene.names:
        Image.new("RGB", scene.images[name].orig_size).save(folder / name)
    return [ImageFile(folder, name) for name in scene.names]


def _bare_metas(scene) -> dict:
    """The scene's metadata without the true K (what the pipeline builds from the photos)."""
    return {n: replace(m, K=None) for n, m in scene.images.items()}


def _k_orig(scene, i: int) -> np.ndarray:
    return scene.images[scene.names[i]].to_orig @ scene.K[i]


def _write_colmap(scene, folder: Path, models=("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "OPENCV"),
                  with_images: bool = True) -> Path:
    """A COLMAP text model of the scene's true cameras written by pycolmap: one camera per image (models
    cycled), COLMAP's corner convention; returns the folder."""
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction()
    for i, name in enumerate(scene.names):
        K = _k_orig(scene, i)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        model = models[i % len(models)]
        params = {"PINHOLE": [fx, fy, cx, cy], "SIMPLE_PINHOLE": [fx, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, 0.0],
                  "RADIAL": [fx, cx, cy, 0.0, 0.0], "OPENCV": [fx, fy, cx, cy, 0, 0, 0, 0]}[model]
        w, h = scene.images[name].orig_size
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=w, height=h, params=params,
                                                        camera_id=i + 1))
        w2c = np.linalg.inv(scene.cam2world[i])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i + 1, image_id=i + 1), pose)
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(folder))
    if not with_images:
        (folder / "images.txt").unlink()
    return folder


def test_a_pycolmap_text_model_gives_the_true_cameras_at_network_resolution(scene, tmp_path):
    assert np.allclose(scene.K[0][0, 0], scene.K[0][1, 1])  # SIMPLE_* models below need fx = fy
    images = _photos(scene, tmp_path / "photos")
    model = _write_colmap(scene, tmp_path / "sparse")
    known = kc.load_known_cameras(images, model / "cameras.txt", model / "images.txt")
    metas = kc.with_known_cameras(_bare_metas(scene), known)
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(metas[name].K, scene.K[i], atol=1e-9)
        np.testing.assert_allclose(metas[name].cam2world, scene.cam2world[i], atol=1e-9)
        assert metas[name].focal_prior is None
    assert known.files["intrinsics"]["path"] == str((model / "cameras.txt").resolve())
    assert set(known.files) == {"intrinsics", "poses"} and len(known.files["poses"]["sha256"]) == 64


def test_cameras_txt_takes_each_images_camera_from_the_images_txt_beside_it(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    model = _write_colmap(scene, tmp_path / "sparse")
    known = kc.load_known_cameras(images, model)  # the folder: its cameras.txt, images.txt beside it
    assert not known.poses
    metas = kc.with_known_cameras(_bare_metas(scene), known)
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(metas[name].K, scene.K[i], atol=1e-9)
        assert metas[name].cam2world is None


def test_one_camera_applies_to_every_image(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    w, h = scene.images[scene.names[0]].orig_size
    fx, fy, cx, cy = (float(v) for v in _k_orig(scene, 0)[[0, 1, 0, 1], [0, 1, 2, 2]])
    path = tmp_path / "cameras.txt"
    path.write_text(f"# one camera\n7 PINHOLE {w} {h} {fx!r} {fy!r} {cx + 0.5!r} {cy + 0.5!r}\n")
    metas = kc.with_known_cameras(_bare_metas(scene), kc.load_known_cameras(images, path))
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(metas[name].K, scene.K[i], atol=1e-9)


def test_json_intrinsics_and_poses(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    w, h = scene.images[scene.names[0]].orig_size
    data = {name: (_k_orig(scene, i).tolist() if i % 2 else {"K": _k_orig(scene, i).tolist(), "width": w, "height": h})
            for i, name in enumerate(scene.names)}
    (tmp_path / "K.json").write_text(json.dumps(data, indent=1))
    (tmp_path / "poses.json").write_text(json.dumps({n: scene.cam2world[i].tolist()
                                                     for i, n in enumerate(scene.names[:2])}))
    known = kc.load_known_cameras(images, tmp_path / "K.json", tmp_path / "poses.json")
    metas = kc.with_known_cameras(_bare_metas(scene), known)
    for i, name in enumerate(scene.names):
        np.testing.assert_allclose(metas[name].K, scene.K[i], atol=1e-9)
        if i < 2:
            np.testing.assert_allclose(metas[name].cam2world, scene.cam2world[i], atol=1e-12)
        else:
            assert metas[name].cam2world is None  # free


def test_distortion_is_ignored_with_a_warning_and_unknown_pose_names_are_reported(scene, tmp_path, caplog):
    images = _photos(scene, tmp_path / "photos")
    w, h = scene.images[scene.names[0]].orig_size
    (tmp_path / "cameras.txt").write_text(f"1 OPENCV {w} {h} 100 100 96 64 0.1 0 0 0\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 0 1 elsewhere.png\n\n")
    with caplog.at_level(logging.INFO):
        known = kc.load_known_cameras(images, tmp_path / "cameras.txt", tmp_path / "images.txt")
    assert "distortion 0.1 0 0 0 ignored" in caplog.text and "cameras.txt:1" in caplog.text
    assert "not among the input images, ignored: elsewhere.png" in caplog.text
    assert not known.poses and set(known.intrinsics) == set(scene.names)  # one camera: applies to all


# ----------------------------------------------------------------------------------------------- errors
def _cameras_line(scene) -> str:
    w, h = scene.images[scene.names[0]].orig_size
    return f"1 PINHOLE {w} {h} 100 100 96 64"


@pytest.mark.parametrize("text, line, message", [
    ("# c\n{cam}\n1 PINHOLE 192\n", 3, "expected CAMERA_ID MODEL WIDTH HEIGHT"),
    ("{cam}\n2 FOO 192 128 1 2 3\n", 2, "unknown camera model 'FOO'"),
    ("2 OPENCV_FISHEYE 192 128 1 2 3 4 5 6 7 8\n", 1, "not supported 'OPENCV_FISHEYE'"),
    ("1 PINHOLE 192 128 100 100 96\n", 1, "PINHOLE takes 4 parameters, got 3"),
    ("1 PINHOLE 192 128 100 abc 96 64\n", 1, "must be a number, got 'abc'"),
    ("1 PINHOLE 192 128 -100 100 96 64\n", 1, "focal lengths must be positive"),
    ("{cam}\n{cam}\n", 2, "camera 1 defined twice"),
    ("1 PINHOLE 190 128 100 100 96 64\n", 1, "are for 190x128 but the image is 192x128"),
])
def test_bad_cameras_txt_names_the_file_and_line(scene, tmp_path, text, line, message):
    images = _photos(scene, tmp_path / "photos")
    path = tmp_path / "cameras.txt"
    path.write_text(text.format(cam=_cameras_line(scene)))
    with pytest.raises(UserError, match=rf"cameras\.txt:{line}: .*{message}"):
        kc.load_known_cameras(images, path)


@pytest.mark.parametrize("text, line, message", [
    ("# i\n1 1 0 0 0 0 0 0 1 {a}\n1 1 0 0 0 0 0 0 1 {b}\n", 3, "expected the POINTS2D line of image"),
    ("1 1 0 0 0 0 0 1 {a}\n\n", 1, "expected IMAGE_ID QW"),
    ("1 0 0 0 0 0 0 0 1 {a}\n\n", 1, "quaternion .* is not a rotation"),
    ("1 1 0 0 0 x 0 0 1 {a}\n\n", 1, "translation component"),
    ("1 1 0 0 0 0 0 0 1 {a}\n\n2 1 0 0 0 0 0 0 1 {a}\n\n", 3, "listed twice"),
    ("1 1 0 0 0 0 0 0 5 {a}\n\n", 1, "has CAMERA_ID 5, not in"),
])
def test_bad_images_txt_names_the_file_and_line(scene, tmp_path, text, line, message):
    images = _photos(scene, tmp_path / "photos")
    (tmp_path / "cameras.txt").write_text(_cameras_line(scene) + "\n")
    path = tmp_path / "images.txt"
    path.write_text(text.format(a=scene.names[0], b=scene.names[1]))
    with pytest.raises(UserError, match=rf"images\.txt:{line}: .*{message}"):
        kc.load_known_cameras(images, tmp_path / "cameras.txt", path)


def test_an_image_without_intrinsics_is_named(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    (tmp_path / "K.json").write_text(json.dumps({n: _k_orig(scene, 0).tolist() for n in scene.names[1:]}))
    with pytest.raises(UserError, match=rf"K\.json: no intrinsics for 1 of 4 input image\(s\): {scene.names[0]}"):
        kc.load_known_cameras(images, tmp_path / "K.json")
    model = _write_colmap(scene, tmp_path / "sparse", with_images=False)  # 4 cameras, nothing says whose
    with pytest.raises(UserError, match=r"cameras\.txt: no intrinsics for 4 of 4 .*4 cameras and no images\.txt"):
        kc.load_known_cameras(images, model / "cameras.txt")


@pytest.mark.parametrize("content, message", [
    ('{\n "a.png": [[1, 0, 0]\n', r"K\.json:3: intrinsics file is not valid JSON"),
    ('[1, 2]', r"K\.json:1: intrinsics file must be a JSON object"),
    pytest.param("[" * 100_000 + "]" * 100_000, r"K\.json: intrinsics file is nested too deeply",
                 id="nested"),  # a clear error, not a RecursionError
    ('{\n\n "{a}": [[1, 0, 0], [0, 1, 0]]}', r"K\.json:3: K of '{a}' must be a 3x3 array"),
    ('{\n "{a}": [[100, 1, 0], [0, 100, 0], [0, 0, 1]]}', r"K\.json:2: K of '{a}' must be .* \(no skew\)"),
    ('{\n "{a}": {"K": [[100, 0, 0], [0, 100, 0], [0, 0, 1]], "w": 3}}', r"K\.json:2: entry '{a}' must hold 'K'"),
])
def test_bad_intrinsics_json_names_the_file_and_line(scene, tmp_path, content, message):
    images = _photos(scene, tmp_path / "photos")
    name = scene.names[0]
    (tmp_path / "K.json").write_text(content.replace("{a}", name))
    with pytest.raises(UserError, match=message.replace("{a}", name)):
        kc.load_known_cameras(images, tmp_path / "K.json")


def test_bad_poses_json_is_refused(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    T = np.eye(4)
    T[0, 0] = 2
    (tmp_path / "poses.json").write_text(json.dumps({scene.names[1]: T.tolist()}))
    with pytest.raises(UserError, match=rf"poses\.json:1: cam2world of '{scene.names[1]}' is not a rigid pose"):
        kc.load_known_cameras(images, poses=tmp_path / "poses.json")


def test_huge_missing_and_binary_files_are_refused(scene, tmp_path):
    images = _photos(scene, tmp_path / "photos")
    huge = tmp_path / "cameras.txt"
    with open(huge, "wb") as f:
        f.truncate(camera_files.MAX_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(UserError, match=r"cameras\.txt: COLMAP cameras file of 64 MiB, more than the 64 MiB"):
        kc.load_known_cameras(images, huge)
    with pytest.raises(UserError, match=r"nothere\.txt: COLMAP images file not found"):
        kc.load_known_cameras(images, poses=tmp_path / "nothere.txt")
    (tmp_path / "bin.txt").write_bytes(b"# ok\n1 PINHOLE \xff\xfe\n")
    with pytest.raises(UserError, match=r"bin\.txt:2: COLMAP cameras file is not UTF-8 text"):
        kc.load_known_cameras(images, tmp_path / "bin.txt")


# ----------------------------------------------------------------------------------------------- EXIF
def _jpeg(path: Path, size: tuple[int, int], tags: dict) -> ImageFile:
    exif = Image.Exif()
    for tag, value in tags.items():
        exif.get_ifd(0x8769)[tag] = value
    Image.new("RGB", size).save(path, exif=exif)
    return ImageFile(path.parent, path.name)


def test_exif_focal_lengths_in_network_pixels(scene, tmp_path):
    w, h = 192, 128
    files = [_jpeg(tmp_path / "f35.jpg", (w, h), {0xA405: 28}),
             # 4.5 mm at 1000 px/cm on a sensor whose full width is 384 px (the photo is half of it)
             _jpeg(tmp_path / "plane.jpg", (w, h), {0x920A: 4.5, 0xA20E: 1000.0, 0xA210: 3, 0xA002: 384}),
             _jpeg(tmp_path / "none.jpg", (w, h), {})]
    known = kc.load_known_cameras(files, exif_focal=True)
    assert set(known.focal) == {"f35.jpg", "plane.jpg"}
    meta = scene.images[scene.names[0]]  # 96x64 network images of 192x128 photos: to_orig scales by 2
    metas = kc.with_known_cameras({f.name: replace(meta, name=f.name, K=None) for f in files}, known)
    assert metas["f35.jpg"].focal_prior == pytest.approx(28 * math.hypot(w, h) / math.hypot(36, 24) / 2)
    assert metas["plane.jpg"].focal_prior == pytest.approx(4.5 * 100 * (192 / 384) / 2)  # 100 px/mm
    assert metas["none.jpg"].focal_prior is None and metas["none.jpg"].K is None


# ----------------------------------------------------------------------------------------------- configs
def test_config_fields(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="known_poses must be 'none', 'fixed' or 'prior', got 'free'"):
        AlignConfig(known_poses="free")
    monkeypatch.chdir(tmp_path)
    cfg = RunConfig(intrinsics="cams/cameras.txt", poses="p.txt")
    assert cfg.intrinsics == str(tmp_path / "cams" / "cameras.txt") and cfg.poses == str(tmp_path / "p.txt")
    assert cfg.align.known_intrinsics and cfg.align.known_poses == "none"  # the CLI sets 'fixed' with --poses
