"""Configuration of the sparse global alignment (one dataclass, documented defaults).

Units: after initialisation the scene is normalised so that the median canonical depth is 1; every
length below (robust-loss scales, translation steps) is in those units, which makes the optimisation
independent of the scene's scale. Angles are radians, focal-related terms are relative (log focal).
"""
from __future__ import annotations

from dataclasses import dataclass

LEVELS = ("coarse", "refine", "refine+depth")
"""``coarse``: 3D matching only; ``refine``: + 2D reprojection on poses and intrinsics;
``refine+depth``: + the anchor depths (with a prior tying them to the canonical depths)."""


@dataclass
class AlignConfig:
    """How to align one component. Defaults are the ones validated on the §8.2 synthetic scenes."""

    level: str = "refine"
    """One of :data:`LEVELS`. Default ``refine``: the best level on noisy data in the official code too."""
    subsample: int = 8
    """Anchor cell size (px); anchors sit at ``subsample//2 + k*subsample``."""
    lr1: float = 0.02
    """Coarse learning rate. Lower than the official 0.07 because every camera starts from the
    Procrustes initialisation (not from identity) in normalised units, where 0.07 is a 7 % jump."""
    niter1: int = 300
    """Coarse iterations (official: 300)."""
    coarse_loss: str = "cauchy"
    """Robust kernel of the coarse 3D distances: 'cauchy', 'geman-mcclure', 'l1' or 'gamma-<g>'."""
    coarse_scale: float = 0.05
    """Scale of the coarse kernel, in units of the match's depth (distances are divided by it):
    3D residuals much larger than 5 % of the depth count as outliers."""
    coarse_ray_weight: float = 1.0
    """Weight of the component of a 3D residual along the viewing ray (1 = isotropic distance)."""
    coarse_anneal: float = 20.0
    """The coarse kernel scale starts this many times larger and shrinks geometrically to
    ``coarse_scale`` over the first half of the coarse stage (graduated non-convexity), so that a
    loop-closure error of the initial chain is not mistaken for outliers."""
    lr2: float = 0.01
    """Fine learning rate (official: 0.01)."""
    niter2: int = 300
    """Fine iterations (official: 300); 0 skips the fine stage."""
    fine_loss: str = "gamma-0.5"
    """Robust kernel of the reprojection errors in px (official: 'gamma-0.5'); same choices as coarse."""
    fine_scale: float = 2.0
    """Scale (px) of the fine kernel when it is 'cauchy' or 'geman-mcclure'."""
    fine_outlier_factor: float = 10.0
    """Matches whose coarse 3D residual exceeds this many ``coarse_scale`` are left out of the fine stage."""
    fine_ray_weight: float = 1.0
    """Weight of the reprojection-error component along the epipolar line (1 = plain distance)."""
    fine_2d_weight: float = 1.0
    """Weight of the 2D reprojection term of the fine stage."""
    fine_consistency: float = 1.0
    """Weight of the coarse 3D residuals (in px units) kept as a prior in the fine stage."""
    opt_pp: bool = True
    """Optimise the principal points in the fine stage."""
    shared_intrinsics: bool = False
    """One focal and one principal point for all images (same camera; needs one image size)."""
    known_intrinsics: bool = False
    """Use the ``K`` of each :class:`~mast3r_sfm_dpp.align.inputs.ImageMeta` and never change it."""
    focal_prior: float = 0.01
    """Std of the Gaussian prior on log focal around its initial value (fine stage). About 1 %: the focal
    is weakly observable in low-parallax views (dolly-zoom) and otherwise drifts with the depth noise."""
    pp_prior: float = 0.005
    """Std of the Gaussian prior on the principal point (fraction of the image size, fine stage)."""
    depth_prior: float = 0.02
    """Std of the prior tying each anchor depth to its canonical value (relative units, refine+depth)."""
    weiszfeld_iters: int = 10
    """Re-weighted iterations of the focal initialisation."""
    dtype: str = "float32"
    """Optimisation dtype ('float32' or 'float64')."""
    device: str = "cpu"
    """Torch device of the optimisation."""
    seed: int = 0
    """Seed of the torch generator (the optimisation itself is deterministic)."""

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")
