"""Pure geometry on numpy arrays: rotations and quaternions, rigid poses, point transforms, pinhole cameras.

The one home of these conventions (stated for the package in :mod:`mast3r_sfm_dpp.core.types`):

* Camera frame OpenCV (x right, y down, z forward); poses are ``cam2world`` (4, 4) matrices unless a name
  says ``w2c`` / ``world2cam``.
* Quaternions ``(w, x, y, z)`` (COLMAP's order), unit norm, ``w >= 0`` when produced here.
* Pixels ``(x, y)`` with pixel centres at integer coordinates; ``K`` maps camera rays to such pixels.

Skinny products ``(N, 3) @ (3, 3)`` are computed one coordinate at a time (:func:`transform`): BLAS handles
them poorly (an order of magnitude slower than three scaled sums on the machines measured), and they are
the inner loop of the dense clean-up and the TSDF fusion.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


# ---------------------------------------------------------------------------------------------- rotations
def rotation_angle_deg(rot: np.ndarray) -> np.ndarray:
    """Angle in degrees of rotation matrices ``(..., 3, 3)``.

    Uses ``||R - I||_F = 2 sqrt(2) sin(angle / 2)``, which stays accurate near 0 (unlike ``arccos`` of
    the trace, whose float32 round-off alone reads as ~0.02 degrees).
    """
    dist = np.linalg.norm(rot - np.eye(3), axis=(-2, -1))
    return np.degrees(2.0 * np.arcsin(np.clip(dist / (2.0 * np.sqrt(2.0)), 0.0, 1.0)))


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices ``[v]x`` of vectors ``v`` (..., 3): ``[v]x @ w = v x w``."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation of ``angle_rad`` about the (not necessarily unit) ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, np.float64)
    k = skew(axis / np.linalg.norm(axis))
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * k @ k


def exp_so3(w: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices of rotation vectors ``w`` (n, 3) (Rodrigues, also near zero)."""
    theta = np.linalg.norm(w, axis=-1)[:, None, None]
    k = skew(w)
    small = theta < 1e-12
    a = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5, (1 - np.cos(theta)) / np.where(small, 1.0, theta**2))
    return np.eye(3) + a * k + b * k @ k


def log_so3(R: np.ndarray) -> np.ndarray:
    """(n, 3) rotation vectors of rotation matrices ``R`` (n, 3, 3) (angles below pi): the inverse of
    :func:`exp_so3`."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    small = theta < 1e-8
    factor = np.where(small, 0.5, theta / (2 * np.sin(np.where(small, 1.0, theta))))
    return vee * factor[:, None]


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """The rotations nearest (Frobenius) to the (..., 3, 3) matrices ``m`` (SVD, determinant +1)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= d[..., None]
    return u @ vt


def qvec_to_rotmat(qvec: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = np.asarray(qvec, dtype=np.float64) / np.linalg.norm(qvec)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """(4,) unit quaternion (w, x, y, z) with w >= 0 of a (3, 3) rotation matrix."""
    x, y, z, w = Rotation.from_matrix(np.asarray(R, np.float64)).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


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


# ---------------------------------------------------------------------------------------------- poses, points
def pose_inverse(T: np.ndarray) -> np.ndarray:
    """(4, 4) inverse of a rigid (4, 4) pose (``cam2world`` <-> ``world2cam``)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform(points: np.ndarray, matrix: np.ndarray, offset: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float64 ``points @ matrix.T + offset`` of points ``(..., 3)``, one coordinate at a time."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    m = np.asarray(matrix, np.float64)
    cols = [m[k, 0] * p[:, 0] + m[k, 1] * p[:, 1] + m[k, 2] * p[:, 2] for k in range(3)]
    if offset is not None:
        cols = [c + float(o) for c, o in zip(cols, offset)]
    return np.stack(cols, 1)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Float64 points ``(..., 3)`` moved by a (4, 4) (or (3, 4)) transform ``T``."""
    pts = np.asarray(pts)
    return transform(pts, T[:3, :3], T[:3, 3]).reshape(pts.shape)


def apply_homography(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 2) float64 pixels ``xy (N, 2)`` mapped by a (3, 3) homography (e.g. network -> original pixels)."""
    h = np.c_[np.asarray(xy, np.float64).reshape(-1, 2), np.ones(len(xy))] @ np.asarray(H, np.float64).T
    return h[:, :2] / h[:, 2:]


# ---------------------------------------------------------------------------------------------- pinhole cameras
def intrinsics_matrix(focal: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) pinhole matrix with one focal length."""
    return np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])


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


