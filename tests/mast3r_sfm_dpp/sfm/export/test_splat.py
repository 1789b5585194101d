"""``--export-splat``: each component folder gets ``splat/`` for 3DGS, gsplat and nerfstudio.

Driven from the CLI (``run`` on photo files with synthetic artefacts, then ``align``); the folder is read back
with pycolmap and PIL, and its poses and intrinsics are recomputed from the component's ``cameras.json``.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

pycolmap = pytest.importorskip("pycolmap")

# nerfstudio's colmap_to_json: world (x, y, z) -> (x, z, -y); camera axes OpenCV -> OpenGL (y, z flipped)
NERFSTUDIO_WORLD = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=5, width=96, height=64, span_deg=100, graph="swin-2-noncyclic",
                                      preset="clean", seed=4))


def check_splat_folder(component) -> None:
    cams = {c["name"]: c for c in json.loads(component.cameras_json.read_text())["images"]}
    splat = component.splat
    model = pycolmap.Reconstruction(str(splat / "sparse" / "0"))
    assert {im.name for im in model.images.values()} == set(cams)
    transforms = json.loads((splat / "transforms.json").read_text())
    frames = {f["file_path"]: f for f in transforms["frames"]}
    assert len(frames) == len(cams)
    for im in model.images.values():
        cam = model.cameras[im.camera_id]
        assert cam.model.name == "PINHOLE"
        with Image.open(splat / "images" / im.name) as photo:
            assert photo.size == (cam.width, cam.height) == tuple(cams[im.name]["orig_size"])
        c2w = np.array(cams[im.name]["cam2world"])
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        np.testing.assert_allclose(np.linalg.inv(w2c), c2w, atol=1e-6)
        K = np.array(cams[im.name]["K_orig"])  # pixel centres; COLMAP and nerfstudio use the corner: +0.5
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-6)
        frame = {**transforms, **frames[f"images/{im.name}"]}  # intrinsics at the top or per frame
        np.testing.assert_allclose([frame["fl_x"], frame["fl_y"], frame["cx"], frame["cy"]], cam.params, atol=1e-6)
        assert (frame["w"], frame["h"]) == (cam.width, cam.height)
        expected = NERFSTUDIO_WORLD @ c2w @ np.diag([1.0, -1, -1, 1])
        np.testing.assert_allclose(frame["transform_matrix"], expected, atol=1e-6)
        # nerfstudio's camera looks along -z: the optical axis points where the OpenCV +z does
        np.testing.assert_allclose(-np.array(frame["transform_matrix"])[:3, 2], NERFSTUDIO_WORLD[:3, :3] @ c2w[:3, 2],
                                   atol=1e-6)
    np.testing.assert_allclose(np.array(transforms["applied_transform"]), NERFSTUDIO_WORLD[:3], atol=0)
    assert (splat / transforms["ply_file_path"]).is_file()


@pytest.mark.slow
def test_run_and_align_export_splat_folders(scene, tmp_path, prepared_run):
    prep = prepared_run(scene, tmp_path)
    assert main([*prep.args, "-q", "--export-splat"]) == 0
    layout = OutputLayout(prep.out)
    components = layout.components()
    assert len(components) == 1
    check_splat_folder(components[0])
    linked = components[0].splat / "images" / scene.names[0]
    assert linked.stat().st_ino == (prep.photos / scene.names[0]).stat().st_ino  # a hard link, not a copy

    # align keeps the saved option; --no-export-splat removes the folder, --export-splat writes it again
    assert main(["-q", "align", str(prep.out), "--no-export-splat"]) == 0
    assert not components[0].splat.exists() and components[0].cameras_json.is_file()
    assert main(["-q", "align", str(prep.out), "--export-splat"]) == 0
    check_splat_folder(components[0])


@pytest.mark.slow
def test_export_splat_without_the_photos_stops_before_the_alignment(scene, tmp_path, prepared_run, capsys):
    prep = prepared_run(scene, tmp_path)
    assert main([*prep.args, "-q", "--level", "coarse", "--niter1", "5"]) == 0
    (prep.photos / scene.names[2]).unlink()
    assert main(["align", str(prep.out), "--export-splat"]) == 2
    err = capsys.readouterr().err
    assert str(prep.photos / scene.names[2]) in err and "--export-splat" in err
