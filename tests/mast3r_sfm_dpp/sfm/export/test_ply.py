"""PLY point clouds: the files parse with trimesh, dense points lie where analytic geometry puts them."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.types import AlignedComponent, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.export.ply import (
    PointCloud,
    dense_point_cloud,
    read_ply,
    write_ply,
)


def _cloud(n=57, seed=3) -> PointCloud:
    rng = np.random.default_rng(seed)
    return PointCloud(rng.normal(size=(n, 3)) * 10, rng.integers(0, 256, (n, 3)), rng.uniform(1, 9, n),
                      rng.integers(0, 5, n))


def test_ply_parses_with_trimesh(tmp_path):
    cloud = _cloud()
    path = write_ply(tmp_path / "points.ply", cloud, comment="component 000")
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property")] == [
        "x", "y", "z", "red", "green", "blue", "confidence", "image_id"]
    loaded = trimesh.load(path)
    assert isinstance(loaded, trimesh.PointCloud)
    np.testing.assert_array_equal(np.asarray(loaded.vertices, np.float32), cloud.xyz)
    np.testing.assert_array_equal(np.asarray(loaded.colors)[:, :3], cloud.rgb)
    raw = loaded.metadata["_ply_raw"]["vertex"]["data"]
    np.testing.assert_array_equal(raw["confidence"], cloud.confidence)
    np.testing.assert_array_equal(raw["image_id"], cloud.image_id)
    assert [p.name for p in tmp_path.iterdir()] == ["points.ply"]  # no temporary file left behind


def test_read_ply_round_trip_and_optional_fields(tmp_path):
    cloud = _cloud()
    back = read_ply(write_ply(tmp_path / "a.ply", cloud))
    for name in ("xyz", "rgb", "confidence", "image_id"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cloud, name))
    bare = PointCloud(cloud.xyz, cloud.rgb)
    back = read_ply(write_ply(tmp_path / "b.ply", bare))
    assert back.confidence is None and back.image_id is None
    np.testing.assert_array_equal(np.asarray(trimesh.load(tmp_path / "b.ply").vertices, np.float32), cloud.xyz)


def test_read_ply_rejects_bad_files(tmp_path):
    data = (tmp_path / "x.ply")
    write_ply(data, _cloud())
    truncated = tmp_path / "truncated.ply"
    truncated.write_bytes(data.read_bytes()[:-10])
    with pytest.raises(UserError, match="truncated.ply: truncated"):
        read_ply(truncated)
    ascii_ply = tmp_path / "ascii.ply"
    ascii_ply.write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(UserError, match="ascii.ply: PLY format 'ascii'"):
        read_ply(ascii_ply)
    with pytest.raises(UserError, match="missing.ply"):
        read_ply(tmp_path / "missing.ply")


def _tilted_camera(depth: np.ndarray, conf: np.ndarray | None) -> RegisteredImage:
    H, W = depth.shape
    a = np.radians(30)
    c2w = np.eye(4)
    c2w[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    c2w[:3, 3] = [1.0, -2.0, 0.5]
    K = np.array([[50.0, 0, (W - 1) / 2], [0, 50.0, (H - 1) / 2], [0, 0, 1]])
    colors = np.arange(H * W * 3, dtype=np.int64).reshape(H, W, 3) % 256
    return RegisteredImage("cam.png", c2w, K, (W, H), depth=depth.astype(np.float32),
                           depth_conf=None if conf is None else conf.astype(np.float32), colors=colors.astype(np.uint8))


def test_dense_points_lie_on_the_analytic_plane_and_respect_the_confidence_filter():
    H, W = 12, 16
    depth = np.full((H, W), 2.0)
    depth[0, 0] = np.nan
    depth[0, 1] = -1.0
    conf = np.where((np.arange(H)[:, None] + np.arange(W)) % 2 == 0, 3.0, 1.0)
    conf[5, 5] = 1.5  # exactly at the threshold: dropped (keep iff conf > threshold)
    cam = _tilted_camera(depth, conf)
    comp = AlignedComponent([cam, cam], SparsePoints(np.zeros((0, 3)), np.zeros((0, 3))))
    cloud = dense_point_cloud(comp, conf_threshold=1.5)

    keep = (conf > 1.5) & np.isfinite(depth) & (depth > 0)
    assert len(cloud) == 2 * keep.sum()
    normal, centre = cam.cam2world[:3, 2], cam.cam2world[:3, 3]
    np.testing.assert_allclose((cloud.xyz - centre) @ normal, 2.0, atol=1e-5)  # fronto-parallel plane at depth 2
    np.testing.assert_array_equal(cloud.image_id, np.repeat([0, 1], keep.sum()))
    np.testing.assert_array_equal(cloud.rgb[:keep.sum()], cam.colors[keep])
    assert cloud.confidence.min() == 3.0
    # the principal point (centre of the 16x12 image, here between pixels) lies on the optical axis
    v, u = np.nonzero(keep)
    rays = np.stack([u - (W - 1) / 2, v - (H - 1) / 2], 1) / 50.0 * 2.0
    expected = np.column_stack([rays, np.full(len(u), 2.0)]) @ cam.cam2world[:3, :3].T + centre
    np.testing.assert_allclose(cloud.xyz[:keep.sum()], expected, atol=1e-5)

    strided = dense_point_cloud(comp, conf_threshold=1.5, stride=2)
    assert len(strided) == 2 * keep[::2, ::2].sum()


def test_images_without_confidence_keep_all_valid_points_and_clouds_subsample():
    depth = np.full((6, 8), 1.0)
    comp = AlignedComponent([_tilted_camera(depth, None)], SparsePoints(np.zeros((0, 3)), np.zeros((0, 3))))
    cloud = dense_point_cloud(comp, conf_threshold=100.0)
    assert len(cloud) == 48 and cloud.confidence is None
    sub = cloud.random_subset(10, seed=1)
    assert len(sub) == 10
    rows = {tuple(p) for p in cloud.xyz.tolist()}
    assert all(tuple(p) in rows for p in sub.xyz.tolist())
    np.testing.assert_array_equal(sub.xyz, cloud.random_subset(10, seed=1).xyz)
    assert cloud.random_subset(100) is cloud
