"""Gauge-free accuracy metrics of an aligned component against ground truth (docs/method.md §8.1).

All functions take estimated and true values for the same images in the same order.
"""
from __future__ import annotations

import numpy as np

from mast3r_sfm_dpp.core.geometry import rotation_angle_deg, umeyama


def align_centers(est: np.ndarray, gt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R, t)`` mapping estimated camera centres ``(N, 3)`` onto the true ones."""
    return umeyama(est, gt, with_scale=True)


def ate_rel(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> tuple[float, float]:
    """``(ATE, ATE_rel)``: RMSE of the similarity-aligned centres, and that divided by the mean
    distance of the true centres to their centroid. Poses: (N, 4, 4) cam-to-world."""
    est, gt = est_c2w[:, :3, 3], gt_c2w[:, :3, 3]
    s, R, t = align_centers(est, gt)
    err = np.sqrt(np.mean(np.sum((s * est @ R.T + t - gt) ** 2, 1)))
    spread = np.mean(np.linalg.norm(gt - gt.mean(0), axis=1))
    return float(err), float(err / spread)


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.triu_indices(n, k=1)


def relative_rotation_errors(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """Relative rotation error (degrees) of every camera pair i < j, (N(N-1)/2,)."""
    i, j = _pairs(len(est_c2w))
    rel_est = np.swapaxes(est_c2w[i, :3, :3], 1, 2) @ est_c2w[j, :3, :3]
    rel_gt = np.swapaxes(gt_c2w[i, :3, :3], 1, 2) @ gt_c2w[j, :3, :3]
    return rotation_angle_deg(np.swapaxes(rel_est, 1, 2) @ rel_gt)


def relative_translation_errors(est_c2w: np.ndarray, gt_c2w: np.ndarray) -> np.ndarray:
    """Angle (degrees) between estimated and true directions of ``c_j - c_i`` seen from camera i."""
    i, j = _pairs(len(est_c2w))

    def directions(c2w):
        d = np.einsum("pji,pj->pi", c2w[i, :3, :3], c2w[j, :3, 3] - c2w[i, :3, 3])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    cos = np.sum(directions(est_c2w) * directions(gt_c2w), 1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def focal_errors(est_K: np.ndarray, gt_K: np.ndarray) -> np.ndarray:
    """Relative focal error ``|f - f_gt| / f_gt`` per image (mean of fx, fy), (N,)."""
    f_est = (est_K[:, 0, 0] + est_K[:, 1, 1]) / 2
    f_gt = (gt_K[:, 0, 0] + gt_K[:, 1, 1]) / 2
    return np.abs(f_est - f_gt) / f_gt


def depth_abs_rel(est_depth: list[np.ndarray], gt_depth: list[np.ndarray], scale: float) -> float:
    """Median over all pixels of ``|scale * d - d_gt| / d_gt`` (``scale``: e.g. the centre alignment's)."""
    err = [np.abs(scale * e - g) / g for e, g in zip(est_depth, gt_depth)]
    return float(np.median(np.concatenate([x.ravel() for x in err])))


def own_scale(est_depth: list[np.ndarray], gt_depth: list[np.ndarray]) -> float:
    """The one global scale that best maps the estimated depths onto the true ones (median of ratios)."""
    return float(np.median(np.concatenate([(g / e).ravel() for e, g in zip(est_depth, gt_depth)])))


def pose_metrics(est_c2w: np.ndarray, gt_c2w: np.ndarray, est_K: np.ndarray | None = None,
                 gt_K: np.ndarray | None = None, est_depth: list[np.ndarray] | None = None,
                 gt_depth: list[np.ndarray] | None = None) -> dict[str, float]:
    """The §8.2 table columns for one component.

    Keys: ``ate``, ``ate_rel``, ``ate_depth`` (ATE / median true depth, when depths are given),
    ``rre_med``, ``rre_max``, ``rte_med``, ``rte_max`` (degrees), ``focal_med``, ``focal_max``,
    ``pp_med`` (px), ``depth`` (abs-rel with the centre-alignment scale), ``depth_own`` (with the
    depths' own best scale).
    """
    out: dict[str, float] = {}
    out["ate"], out["ate_rel"] = ate_rel(est_c2w, gt_c2w)
    rre, rte = relative_rotation_errors(est_c2w, gt_c2w), relative_translation_errors(est_c2w, gt_c2w)
    out.update(rre_med=float(np.median(rre)), rre_max=float(rre.max()),
               rte_med=float(np.median(rte)), rte_max=float(rte.max()))
    if est_K is not None and gt_K is not None:
        fe = focal_errors(est_K, gt_K)
        out.update(focal_med=float(np.median(fe)), focal_max=float(fe.max()),
                   pp_med=float(np.median(np.linalg.norm(est_K[:, :2, 2] - gt_K[:, :2, 2], axis=1))))
    if est_depth is not None and gt_depth is not None:
        scale = align_centers(est_c2w[:, :3, 3], gt_c2w[:, :3, 3])[0]
        out["ate_depth"] = out["ate"] / float(np.median(np.concatenate([g.ravel() for g in gt_depth])))
        out["depth"] = depth_abs_rel(est_depth, gt_depth, scale)
        out["depth_own"] = depth_abs_rel(est_depth, gt_depth, own_scale(est_depth, gt_depth))
    return out
