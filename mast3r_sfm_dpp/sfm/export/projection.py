"""Projection of many world points into a registered image (the dense clean-up's and the TSDF's inner loop).

Skinny products ``(N, 3) @ (3, 3)`` are computed one coordinate at a time: BLAS handles them poorly
(an order of magnitude slower than three scaled sums on the machines measured).
"""
from __future__ import annotations

import numpy as np

from mast3r_sfm_dpp.core.types import RegisteredImage


def transform(points: np.ndarray, matrix: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) ``points @ matrix.T + offset`` (float64)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    m = np.asarray(matrix, np.float64)
    cols = [m[k, 0] * p[:, 0] + m[k, 1] * p[:, 1] + m[k, 2] * p[:, 2] for k in range(3)]
    if offset is not None:
        cols = [c + float(o) for c, o in zip(cols, offset)]
    return np.stack(cols, 1)


def project(image: RegisteredImage, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera depth ``z`` and pixel coordinates ``(u, v)`` (pixel-centre convention) of (N, 3) world points.

    Points at ``z <= 0`` get meaningless ``u, v`` (possibly inf/NaN): test ``z > 0`` first.
    """
    rot, centre = image.cam2world[:3, :3], image.cam2world[:3, 3]
    w = np.asarray(world, np.float64).reshape(-1, 3)
    d = [w[:, k] - centre[k] for k in range(3)]
    x, y, z = (rot[0, k] * d[0] + rot[1, k] * d[1] + rot[2, k] * d[2] for k in range(3))  # R^T (X - t)
    K = np.asarray(image.K, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = K[2, 0] * x + K[2, 1] * y + K[2, 2] * z
        u = (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / h
        v = (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / h
    return z, u, v


def lift(image: RegisteredImage) -> np.ndarray:
    """(H, W, 3) float64 world points of ``image.depth`` (same as ``image.dense_points()``, faster)."""
    if image.depth is None:
        raise ValueError(f"{image.name}: no dense depth")
    H, W = image.depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], 1)
    cam = transform(pixels, np.linalg.inv(image.K)) * np.asarray(image.depth, np.float64).reshape(-1, 1)
    return transform(cam, image.cam2world[:3, :3], image.cam2world[:3, 3]).reshape(H, W, 3)
