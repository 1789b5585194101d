"""Known camera poses in the bundle adjustment: the aligned component moved into the user's frame, then those
poses held fixed or by a prior (:attr:`~mast3r_sfm_dpp.sfm.align.config.AlignConfig.known_poses`)."""
from __future__ import annotations

import logging

import numpy as np

from mast3r_sfm_dpp.core.geometry import nearest_rotation
from mast3r_sfm_dpp.sfm.align.bundle import BundleState, PosePrior
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta

log = logging.getLogger(__name__)


def known_images(metas: list[ImageMeta], cfg: AlignConfig) -> np.ndarray:
    """Indices of the images whose known pose the alignment uses (empty with ``known_poses='none'``)."""
    if cfg.known_poses == "none":
        return np.zeros(0, np.int64)
    return np.array([i for i, m in enumerate(metas) if m.cam2world is not None], np.int64)


def to_user_frame(state: BundleState, metas: list[ImageMeta], known: np.ndarray, unit: float) -> BundleState:
    """``state`` moved by the similarity that best maps its known cameras onto their given poses: rotation from
    their orientations (chordal mean), scale from their centres' spread (``unit``, the length of one normalised
    unit in the input's units, with fewer than two), translation from their centres."""
    c2w = np.stack([np.asarray(metas[i].cam2world, np.float64) for i in known])
    est_rot = state.rotation[known].transpose(0, 2, 1)  # camera-to-world
    rot = nearest_rotation((c2w[:, :3, :3] @ est_rot.transpose(0, 2, 1)).sum(0))
    est_c, given_c = state.centers[known], c2w[:, :3, 3]
    spread_est = np.sqrt(((est_c - est_c.mean(0)) ** 2).sum(1).mean())
    spread_given = np.sqrt(((given_c - given_c.mean(0)) ** 2).sum(1).mean())
    scale = spread_given / spread_est if len(known) >= 2 and spread_est > 0 and spread_given > 0 else unit
    shift = given_c.mean(0) - scale * rot @ est_c.mean(0)
    out = state.copy()
    out.rotation = state.rotation @ rot.T
    out.translation = scale * state.translation - out.rotation @ shift
    out.points = scale * state.points @ rot.T + shift
    out.log_scale = state.log_scale + np.log(scale)
    log.info("known poses: %d image(s); component moved into their frame (scale %.4g)", len(known), scale)
    return out


def given_poses(metas: list[ImageMeta], known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotations (k, 3, 3) and translations (k, 3) of the known images."""
    w2c = np.linalg.inv(np.stack([np.asarray(metas[i].cam2world, np.float64) for i in known]))
    return w2c[:, :3, :3], w2c[:, :3, 3]


def pose_prior(metas: list[ImageMeta], known: np.ndarray, cfg: AlignConfig) -> PosePrior:
    """The Gaussian prior of ``known_poses='prior'`` (translation std from the known centres' spread)."""
    R, t = given_poses(metas, known)
    centers = np.stack([np.asarray(metas[i].cam2world, np.float64)[:3, 3] for i in known])
    spread = np.sqrt(((centers - centers.mean(0)) ** 2).sum(1).mean()) if len(known) >= 2 else 1.0
    return PosePrior(images=known, rotation=R, translation=t, rotation_sigma=np.radians(cfg.pose_prior_deg),
                     translation_sigma=max(cfg.pose_prior_position * spread, 1e-12))
