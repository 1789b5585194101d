"""Alignment metrics against analytic expectations."""
from __future__ import annotations

import numpy as np
import pytest

from mast3r_sfm_dpp.core.geometry import rotation_about_axis
from mast3r_sfm_dpp.sfm.align.metrics import (
    ate_rel,
    depth_abs_rel,
    focal_errors,
    pose_metrics,
    relative_rotation_errors,
    relative_translation_errors,
)


def _poses(n: int, rng: np.random.Generator) -> np.ndarray:
    c2w = np.repeat(np.eye(4)[None], n, 0)
    for k in range(n):
        c2w[k, :3, :3] = rotation_about_axis(rng.standard_normal(3), rng.uniform(0, np.pi))
        c2w[k, :3, 3] = rng.standard_normal(3) * 3
    return c2w


def _similarity(c2w: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = c2w.copy()
    out[:, :3, :3] = R @ c2w[:, :3, :3]
    out[:, :3, 3] = s * c2w[:, :3, 3] @ R.T + t
    return out


def test_metrics_are_gauge_free_and_detect_errors():
    rng = np.random.default_rng(1)
    gt = _poses(6, rng)
    est = _similarity(gt, 0.3, rotation_about_axis(np.array([0, 1.0, 0]), 2.0), np.array([5.0, 1, -2]))
    m = pose_metrics(est, gt)
    assert m["ate_rel"] < 1e-12 and m["rre_max"] < 1e-6 and m["rte_max"] < 1e-5
    bad = est.copy()
    bad[2, :3, :3] = bad[2, :3, :3] @ rotation_about_axis(np.array([1.0, 0, 0]), np.radians(3.0))
    rre = relative_rotation_errors(bad, gt)
    assert rre.max() == pytest.approx(3.0, abs=1e-6)
    assert np.sum(rre > 1.0) == 5  # the 5 pairs that involve camera 2
    moved = est.copy()
    moved[0, :3, 3] += 0.5
    assert ate_rel(moved, gt)[1] > 1e-3 and relative_translation_errors(moved, gt).max() > 0.1


def test_focal_and_depth_errors():
    K = np.array([[[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]] * 2)
    est = K.copy()
    est[1, 0, 0] = est[1, 1, 1] = 103.0
    assert np.allclose(focal_errors(est, K), [0, 0.03])
    gt = [np.full((4, 4), 2.0), np.full((4, 4), 4.0)]
    assert depth_abs_rel([g / 2 for g in gt], gt, 2.0) == 0.0
    assert depth_abs_rel([g * 1.1 for g in gt], gt, 1.0) == pytest.approx(0.1)
