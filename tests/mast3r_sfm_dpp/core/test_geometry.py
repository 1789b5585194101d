"""The geometry module against analytic expectations: rotations, quaternions, poses, projection and lifting."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mast3r_sfm_dpp.core.geometry import (
    apply_homography,
    exp_so3,
    intrinsics_matrix,
    lift,
    log_so3,
    nearest_rotation,
    pixel_grid,
    pixel_rays,
    pose_inverse,
    project,
    qvec_to_rotmat,
    rotation_about_axis,
    rotation_angle_deg,
    rotmat_to_qvec,
    sampson_errors,
    skew,
    transform,
    transform_points,
    umeyama,
)


def _pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.standard_normal(3)
    return T


def test_umeyama_recovers_similarity_with_weights():
    rng = np.random.default_rng(0)
    src = rng.standard_normal((50, 3))
    R = rotation_about_axis(np.array([1.0, 2, 3]), 0.7)
    dst = 2.5 * src @ R.T + np.array([1.0, -2, 0.5])
    dst[:5] += 100.0  # outliers with zero weight
    w = np.ones(50)
    w[:5] = 0
    s, R_est, t = umeyama(src, dst, w)
    assert s == pytest.approx(2.5, rel=1e-12)
    assert np.allclose(R_est, R, atol=1e-12) and np.allclose(t, [1, -2, 0.5], atol=1e-12)
    assert umeyama(src[5:], dst[5:], with_scale=False)[0] == 1.0

def test_rotation_angle_is_accurate_near_zero():
    angles = np.array([1e-5, 0.01, 1.0, 90.0, 179.0])
    rots = np.stack([rotation_about_axis(np.array([0.3, -1, 0.2]), np.radians(a)) for a in angles])
    assert np.allclose(rotation_angle_deg(rots), angles, rtol=1e-6, atol=1e-9)

def test_so3_exponential_and_logarithm():
    rng = np.random.default_rng(1)
    axes = rng.standard_normal((20, 3))
    w = axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.geomspace(1e-10, 3.0, 20)[:, None]  # below pi
    w[0] = 0.0
    R = exp_so3(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(log_so3(R), w, atol=1e-9)
    v, x = rng.standard_normal((5, 3)), rng.standard_normal((5, 3))
    np.testing.assert_allclose((skew(v) @ x[..., None])[..., 0], np.cross(v, x), atol=1e-12)


def test_nearest_rotation_of_a_noisy_rotation_and_of_a_reflection():
    R = np.stack([Rotation.random(random_state=seed).as_matrix() for seed in range(4)])
    noisy = R + 1e-3 * np.random.default_rng(2).standard_normal(R.shape)
    near = nearest_rotation(noisy)
    assert np.allclose(np.linalg.det(near), 1.0) and np.abs(near - R).max() < 5e-3
    assert np.abs(near - noisy).max() < np.abs(R - noisy).max() + 1e-12  # no farther than the rotation it came from
    flipped = nearest_rotation(R[0] @ np.diag([1.0, 1.0, -1.0]))  # a reflection: still a rotation, det +1
    assert np.allclose(flipped @ flipped.T, np.eye(3)) and np.linalg.det(flipped) == pytest.approx(1.0)


def test_quaternion_convention():
    # COLMAP: (w, x, y, z); 90 degrees about z
    R = qvec_to_rotmat(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    for seed in range(20):
        Q = Rotation.random(random_state=seed).as_matrix()
        q = rotmat_to_qvec(Q)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(qvec_to_rotmat(q), Q, atol=1e-12)


def test_pose_inverse_and_transforms_agree_with_the_matrix_inverse():
    T = _pose(3)
    np.testing.assert_allclose(pose_inverse(T), np.linalg.inv(T), atol=1e-12)
    pts = np.random.default_rng(0).standard_normal((4, 5, 3)).astype(np.float32)
    moved = transform_points(T, pts)
    assert moved.shape == pts.shape and moved.dtype == np.float64
    np.testing.assert_allclose(moved, pts @ T[:3, :3].T + T[:3, 3], atol=1e-6)
    np.testing.assert_allclose(transform_points(pose_inverse(T), moved), pts, atol=1e-6)
    np.testing.assert_allclose(transform(pts, T[:3, :3]), pts.reshape(-1, 3) @ T[:3, :3].T, atol=1e-6)


def test_homography_maps_pixels_and_its_inverse_maps_them_back():
    H = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]])  # network -> original at twice the size
    xy = np.array([[0, 0], [10, 3]])
    np.testing.assert_allclose(apply_homography(H, xy), [[0.5, 0.5], [20.5, 6.5]])
    np.testing.assert_allclose(apply_homography(np.linalg.inv(H), apply_homography(H, xy)), xy, atol=1e-12)


def test_lift_then_project_gives_back_every_pixel_and_its_depth():
    H, W = 6, 8
    K = intrinsics_matrix(10.0, 3.5, 2.5)
    c2w = _pose(4)
    depth = 1.0 + np.random.default_rng(1).random((H, W))
    world = lift(c2w, K, depth)
    assert world.shape == (H, W, 3)
    z, u, v = project(c2w, K, world)
    grid = pixel_grid(H, W).reshape(-1, 2)
    np.testing.assert_allclose(z, depth.reshape(-1), atol=1e-12)
    np.testing.assert_allclose(np.stack([u, v], 1), grid, atol=1e-9)
    cam = pixel_rays(K, grid) * depth.reshape(-1, 1)  # the same points through the unit-z rays
    np.testing.assert_allclose(transform_points(c2w, cam), world.reshape(-1, 3), atol=1e-12)


def test_pixel_grid_samples_stride_centres():
    g = pixel_grid(8, 12, stride=4)
    assert g.shape == (2, 3, 2)
    assert g[0, 0].tolist() == [2, 2] and g[1, 2].tolist() == [10, 6]


def test_sampson_error_is_zero_on_true_matches_and_the_analytic_distance_on_a_stereo_rig():
    rng = np.random.default_rng(3)
    K = intrinsics_matrix(300.0, 160.0, 120.0)
    a, b = _pose(1), _pose(2)
    world = a[:3, 3] + (a[:3, :3] @ np.c_[rng.uniform(-1, 1, (50, 2)), np.ones(50)].T).T * rng.uniform(2, 9, (50, 1))
    uv = [np.stack(project(cam, K, world)[1:], 1) for cam in (a, b)]

    def rows(T):  # one pose and K per match
        return np.repeat(T[None, :3, :3], 50, 0), np.repeat(T[None, :3, 3], 50, 0), np.repeat(K[None], 50, 0)

    assert np.abs(sampson_errors(*rows(a), *rows(b), uv[0], uv[1])).max() < 1e-6
    # a rectified stereo pair: epipolar lines are the rows, so a vertical shift d of one pixel reads d / sqrt(2)
    # (the first-order correction splits it between both images), a horizontal one (a depth change) 0
    right = np.eye(4)
    right[0, 3] = 0.3
    shift = rng.uniform(-3, 3, 50)
    left_uv = rng.uniform(0, 300, (50, 2))
    vertical = sampson_errors(*rows(np.eye(4)), *rows(right), left_uv, left_uv + np.c_[np.zeros(50), shift])
    np.testing.assert_allclose(vertical, np.abs(shift) / np.sqrt(2), atol=1e-9)
    horizontal = sampson_errors(*rows(np.eye(4)), *rows(right), left_uv, left_uv + np.c_[shift, np.zeros(50)])
    assert np.abs(horizontal).max() < 1e-9
