"""COLMAP model I/O: round trips, the exporter's geometry at original resolution, pycolmap cross-check."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.geometry import rotmat_to_qvec
from mast3r_sfm_dpp.core.types import AlignedComponent, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.export.colmap_model import (
    project,
    read_model,
    write_model,
    write_reconstruction,
)
from mast3r_sfm_dpp.sfm.export.colmap_types import CAMERA_MODELS, Camera, ColmapModel, Image, Point3D


def random_model(seed: int = 0) -> ColmapModel:
    """A model touching every camera model, empty keypoint lists, unobserved keypoints and id gaps."""
    rng = np.random.default_rng(seed)
    model = ColmapModel()
    for k, (name, (_, n_params)) in enumerate(CAMERA_MODELS.items()):
        cam_id = 3 * k + 1
        model.cameras[cam_id] = Camera(cam_id, name, int(rng.integers(100, 5000)), int(rng.integers(100, 5000)),
                                       rng.normal(size=n_params) * 100)
    cam_ids = list(model.cameras)
    for k in range(6):
        n = 0 if k == 2 else int(rng.integers(1, 30))
        ids = rng.integers(-1, 40, size=n)
        ids[ids == 0] = -1
        model.images[10 + 2 * k] = Image(10 + 2 * k, rotmat_to_qvec(Rotation.random(random_state=k).as_matrix()),
                                         rng.normal(size=3), cam_ids[k], f"sub{k % 2}/img_{k:03d}.jpg",
                                         rng.uniform(0, 3000, size=(n, 2)), ids.astype(np.int64))
    for pid in range(1, 40, 3):
        length = int(rng.integers(0, 6))
        model.points3D[pid] = Point3D(pid, rng.normal(size=3) * 10, rng.integers(0, 256, 3).astype(np.uint8),
                                      float(rng.uniform(0, 2)), rng.choice(list(model.images), length),
                                      rng.integers(0, 30, length))
    return model


def assert_models_equal(a: ColmapModel, b: ColmapModel) -> None:
    assert list(a.cameras) == list(b.cameras)
    for k, ca in a.cameras.items():
        cb = b.cameras[k]
        assert (ca.camera_id, ca.model, ca.width, ca.height) == (cb.camera_id, cb.model, cb.width, cb.height)
        np.testing.assert_array_equal(ca.params, cb.params)
    assert list(a.images) == list(b.images)
    for k, ia in a.images.items():
        ib = b.images[k]
        assert (ia.image_id, ia.camera_id, ia.name) == (ib.image_id, ib.camera_id, ib.name)
        for attr in ("qvec", "tvec", "xys", "point3D_ids"):
            np.testing.assert_array_equal(getattr(ia, attr).reshape(-1), getattr(ib, attr).reshape(-1))
    assert list(a.points3D) == list(b.points3D)
    for k, pa in a.points3D.items():
        pb = b.points3D[k]
        assert pa.error == pb.error
        for attr in ("xyz", "rgb", "image_ids", "point2D_idxs"):
            np.testing.assert_array_equal(getattr(pa, attr), getattr(pb, attr))


def test_binary_and_text_round_trips_are_exact(tmp_path):
    model = random_model()
    write_model(model, tmp_path / "bin", binary=True)
    write_model(model, tmp_path / "txt", binary=False)
    from_bin, from_txt = read_model(tmp_path / "bin"), read_model(tmp_path / "txt")
    assert_models_equal(model, from_bin)
    assert_models_equal(model, from_txt)
    # text -> binary gives byte-identical files
    write_model(from_txt, tmp_path / "bin2", binary=True)
    for name in ("cameras", "images", "points3D"):
        assert (tmp_path / "bin" / f"{name}.bin").read_bytes() == (tmp_path / "bin2" / f"{name}.bin").read_bytes()
    assert not list(tmp_path.rglob("*.tmp"))


def test_read_model_errors(tmp_path):
    with pytest.raises(UserError, match="no COLMAP model"):
        read_model(tmp_path)
    write_model(random_model(), tmp_path, binary=True)
    (tmp_path / "points3D.bin").write_bytes((tmp_path / "points3D.bin").read_bytes()[:-3])
    with pytest.raises(UserError, match="points3D.bin"):
        read_model(tmp_path)


# ------------------------------------------------------------------------------------------------ exporter
NET_W, NET_H = 512, 384


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV cam2world looking from ``center`` at ``target`` (y down ~ world -y)."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = center
    return T


def synthetic_component(seed: int = 0):
    """Three cameras seeing random points; original images larger than the network ones, and cropped.

    Returns the component and, per image, point index -> the independent expectation of its COLMAP
    keypoint: ``(u + ox + 0.5) / s`` per axis (resize by ``s`` then crop offset ``(ox, oy)``, docs/method.md
    §1: that is the original pixel-centre coordinate plus 0.5, COLMAP's corner origin).
    """
    rng = np.random.default_rng(seed)
    # original (W1, H1) and crop offset after resizing by s: 2048x1600 -> 512x400 -> crop 8 rows top and
    # bottom; 2200x1536 -> 550x384 -> crop 19 columns; 4032x3024 -> 512x384 exactly
    originals = [((2048, 1600), 0.25, (0, 8)), ((2200, 1536), 0.25, (19, 0)), ((4032, 3024), 512 / 4032, (0, 0))]
    points = rng.uniform(-2, 2, size=(40, 3)) + np.array([0, 0, 6.0])
    centers = [np.array([-1.5, 0.1, 0.0]), np.array([0.0, -0.2, -0.5]), np.array([1.6, 0.0, 0.3])]
    images, expect, obs = [], [], [[] for _ in points]
    for i, ((size, s, (ox, oy)), c) in enumerate(zip(originals, centers)):
        f = 400.0 + 20 * i
        K = np.array([[f, 0, NET_W / 2 + 1.5], [0, f * 1.01, NET_H / 2 - 2.0], [0, 0, 1]])
        K_orig = np.array([[K[0, 0] / s, 0, (K[0, 2] + ox + 0.5) / s - 0.5],
                           [0, K[1, 1] / s, (K[1, 2] + oy + 0.5) / s - 0.5], [0, 0, 1]])
        cam2world = look_at(c, np.array([0.0, 0.0, 6.0]))
        images.append(RegisteredImage(f"im{i}.jpg", cam2world, K, (NET_W, NET_H), K_orig, size))
        uvw = (points - c) @ cam2world[:3, :3] @ K.T
        uv = uvw[:, :2] / uvw[:, 2:]
        expect.append({})
        for p, (u, v) in enumerate(uv):
            if (p + i) % 4 and p != 5:  # each point seen by two or three images; point 5 by none
                obs[p].append((i, float(u), float(v)))
                expect[i][p] = ((u + ox + 0.5) / s, (v + oy + 0.5) / s)
    sparse = SparsePoints(points.astype(np.float32), rng.integers(0, 256, (len(points), 3)).astype(np.uint8), obs)
    return AlignedComponent(images, sparse), expect


def test_exporter_projects_points_onto_keypoints_at_original_resolution(tmp_path):
    component, expected = synthetic_component()
    write_reconstruction(component, tmp_path, binary=True)
    model = read_model(tmp_path)
    observed = set().union(*expected)  # every point some image sees (point id = index + 1): all but point 5
    assert len(model.images) == 3 and sorted(model.points3D) == sorted(p + 1 for p in observed)
    for i, src in enumerate(component.images):
        image = model.images[i + 1]
        camera = model.cameras[image.camera_id]
        assert image.name == src.name and camera.model == "PINHOLE"
        assert (camera.width, camera.height) == src.orig_size
        np.testing.assert_allclose(camera.params, [src.K_orig[0, 0], src.K_orig[1, 1], src.K_orig[0, 2] + 0.5,
                                                   src.K_orig[1, 2] + 0.5])
        np.testing.assert_allclose(image.cam2world, src.cam2world, atol=1e-12)
        # keypoints: the independent original-resolution expectation (point id = index + 1)
        assert sorted(image.point3D_ids - 1) == sorted(expected[i])
        np.testing.assert_allclose(image.xys, [expected[i][pid - 1] for pid in image.point3D_ids], atol=1e-9)
        # and the written 3D points project onto them through the written camera and pose
        xyz = np.array([model.points3D[int(pid)].xyz for pid in image.point3D_ids])
        np.testing.assert_allclose(project(model, image, xyz), image.xys, atol=1e-3)  # float32 xyz
    for point in model.points3D.values():
        for image_id, idx in zip(point.image_ids, point.point2D_idxs):
            assert model.images[int(image_id)].point3D_ids[idx] == point.point3D_id
        assert point.error < 1e-3
    # the text export is the same model
    write_reconstruction(component, tmp_path / "text", binary=False)
    assert_models_equal(model, read_model(tmp_path / "text"))


def test_pycolmap_reads_our_models_identically(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    component, _ = synthetic_component(seed=3)
    ours = write_reconstruction(component, tmp_path / "bin", binary=True)
    write_reconstruction(component, tmp_path / "txt", binary=False)
    for folder in ("bin", "txt"):
        rec = pycolmap.Reconstruction(str(tmp_path / folder))
        assert rec.num_images() == len(ours.images) and rec.num_points3D() == len(ours.points3D)
        for cam_id, cam in ours.cameras.items():
            theirs = rec.cameras[cam_id]
            assert theirs.model.name == cam.model and (theirs.width, theirs.height) == (cam.width, cam.height)
            np.testing.assert_allclose(theirs.params, cam.params, rtol=1e-12)
        for image_id, image in ours.images.items():
            theirs = rec.images[image_id]
            assert theirs.name == image.name and theirs.camera_id == image.camera_id
            pose = theirs.cam_from_world()
            np.testing.assert_allclose(pose.rotation.matrix(), image.world2cam[:3, :3], atol=1e-12)
            np.testing.assert_allclose(pose.translation, image.tvec, atol=1e-12)
            np.testing.assert_allclose(np.array([p.xy for p in theirs.points2D]), image.xys, atol=1e-12)
            assert [p.point3D_id for p in theirs.points2D] == [int(i) for i in image.point3D_ids]
        for pid, point in ours.points3D.items():
            theirs = rec.points3D[pid]
            np.testing.assert_allclose(theirs.xyz, point.xyz, atol=0)
            np.testing.assert_array_equal(theirs.color, point.rgb)
            assert sorted((e.image_id, e.point2D_idx) for e in theirs.track.elements) == sorted(
                zip(point.image_ids.tolist(), point.point2D_idxs.tolist()))
    # and what pycolmap writes back, we read as the same model
    (tmp_path / "back").mkdir()
    pycolmap.Reconstruction(str(tmp_path / "bin")).write(str(tmp_path / "back"))
    back = read_model(tmp_path / "back")
    for image_id, image in ours.images.items():
        np.testing.assert_allclose(back.images[image_id].cam2world, image.cam2world, atol=1e-12)
        np.testing.assert_array_equal(back.images[image_id].xys, image.xys)
    assert sorted(back.points3D) == sorted(ours.points3D)
