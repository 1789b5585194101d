"""Configuration of the sparse global alignment (one dataclass, documented defaults).

Units: after initialisation the scene is normalised so that the median canonical depth is 1; every
length below (robust-loss scales, translation steps) is in those units, which makes the optimisation
independent of the scene's scale. Angles are radians, focal-related terms are relative (log focal).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

Level = Literal["coarse", "refine", "refine+depth"]
LEVELS: tuple[str, ...] = get_args(Level)
"""``coarse``: 3D matching only; ``refine``: + 2D reprojection on poses and intrinsics;
``refine+depth``: + the anchor depths (with a prior tying them to the canonical depths). Because the
reprojection error discounts the epipolar component that depth errors produce, depths move little and
``refine+depth`` ends within noise of ``refine`` on the synthetic scenes (the official refine+depth
degraded translations, focals and depths there)."""


@dataclass
class AlignConfig:
    """How to align one component. Defaults are the ones validated on the §8.2 synthetic scenes."""

    level: Level = "refine"
    """One of :data:`LEVELS`. Default ``refine``: the best level on noisy data in the official code too."""
    subsample: int = 8
    """Anchor cell size (px); anchors sit at ``subsample//2 + k*subsample``."""
    pixel_sigma: float = 1.0
    """Expected error (px) of a match and of a point-map direction."""
    depth_sigma: float = 0.025
    """Expected relative depth error of the point maps. Both stages weight the error component along a
    viewing ray (coarse) / an epipolar line (fine) -- the one a depth error produces -- by
    ``pixel_sigma / (focal * depth_sigma)`` (at most 1), close to a Mahalanobis distance of the actual
    errors; 0 gives the isotropic official distances. Measured on the §8.2 'mild' scenes this divides
    the coarse pose errors by about 5, and without it a reprojection error with frozen depths pulls the
    poses towards the depth noise (worse rotations and depths than the coarse stage)."""
    lr1: float = 0.02
    """Coarse learning rate. Lower than the official 0.07 because every camera starts from the
    Procrustes initialisation (not from identity) in normalised units, where 0.07 is a 7 % jump."""
    niter1: int = 300
    """Coarse iterations (official: 300)."""
    coarse_loss: str = "cauchy"
    """Robust kernel of the coarse 3D distances: 'cauchy' (default), 'geman-mcclure', 'l1' or 'gamma-<g>'
    (official: 'gamma-1.5', which grows faster than linearly and is not robust to outlier matches)."""
    coarse_scale: float = 0.05
    """Scale of the coarse kernel. Distances are relative to the match's depth, so 3D residuals much
    larger than 5 % of the depth count as outliers (Cauchy influence ~ scale^2 / residual)."""
    coarse_anneal: float = 20.0
    """The coarse kernel scale starts this many times larger and shrinks geometrically to
    ``coarse_scale`` over the first half of the coarse stage (graduated non-convexity), so that a
    loop-closure error of the initial chain is not mistaken for outliers."""
    lr2: float = 0.01
    """Fine learning rate (official: 0.01)."""
    niter2: int = 150
    """Fine iterations; 0 skips the fine stage. Official: 300; it starts from a converged coarse stage
    here (not from a poor one), and 150 reach the accuracy of 300 on the §8.2 scenes at half the cost."""
    fine_loss: str = "cauchy"
    """Robust kernel of the reprojection errors (px). The official rho_0.5 ('gamma-0.5') is available;
    measured on the §8.2 scenes, a Cauchy kernel (quadratic for inliers) gives better poses."""
    fine_scale: float = 3.0
    """Scale (px) of the fine kernel when it is 'cauchy' or 'geman-mcclure'."""
    fine_outlier_factor: float = 3.0
    """Matches whose coarse residual exceeds this many ``coarse_scale`` are left out of the fine stage."""
    opt_pp: bool = True
    """Optimise the principal points in the fine stage."""
    shared_intrinsics: bool = False
    """One focal and one principal point for all images (same camera; needs one image size)."""
    known_intrinsics: bool = False
    """Use the ``K`` of each :class:`~mast3r_sfm_dpp.sfm.align.inputs.ImageMeta` and never change it."""
    focal_prior: float = 0.01
    """Std of the Gaussian prior on log focal around its initial value (fine stage). About 1 %: the focal
    is weakly observable in low-parallax views (dolly-zoom) and otherwise drifts with the depth noise."""
    pp_prior: float = 0.005
    """Std of the Gaussian prior on the principal point (fraction of the image size, fine stage)."""
    depth_prior: float = 0.02
    """Std of the prior tying each anchor depth to its canonical value (relative units, refine+depth)."""
    weiszfeld_iters: int = 10
    """Re-weighted iterations of the focal initialisation."""
    dtype: Literal["float32", "float64"] = "float32"
    """Optimisation dtype ('float32' or 'float64')."""
    device: str = "cpu"
    """Torch device of the optimisation."""
    num_threads: int | None = None
    """Torch CPU threads during the alignment (restored afterwards); ``None`` keeps torch's setting.
    The per-iteration work is small (tens of thousands of matches), so on a shared or loaded CPU one
    thread is often faster than several (measured: up to 10x)."""

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")