def pixel_rays(K: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Camera rays with unit z, ``(..., 3)``, of integer or float pixels ``xy (..., 2)`` (``K`` without skew)."""
    xy = np.asarray(xy, np.float64)
    x = (xy[..., 0] - K[0, 2]) / K[0, 0]
    y = (xy[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1)


def project(cam2world: np.ndarray, K: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera depth ``z`` and pixel coordinates ``u``, ``v`` (each (N,) float64) of world points ``(..., 3)``.

    Points at ``z <= 0`` get meaningless ``u, v`` (possibly inf/NaN): test ``z > 0`` first.
    """
    rot, centre = np.asarray(cam2world, np.float64)[:3, :3], np.asarray(cam2world, np.float64)[:3, 3]
    w = np.asarray(world, np.float64).reshape(-1, 3)
    d = [w[:, k] - centre[k] for k in range(3)]
    x, y, z = (rot[0, k] * d[0] + rot[1, k] * d[1] + rot[2, k] * d[2] for k in range(3))  # R^T (X - t)
    K = np.asarray(K, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = K[2, 0] * x + K[2, 1] * y + K[2, 2] * z
        u = (K[0, 0] * x + K[0, 1] * y + K[0, 2] * z) / h
        v = (K[1, 0] * x + K[1, 1] * y + K[1, 2] * z) / h
    return z, u, v


def lift(cam2world: np.ndarray, K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 world points of every pixel of an (H, W) depth map (z in the camera frame)."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(H * W)], 1)
    cam = transform(pixels, np.linalg.inv(K)) * np.asarray(depth, np.float64).reshape(-1, 1)
    c2w = np.asarray(cam2world, np.float64)
    return transform(cam, c2w[:3, :3], c2w[:3, 3]).reshape(H, W, 3)


def sampson_errors(rot_a: np.ndarray, center_a: np.ndarray, K_a: np.ndarray, rot_b: np.ndarray,
                   center_b: np.ndarray, K_b: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """(M,) Sampson (first-order geometric) distance, in pixels, of ``M`` matches ``uv_a <-> uv_b`` (M, 2) to the
    epipolar geometry of their cameras: camera-to-world rotations ``rot_*`` (M, 3, 3), centres ``center_*`` (M, 3)
    and intrinsics ``K_*`` (M, 3, 3), one row per match. Zero for a match consistent with the two cameras,
    whatever its depth; about ``|d| / sqrt(2)`` for a pixel moved by ``d`` across the epipolar line."""
    rel = np.einsum("mji,mjk->mik", rot_b, rot_a)  # a's camera frame to b's
    t = np.einsum("mji,mj->mi", rot_b, center_a - center_b)
    F = np.linalg.inv(K_b).transpose(0, 2, 1) @ skew(t) @ rel @ np.linalg.inv(K_a)
    xa = np.c_[uv_a, np.ones(len(uv_a))]
    xb = np.c_[uv_b, np.ones(len(uv_b))]
    Fxa = np.einsum("mij,mj->mi", F, xa)
    Ftxb = np.einsum("mji,mj->mi", F, xb)
    denom = Fxa[:, 0] ** 2 + Fxa[:, 1] ** 2 + Ftxb[:, 0] ** 2 + Ftxb[:, 1] ** 2
    return np.abs((xb * Fxa).sum(1)) / np.sqrt(np.maximum(denom, 1e-300))
