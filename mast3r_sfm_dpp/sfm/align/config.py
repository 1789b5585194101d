"""Configuration of the sparse global alignment (one dataclass, documented defaults).

Units: after initialisation the scene is normalised so that the median canonical depth is 1; every
length below (robust-loss scales, translation steps) is in those units, which makes the optimisation
independent of the scene's scale. Angles are radians, focal-related terms are relative (log focal).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from mast3r_sfm_dpp.core.checks import check_finite, check_int
from mast3r_sfm_dpp.core.config import check_field_types
from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.align.tracks import TrackRule

Level = Literal["coarse", "refine", "refine+depth"]
LEVELS: tuple[str, ...] = get_args(Level)
"""``coarse``: 3D matching only; ``refine``: + 2D reprojection on poses and intrinsics;
``refine+depth``: + the anchor depths (with a prior tying them to the canonical depths). Because the
reprojection error discounts the epipolar component that depth errors produce, depths move little and
``refine+depth`` ends within noise of ``refine`` on the synthetic scenes (the official refine+depth
degraded translations, focals and depths there)."""


Init = Literal["global", "tree"]
INITS: tuple[str, ...] = get_args(Init)
KERNELS = ("cauchy", "geman-mcclure", "l1", "gamma-<g>")
"""Robust kernels (``g`` a positive number), see :func:`~mast3r_sfm_dpp.sfm.align.losses.robust`."""


def check_kernel(name: str, value: str) -> None:
    """``value`` names one of :data:`KERNELS`; :class:`UserError` naming the option otherwise."""
    if value in KERNELS[:3]:
        return
    if value.startswith("gamma-"):
        try:
            g = float(value[len("gamma-"):])
        except ValueError:
            g = math.nan
        if math.isfinite(g) and g > 0:
            return
    raise UserError(f"{name} (robust kernel) must be one of {', '.join(KERNELS)} with g > 0, got {value!r}")


@dataclass(frozen=True)
class AlignConfig:
    """How to align one component. Defaults are the ones validated on the synthetic scenes of docs/method.md §8.2."""

    level: Level = "refine"
    """How far the alignment goes: ``coarse`` matches the point maps in 3D only; ``refine``
    adds the 2D reprojection of the matches on poses and intrinsics (the best level on noisy data, in the
    official code too); ``refine+depth`` also refines the anchor depths, held near the canonical ones."""
    subsample: int = 8
    """Anchor cell size (px); anchors sit at ``subsample//2 + k*subsample``."""
    pixel_sigma: float = 1.0
    """Expected error (px) of a match and of a point-map direction."""
    depth_sigma: float = 0.025
    """Expected relative depth error of the point maps. The coarse stage weights the error component
    along a viewing ray -- the one a depth error produces -- by ``pixel_sigma / (focal * depth_sigma)``
    (at most 1), close to a Mahalanobis distance of the actual errors; 0 gives the isotropic official
    distances. Measured on the §8.2 'mild' scenes this divides the coarse pose errors by about 5."""
    epipolar_depth_sigma: float = 0.2
    """Relative depth error that the fine stage assumes along an epipolar line: the component of a
    reprojection error there is weighted by
    :func:`~mast3r_sfm_dpp.sfm.align.losses.parallax_weight` of the match's actual parallax (a pixel
    error plus the shift of this depth error), 0 gives isotropic errors. 8 x :attr:`depth_sigma`: the
    point-map depth errors are smooth, shared by the matches of a pair, so they do not average out
    over them like match noise. Measured (seed 0, 'mild', refine): the earlier weight
    ``pixel_sigma / (focal * depth_sigma)``, i.e. a parallax of one focal, over-discounted small
    baselines -- the 128-camera 96x72 ring with swin-3-noncyclic goes from ATE_rel 0.060 to 0.042 (the
    32-camera street: 0.027 -> 0.015); with ``depth_sigma`` itself (0.025) the ring gets 0.037 but wide
    baselines under-discount (8-camera 512x384 arc: ATE_rel 0.0030 -> 0.0060, depths worse than the
    coarse stage's); 0.2 gives 0.0025."""
    init: Init = "global"
    """First poses: 'global' (default) averages the pairwise Procrustes similarities of *all* kept edges
    (rotations, then scales, then centres; :mod:`mast3r_sfm_dpp.sfm.align.averaging`), so that loops
    close and long chains do not pile up drift; 'tree' composes them along the maximum spanning tree
    (the earlier behaviour)."""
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
    """Fine learning rate (official: 0.01) when :attr:`fine_step_px` is ``None``."""
    fine_step_px: float | None = None
    """Initial Adam step of the fine stage in pixels instead of :attr:`lr2`: each parameter group gets the
    learning rate that moves the image by about this much (rotations and translations ``step / focal``,
    log focal ``step / (W/2)``, principal point ``step / W``). With one learning rate (the official 0.01)
    the first steps move a 512-pixel image by 4-5 pixels, far more than a fine stage starting from a
    converged coarse one has to correct: its objective first rises (x2.5 on the §8.2 'mild' arc) and the
    stage spends its iterations coming back -- on an exact scene it does not get back below the start,
    the reason it used to be rejected there. Default ``None`` (keep :attr:`lr2`) all the same: with
    1-pixel steps the 'mild' arc ends at the same objective but at a 4x larger ATE, because that
    objective is nearly flat along the directions that move the cameras (depth scale against forward
    translation), which the large steps traverse and small ones do not in 150 iterations; the fine stage
    keeps its best iterate instead (never worse than its start)."""
    niter2: int = 150
    """Fine iterations; 0 skips the fine stage. Adam (``fine_solver='adam'``): official 300; it starts from a
    converged coarse stage here, and 150 reach the accuracy of 300 on the §8.2 scenes at half the cost. Bundle
    adjustment: the most Levenberg-Marquardt iterations per round (it usually stops earlier, on a relative
    cost decrease below 1e-6, as Ceres)."""
    fine_solver: Literal["ba", "adam"] = "ba"
    """'ba' (default): bundle adjustment over multi-view tracks with free 3D points, second order
    (:mod:`mast3r_sfm_dpp.sfm.align.refine`), with the point maps' depths as a prior on small images
    (:attr:`ba_depth_sigma`, :attr:`ba_depth_focal_px`); 'adam': the earlier first-order reprojection stage on
    frozen canonical depths, kept for comparison. Measured (ATE_rel, 48-camera open 'mild' rings, see
    :attr:`ba_depth_focal_px`): the bundle adjustment is better at every size measured; on a street of 128
    cameras 5 cm apart at 96x72 the Adam stage is (0.74 against 1.03 %, README: alignment)."""
    ba_rounds: int = 3
    """Bundle-adjustment rounds; between rounds the observations with a reprojection error above
    :attr:`ba_max_error_px` are dropped (the tracks re-filtered, as COLMAP's mapper does)."""
    ba_loss_scale: float = 1.5
    """Scale (px) of the bundle adjustment's Cauchy kernel on every reprojection error (the Adam stage's is
    :attr:`fine_scale`). Measured (ATE_rel, 48-camera open rings, one coarse result per row, 3.0 px -> 1.5 px):
    256x192 'mild' 0.596 -> 0.514 % (1.0 px: 0.510 %), 25 % outlier matches 0.870 -> 0.648 %, 'hard' 1.83 ->
    1.69 %; 96x72 'mild' 3.11 -> 3.07 % (median rotation error 1.62 -> 1.40 degrees); 512x384 'mild' 0.282 ->
    0.294 % (the one size where it costs a little). A looser focal prior does not help: ``ba_focal_prior`` 1e-2
    gives 0.94 % and 1e-1 1.06 % on the 256x192 'mild' ring."""
    ba_track_merge_px: float = 1.0
    """Pixels of one image that a track holds several times are merged into one observation (their
    confidence-weighted mean) when they lie within this many pixels of each other along both axes, else dropped
    (:func:`~mast3r_sfm_dpp.sfm.align.tracks.build_tracks`); 0 drops them all. Measured (ATE_rel, fine stage rerun
    on one coarse result, 0 -> 1 px, component tracks): 48-camera open rings at 256x192 'mild' 0.514 -> 0.458 %,
    'hard' 1.687 -> 1.636 %, 25 % outliers 0.648 -> 0.658 %; at 512x384 'mild' 0.294 -> 0.285 %, at 96x72 3.07 ->
    3.31 %; 128-camera streets at 96x72 0.810 -> 0.798 % and (5 cm apart) 1.457 -> 1.402 %. 2 px: streets 0.749 /
    1.393 %, but rings 0.478 / 1.824 / 0.703 %."""
    ba_tracks: TrackRule = "auto"
    """How matches become tracks (:func:`~mast3r_sfm_dpp.sfm.align.tracks.build_tracks`): 'components', the
    connected components of the match graph (union-find, as COLMAP); 'stars', one hop from a keypoint (every match
    to its endpoint with more matches), so that no track chains the pixel roundings of several matches; 'auto'
    (default): stars where the matches are precise (their median Sampson distance under the coarse cameras at most
    :attr:`ba_stars_noise_px`, :func:`~mast3r_sfm_dpp.sfm.align.refine.track_rule`), and also where most keypoints
    lie in components that hold pixels of one image more than :attr:`ba_track_merge_px` apart (dense retrieval graphs
    percolate into giant components); else components, whose dropped inconsistent pixels filter noisy matches.
    Measured (ATE_rel, fine stage rerun on one coarse result, mean of seeds 0-3, components -> stars): 48-camera
    open rings at 256x192 (window graphs) 'mild' 0.629 -> 0.542 %, 25 % outliers 0.876 -> 0.830 %, 'hard' 1.796 ->
    2.085 %; seed 0: the 16-, 128- and 1,000-camera rings 0.758 -> 0.704, 0.961 -> 0.799, 7.06 -> 6.63 %, the
    48-camera ring at 512x384 0.285 -> 0.214 % and at 96x72 3.31 -> 3.24 %, 128-camera streets at 96x72 0.798 ->
    0.646 % and (5 cm apart) 1.402 -> 1.025 %, 1,000 cameras 1.57 -> 0.404 %."""
    ba_stars_noise_px: float = 0.5
    """With ``ba_tracks='auto'``, stars where the kept matches' median Sampson distance (px) under the coarse
    cameras is at most this. Measured (seed 0): 0.36-0.37 px on the 'mild' and 25 % outlier scenes (match noise
    0.7 px; rings at 96x72, 256x192 and 512x384, streets at 96x72), 0.75 px on the 'hard' rings (1.5 px), 0.18 px on
    the clean one."""
    ba_max_error_px: float = 4.0
    """Observations whose reprojection error exceeds this (px) after a round are dropped (COLMAP: 4 px)."""
    ba_min_angle_deg: float = 1.5
    """Without a depth prior, tracks triangulated under this angle (degrees) are dropped after a round
    (COLMAP's mapper: 1.5); with one, the prior holds them."""
    ba_depth_cells: int = 0
    """> 0: the depth prior of one image weighs as much as this many independent observations in all (see
    :class:`~mast3r_sfm_dpp.sfm.align.bundle.BundleOptions`); 0: every observation counts fully. Measured on the
    48-camera 96x72 'mild' ring (seed 0, ATE_rel): no prior 7.1 %; sigma 0.02 with 48 cells 4.3 %, with 200
    cells 4.2 %; sigma 0.01 with 48 cells 4.2 %; the Adam stage 2.7 %. It helps, not yet enough."""
    ba_depth_scale: Literal["pass", "image"] = "image"
    """What the depth prior compares with: 'image' (default) the canonical (coarse-stage) depth, one free scale
    per image; 'pass': each observation's depth in its own pair's self point map, one scale per pair and pass
    (MASt3R predicts every pair at its own scale). Measured on the 16-camera open 'mild' ring at 256x192: 'pass'
    gives ATE_rel 1.00 % at sigma 0.05 and worse when tighter (2.1 % at 0.02), 'image' 0.71 % at 0.2: the
    smooth depth errors within one map, not the per-pair scales, limit the prior."""
    known_poses: Literal["none", "fixed", "prior"] = "none"
    """'fixed': images with a known pose (``ImageMeta.cam2world``) keep it, and the component is expressed in the
    user's world frame; 'prior': they start there and a Gaussian prior holds them (:attr:`pose_prior_deg`,
    :attr:`pose_prior_position`); 'none': known poses are ignored. Needs ``fine_solver='ba'``."""
    pose_prior_deg: float = 1.0
    """Std (degrees) of the rotation prior of a known pose (``known_poses='prior'``)."""
    pose_prior_position: float = 0.01
    """Std of the position prior of a known pose, as a fraction of the RMS spread of the known camera centres."""
    ba_focal_prior: float = 0.001
    """Std of the Gaussian prior on log focal around the point maps' estimate in the bundle adjustment.
    Measured on the synthetic 'mild' rings at 256x192: 0.01 lets the focal drift by 0.6 % and ATE_rel triple
    (the point-map focal is far better than what the reprojections of a narrow ring constrain). Caveat: on the
    synthetic scenes the point-map focal is nearly exact (relative error about 1e-5); on real photographs it is off
    by more, and this prior then holds it there; loosen it (or give EXIF focals) when the focal is in doubt."""
    exif_focal_sigma: float = 0.05
    """Std of the log-focal prior around an EXIF focal (``ImageMeta.focal_prior``), which replaces the point-map
    prior of that image (EXIF focals are typically within a few percent: lens rounding, crops, focus breathing)."""
    ba_pp_prior: float = 0.001
    """Std of the prior on the principal point (fraction of the image size) in the bundle adjustment, where it
    refines them (:attr:`ba_refine_pp`)."""
    ba_depth_sigma: float = 0.05
    """Relative depth error assumed for the point maps' depth prior in the bundle adjustment (one free scale
    per image, Cauchy kernel at 3 sigmas), used on components whose focal is below :attr:`ba_depth_focal_px`;
    0 disables it (plain bundle adjustment, as COLMAP, with our tracks, initialisation and focal). Measured on
    the 48-camera open 'mild' ring at 96x72, seeds 0-3 (ATE_rel): no prior 4.8-6.9 %, sigma 0.02 3.7-4.0 %, 0.03
    3.0-3.3 %, 0.05 2.2-2.8 %, 0.1 3.6-4.4 %; the Adam stage 3.1-5.1 %. 128-camera streets at 96x72 (mean of seeds
    0-3, fine stage rerun on one coarse result; no prior / 0.03 / 0.05 / 0.1): 1.136 / 0.717 / 0.579 / 0.582 %, and
    5 cm apart 1.104 / 0.977 / 0.845 / 1.058 %."""
    ba_depth_focal_px: float = 160.0
    """The depth prior applies to a component whose median focal (px, network resolution) is below this. Measured on
    the 48-camera open 'mild' ring (ATE_rel, seeds 0 / 1; focal = 0.87 x width), with the prior / without / the Adam
    stage: width 96 (83 px) 3.30 % (sigma 0.03) / 5.79 % / 3.88 % (seeds 1-3 at sigma 0.05: 2.2-2.8 % / 4.8-6.9 % /
    3.1-5.1 %); 128 (111 px) 1.64 / 1.99 %, 2.32 / - %, 2.01 / 1.85 %; 160 (139 px) 1.39 / 1.76 %, 2.35 / 1.89 %,
    1.40 / 1.91 %; 192 (166 px) 1.08 / 1.40 %, 1.29 / 1.04 %, 1.10 / 1.04 %; 256 (222 px) 1.19 %, 0.65 %, 0.93 %.
    Network images of 512 (about 440 px) and 224 (about 195 px) are above it. The length of a chain is no rule for
    it: on the 128-camera open ring at 256x192 the prior helps (four seeds, 1.099 -> 0.762 %), at 512x384 it costs
    (seed 0: 0.281 -> 0.658 %), as on the 48-camera ring at 256x192 (0.541 -> 0.793 %)."""
    fine_loss: str = "cauchy"
    """Robust kernel of the reprojection errors (px). The official rho_0.5 ('gamma-0.5') is available;
    measured on the §8.2 scenes, a Cauchy kernel (quadratic for inliers) gives better poses."""
    fine_scale: float = 3.0
    """Scale (px) of the Adam fine stage's kernel when it is 'cauchy' or 'geman-mcclure' (the bundle
    adjustment's: :attr:`ba_loss_scale`)."""
    fine_depth_weight: float = 0.0
    """Weight of the depth-consistency term in the fine objective
    (:func:`~mast3r_sfm_dpp.sfm.align.losses.depth_residuals`: the disagreement of a match's two lifts
    along the viewing ray, which reprojection errors cannot see; 1 = the Mahalanobis weight of
    ``depth_sigma`` against ``pixel_sigma``). Default 0: measured on the §8.2 'mild' arc at 512x384 it
    costs accuracy (fine ATE_rel 0.003 -> 0.012) by pulling the poses towards the depth noise; on
    small-image rings (96x72, f ~ 83 px), where a pixel is a large angle, it helps (128-camera ring
    refine ATE_rel 0.032 -> 0.027)."""
    fine_outlier_factor: float = 3.0
    """Matches whose coarse residual exceeds this many ``coarse_scale`` are left out of the fine stage."""
    fine_epipolar_factor: float = 5.0
    """> 0: the bundle adjustment also leaves out the matches whose Sampson distance to the coarse cameras'
    epipolar geometry exceeds this many times the matches' median one (the noise gauge of
    :func:`~mast3r_sfm_dpp.sfm.align.refine.match_noise_px`: about 1.8 px for 0.7 px match noise, 3.7 px for 1.5 px);
    0: off. The bundle adjustment's own filter (:attr:`ba_max_error_px`) acts only after a round and cannot see the
    wrong matches that reproject within 4 px; the Cauchy kernel still gives those the pull of a good match.
    Measured (ATE_rel, 48-camera open rings at 256x192, fine stage rerun on one coarse result, mean of seeds 0-3,
    off -> 5 -> 8): 25 % outlier matches 0.830 -> 0.791 -> 0.812 %, 'mild' 0.542 -> 0.541 -> 0.539 %, 'hard'
    1.796 -> 1.786 -> 1.791 %; off -> 5: the 16- and 128-camera 'mild' rings 0.680 -> 0.675 % and 1.094 -> 1.099 %,
    128-camera streets at 96x72 (seed 0) unchanged, 0.643 and (5 cm apart) 1.028 %. It drops about 150 of 156k
    observations on the outlier ring. Tightening the bundle adjustment's own bound instead (3 or 2.5 px, or 3x the
    median reprojection error) is no better, or worse."""
    opt_pp: bool = True
    """Optimise the principal points in the Adam fine stage (the bundle adjustment's is :attr:`ba_refine_pp`)."""
    ba_refine_pp: bool = False
    """The bundle adjustment refines the principal points too. Off by default, as in COLMAP's mapper
    (``refine_principal_point = false``): they stay at the image centre (or the given intrinsics), because the
    reprojections of a narrow field of view trade per-image principal points against the rotations. Measured
    (ATE_rel, mean of seeds 0-3, the fine stage rerun on one coarse result, refined -> held): 48-camera open rings
    at 512x384 'mild' 0.244 -> 0.208 % and 25 % outliers 0.276 -> 0.227 % (the 128-camera ring 0.336 ->
    0.264 %); at 256x192 'mild' 0.541 -> 0.505 %, 'hard' 1.786 -> 1.741 %, outliers 0.791 -> 0.762 %, the 16- and
    128-camera 'mild' rings 0.675 -> 0.663 % and 1.099 -> 1.005 %; at 96x72 unchanged (48-camera ring 2.880 ->
    2.885 %, 128-camera streets 0.579 -> 0.582 %).
    The synthetic principal point is the image centre, where the alignment starts. On photographs it is off by a
    little; refined under its prior (:attr:`ba_pp_prior`, 0.5 px at 512) it could not follow that either."""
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
        if self.fine_solver not in ("ba", "adam"):
            raise UserError(f"fine_solver must be 'ba' or 'adam', got {self.fine_solver!r}")
        check_int("ba_rounds", "bundle-adjustment rounds", self.ba_rounds, 1, 100)
        check_int("ba_depth_cells", "independent depth measurements per image", self.ba_depth_cells, 0, 10**9)
        check_finite("ba_max_error_px", "a positive reprojection error bound", self.ba_max_error_px, 1e-6, 1e6)
        check_finite("ba_track_merge_px", "a pixel distance", self.ba_track_merge_px, 0.0, 1e6)
        check_finite("ba_stars_noise_px", "a pixel distance", self.ba_stars_noise_px, 0.0, 1e6)
        check_finite("ba_min_angle_deg", "a triangulation angle", self.ba_min_angle_deg, 0.0, 90.0)
        if self.ba_depth_scale not in ("pass", "image"):
            raise UserError(f"ba_depth_scale must be 'pass' or 'image', got {self.ba_depth_scale!r}")
        if self.known_poses not in ("none", "fixed", "prior"):
            raise UserError(f"known_poses must be 'none', 'fixed' or 'prior', got {self.known_poses!r}")
        if self.known_poses != "none" and (self.fine_solver != "ba" or self.level == "coarse" or self.niter2 == 0):
            raise UserError("known poses are used by the bundle adjustment (the fine stage): set fine_solver='ba' "
                            "(--fine-solver ba) and a level other than 'coarse', or known_poses='none'")
        check_finite("pose_prior_deg", "a positive angle", self.pose_prior_deg, 1e-9, 180.0)
        check_finite("pose_prior_position", "a positive fraction", self.pose_prior_position, 1e-12, 1e3)
        for name in ("ba_focal_prior", "ba_pp_prior", "exif_focal_sigma"):
            check_finite(name, "a positive prior std", getattr(self, name), 1e-9, 10.0)
        check_finite("ba_depth_sigma", "a non-negative relative depth error", self.ba_depth_sigma, 0.0, 10.0)
        check_finite("ba_depth_focal_px", "a focal length in pixels", self.ba_depth_focal_px, 0.0, 1e9)
        for name in ("niter1", "niter2"):
            check_int(name, "optimisation iterations", getattr(self, name), 0, 10**7)
        check_int("subsample", "point-map sampling stride", self.subsample, 1, 1024)
        if self.num_threads is not None:
            check_int("num_threads", "CPU threads of the alignment", self.num_threads, 1, 10_000)
        for name in ("lr1", "lr2", "pixel_sigma", "depth_sigma"):
            check_finite(name, "a positive alignment parameter", getattr(self, name), 1e-12, 1e6)
        check_finite("epipolar_depth_sigma", "a non-negative alignment parameter", self.epipolar_depth_sigma,
                     0.0, 1e6)
        for name in ("coarse_scale", "fine_scale", "ba_loss_scale", "focal_prior", "pp_prior", "depth_prior"):
            check_finite(name, "a positive alignment parameter", getattr(self, name), 1e-12, 1e6)
        check_finite("coarse_anneal", "initial/final coarse kernel scale", self.coarse_anneal, 1.0, 1e6)
        check_finite("fine_depth_weight", "a non-negative alignment weight", self.fine_depth_weight, 0.0, 1e6)
        check_finite("fine_outlier_factor", "a positive alignment parameter", self.fine_outlier_factor, 1e-12, 1e6)
        check_finite("fine_epipolar_factor", "a non-negative multiple of the match noise", self.fine_epipolar_factor,
                     0.0, 1e6)
        if self.fine_step_px is not None:
            check_finite("fine_step_px", "initial fine step in pixels", self.fine_step_px, 1e-12, 1e6)
        check_int("weiszfeld_iters", "focal initialisation iterations", self.weiszfeld_iters, 0, 10**6)
        check_field_types(self)
        check_kernel("coarse_loss", self.coarse_loss)
        check_kernel("fine_loss", self.fine_loss)
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        resolve_device(self.device)
