"""Small pure geometry helpers on numpy arrays (conventions: :mod:`mast3r_sfm_dpp.core.types`)."""
from __future__ import annotations

import numpy as np


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
            with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Weighted least-squares similarity with ``dst ~= s * R @ src + t`` (Umeyama 1991).

    ``src``, ``dst``: (N, 3); ``weights``: (N,) >= 0 (uniform if ``None``).
    Returns ``(s, R (3, 3), t (3,))`` in float64; ``s = 1`` when ``with_scale`` is false.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    sign[2] = np.sign(np.linalg.det(u) * np.linalg.det(vt)) or 1.0
    rot = (u * sign) @ vt
    var_s = float(w @ (xs**2).sum(1))
    scale = float((d * sign).sum() / var_s) if with_scale and var_s > 0 else 1.0
    return scale, rot, mu_d - scale * rot @ mu_s


def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Angle in degrees of rotation matrices ``(..., 3, 3)``.

    Uses ``||R - I||_F = 2 sqrt(2) sin(angle / 2)``, which stays accurate near 0 (unlike ``arccos`` of
    the trace, whose float32 round-off alone reads as ~0.02 degrees).
    """
    dist = np.linalg.norm(rot - np.eye(3), axis=(-2, -1))
    return np.degrees(2.0 * np.arcsin(np.clip(dist / (2.0 * np.sqrt(2.0)), 0.0, 1.0)))


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation of ``angle_rad`` about the (not necessarily unit) ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * k @ k


def pixel_grid(height: int, width: int, stride: int = 1) -> np.ndarray:
    """(H/stride, W/stride, 2) integer pixel coordinates ``(x, y)`` sampled at ``stride//2 + k*stride``.

    With ``stride == 1`` this is every pixel; otherwise the sampling of the partner point maps of
    :mod:`mast3r_sfm_dpp.sfm.pairwise.artefact` (and the anchor pixels of the alignment).
    """
    off = stride // 2 if stride > 1 else 0
    ys = np.arange(height // stride) * stride + off
    xs = np.arange(width // stride) * stride + off
    x, y = np.meshgrid(xs, ys)
    return np.stack([x, y], -1)


def intrinsics_matrix(focal: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) pinhole matrix with one focal length."""
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


def pixel_rays(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Camera rays with unit z, ``(..., 3)``, of integer or float pixels ``xy (..., 2)``."""
    xy = np.asarray(xy, np.float64)
    x = (xy[..., 0] - K[0, 2]) / K[0, 0]
    y = (xy[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points ``(..., 3)``."""
    return pts @ T[:3, :3].T + T[:3, 3]
