"""The fine stage: tracks from the kept matches, then rounds of bundle adjustment from the coarse stage's cameras.

1. Matches whose coarse 3D residual is an outlier are left out (:attr:`AlignConfig.fine_outlier_factor`), and so
   are those far off the coarse cameras' epipolar lines for their noise (:attr:`AlignConfig.fine_epipolar_factor`
   times :func:`match_noise_px`).
2. Multi-view tracks (:func:`~mast3r_sfm_dpp.sfm.align.tracks.build_tracks`, :attr:`AlignConfig.ba_tracks`: by
   default stars where the matches are precise under the coarse cameras, :func:`track_rule`);
   each point starts at the mean of its observations' lifts through the coarse cameras and depths (so
   low-parallax tracks start where the point maps put them, not at an ill-conditioned triangulation).
3. :attr:`AlignConfig.ba_rounds` rounds of :func:`~mast3r_sfm_dpp.sfm.align.bundle.adjust`; between rounds the
   observations with a reprojection error above :attr:`AlignConfig.ba_max_error_px` or behind their camera are
   dropped, and without a depth prior also the tracks triangulated under :attr:`AlignConfig.ba_min_angle_deg`
   (COLMAP's mapper filters likewise between its bundle adjustments).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from mast3r_sfm_dpp.core.geometry import intrinsics_matrix, sampson_errors
from mast3r_sfm_dpp.core.types import GREY, SparsePoints
from mast3r_sfm_dpp.sfm.align import losses
from mast3r_sfm_dpp.sfm.align.bundle import BundleOptions, BundleState, adjust, group_scales
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.known_poses import given_poses, known_images, pose_prior, to_user_frame
from mast3r_sfm_dpp.sfm.align.matches import MatchSet
from mast3r_sfm_dpp.sfm.align.model import Cameras, lift, pixel_depth
from mast3r_sfm_dpp.sfm.align.problem import Problem
from mast3r_sfm_dpp.sfm.align.schur import sum_by
from mast3r_sfm_dpp.sfm.align.tracks import TrackRule, Tracks, build_tracks, triangulation_angle

log = logging.getLogger(__name__)


@dataclass
class Refined:
    """Cameras (normalised units) and points of the fine stage."""

    rotation: np.ndarray
    """(n, 3, 3) camera-to-world."""
    center: np.ndarray
    """(n, 3)."""
    focal: np.ndarray
    """(n,)."""
    pp: np.ndarray
    """(n, 2)."""
    depth_scale: np.ndarray
    """(n,) factor from the coarse stage's depths to the refined scene's, per image."""
    tracks: Tracks
    points: np.ndarray
    """(T, 3) world points of the tracks."""
    unit: float | None = None
    """Length of one unit of this result in the input's units (``None``: the problem's normalised unit); 1 when
    known poses put it in the user's frame."""


def depth_prior_sigma(cfg: AlignConfig, focal: np.ndarray) -> float:
    """The point-map depth prior's sigma for a component of these focals (px): :attr:`AlignConfig.ba_depth_sigma`
    when their median is below :attr:`AlignConfig.ba_depth_focal_px`, else 0 (no prior). A pixel is an angle of
    ``1 / focal``: on small images triangulation fixes a point's depth far worse than the point maps do, on large
    ones the point maps' smooth depth errors would bias the cameras more than they add."""
    return cfg.ba_depth_sigma if float(np.median(focal)) < cfg.ba_depth_focal_px else 0.0


def _options(cfg: AlignConfig, root: int, focal: np.ndarray) -> BundleOptions:
    intrinsics = "fixed" if cfg.known_intrinsics else "shared" if cfg.shared_intrinsics else "per_image"
    return BundleOptions(pixel_sigma=cfg.pixel_sigma, loss_scale=cfg.ba_loss_scale,
                         depth_sigma=depth_prior_sigma(cfg, focal),
                         depth_cells=cfg.ba_depth_cells,
                         focal_sigma=cfg.ba_focal_prior, pp_sigma=cfg.ba_pp_prior, intrinsics=intrinsics,
                         optimize_pp=cfg.ba_refine_pp, max_iterations=cfg.niter2, root=root)


@dataclass
class _Sides:
    """Per match side (2M, side a of every match then side b; indexed by :attr:`Tracks.source`)."""

    log_depth: np.ndarray
    """Log coarse-stage depth."""
    world: np.ndarray
    """(2M, 3) lift through the coarse cameras."""
    log_own: np.ndarray
    """Log depth in the pair's own self point map."""
    group: np.ndarray
    """Index of that point map: ``2 pair`` (side a) or ``2 pair + 1``."""


EPIPOLAR_SAMPLE = 100_000
"""Matches whose epipolar distances give :func:`match_noise_px` (an even stride over all of them)."""
EPIPOLAR_BLOCK = 100_000
"""Matches whose per-match 3x3 matrices :func:`epipolar_errors` builds at once (bounded memory at 1,000 cameras)."""


def epipolar_errors(cams: Cameras, matches: MatchSet) -> np.ndarray:
    """(M,) Sampson distance (px) of every match to the epipolar geometry of its two cameras (in blocks of
    :data:`EPIPOLAR_BLOCK` matches, so that the per-match matrices stay small)."""
    rot, center = cams.rotation.double().cpu().numpy(), cams.center.double().cpu().numpy()
    focal, pp = cams.focal.double().cpu().numpy(), cams.pp.double().cpu().numpy()
    K = np.stack([intrinsics_matrix(f, cx, cy) for f, (cx, cy) in zip(focal, pp)])
    a, b = matches.img_a.cpu().numpy(), matches.img_b.cpu().numpy()
    uv_a, uv_b = matches.uv_a.double().cpu().numpy(), matches.uv_b.double().cpu().numpy()
    out = np.zeros(len(a))
    for s in range(0, len(a), EPIPOLAR_BLOCK):
        i, j, k = a[s:s + EPIPOLAR_BLOCK], b[s:s + EPIPOLAR_BLOCK], slice(s, s + EPIPOLAR_BLOCK)
        out[k] = sampson_errors(rot[i], center[i], K[i], rot[j], center[j], K[j], uv_a[k], uv_b[k])
    return out


def match_noise_px(cams: Cameras, matches: MatchSet, errors: np.ndarray | None = None) -> float:
    """The median Sampson distance (px) of ``matches`` under ``cams``: the matches' pixel noise across the epipolar
    lines, plus what the cameras' own error adds (at most :data:`EPIPOLAR_SAMPLE` matches, evenly strided).
    ``errors`` (M,): the :func:`epipolar_errors` of all ``matches`` where they are already computed."""
    if len(matches) == 0:
        return 0.0
    stride = -(-len(matches) // EPIPOLAR_SAMPLE)
    if errors is None:
        return float(np.median(epipolar_errors(cams, matches.select(torch.arange(0, len(matches), stride)))))
    return float(np.median(errors[::stride]))


NOISE_FLOOR_PX = 0.1
"""The least noise :func:`near_epipolar` assumes (integer-pixel matches alone measure about 0.17 px), so that a
gauge near zero (a handful of matches the coarse stage fits exactly) does not drop good matches."""


def near_epipolar(errors: np.ndarray, noise_px: float, factor: float) -> np.ndarray:
    """(M,) whether each match's Sampson distance ``errors`` (M,, :func:`epipolar_errors`) is within ``factor`` times
    ``noise_px`` (the gauge, :func:`match_noise_px`; at least :data:`NOISE_FLOOR_PX`)."""
    return errors <= factor * max(noise_px, NOISE_FLOOR_PX)


def track_rule(cfg: AlignConfig, noise_px: float) -> TrackRule:
    """The rule :func:`~mast3r_sfm_dpp.sfm.align.tracks.build_tracks` gets: :attr:`AlignConfig.ba_tracks`, with
    'auto' made 'stars' where the matches are precise (``noise_px`` <= :attr:`AlignConfig.ba_stars_noise_px`)."""
    return "stars" if cfg.ba_tracks == "auto" and noise_px <= cfg.ba_stars_noise_px else cfg.ba_tracks


def _observation_data(cams: Cameras, prob: Problem, m: MatchSet, cfg: AlignConfig, rule: TrackRule
                      ) -> tuple[Tracks, _Sides]:
    """Tracks of the kept matches ``m`` (by ``rule``) and the per-side data."""
    img = torch.cat([m.img_a, m.img_b])
    anchor, offset, uv = torch.cat([m.anchor_a, m.anchor_b]), torch.cat([m.offset_a, m.offset_b]), \
        torch.cat([m.uv_a, m.uv_b])
    depth = pixel_depth(cams, img, anchor, offset).double().cpu().numpy()
    world = lift(cams, img, anchor, offset, uv).double().cpu().numpy()
    tracks = build_tracks(m.img_a.cpu().numpy(), m.uv_a.cpu().numpy(), m.img_b.cpu().numpy(), m.uv_b.cpu().numpy(),
                          m.conf.double().cpu().numpy(), prob.sizes, cfg.ba_track_merge_px, rule)
    pair = m.pair.cpu().numpy().astype(np.int64)
    own = torch.cat([m.own_a, m.own_b]).double().cpu().numpy()
    sides = _Sides(log_depth=np.log(np.clip(depth, 1e-9, None)), world=world,
                   log_own=np.log(np.clip(own, 1e-9, None)), group=np.concatenate([2 * pair, 2 * pair + 1]))
    return tracks, sides


def _mean_by_track(tracks: Tracks, values: np.ndarray) -> np.ndarray:
    return sum_by(tracks.track, values, tracks.num_tracks) / tracks.lengths[:, None]


def refine(prob: Problem, cfg: AlignConfig) -> tuple[Refined, dict]:
    """Run the fine stage on ``prob``'s model (at its coarse optimum); returns the result and its statistics."""
    t0 = time.perf_counter()
    with torch.no_grad():
        cams = prob.model()
        r = losses.coarse_residuals(cams, prob.matches, cfg.pixel_sigma, cfg.depth_sigma)
    inliers = r <= cfg.fine_outlier_factor * cfg.coarse_scale
    kept = prob.matches.select(inliers)
    errors = epipolar_errors(cams, kept) if cfg.fine_epipolar_factor > 0 else None  # the filter needs them all
    noise = match_noise_px(cams, kept, errors)
    stats = {"fine_inliers": int(inliers.sum()), "fine_matches": len(inliers), "match_noise_px": noise}
    if errors is not None:
        near = near_epipolar(errors, noise, cfg.fine_epipolar_factor)
        kept = kept.select(torch.from_numpy(near))
        stats["epipolar_dropped"] = int((~near).sum())
    rule = track_rule(cfg, noise)
    tracks, sides = _observation_data(cams, prob, kept, cfg, rule)
    stats.update(ba_tracks=rule, tracks=tracks.num_tracks, observations=len(tracks))
    c2w = cams.rotation.double().cpu().numpy()
    centers = cams.center.double().cpu().numpy()
    rot = c2w.transpose(0, 2, 1)
    state = BundleState(rotation=rot, translation=-np.einsum("nij,nj->ni", rot, centers),
                        log_scale=np.zeros(len(rot)), log_focal=np.log(cams.focal.double().cpu().numpy()),
                        pp=cams.pp.double().cpu().numpy(), points=_mean_by_track(tracks, sides.world[tracks.source]))
    opt = _options(cfg, prob.model.root, np.exp(state.log_focal))
    stats["ba_depth_sigma"] = opt.depth_sigma
    exif = np.array([np.nan if m.focal_prior is None else m.focal_prior for m in prob.metas], np.float64)
    if np.isfinite(exif).any():
        opt = replace(opt, focal_prior=(np.where(np.isfinite(exif), np.log(np.where(np.isfinite(exif), exif, 1.0)),
                                                 state.log_focal),
                                        np.where(np.isfinite(exif), cfg.exif_focal_sigma, cfg.ba_focal_prior)))
    known = known_images(prob.metas, cfg)
    if len(known):
        state = to_user_frame(state, prob.metas, known, prob.unit)
        if cfg.known_poses == "fixed":
            state.rotation[known], state.translation[known] = given_poses(prob.metas, known)
            opt = replace(opt, fixed=tuple(int(i) for i in known))
        else:
            opt = replace(opt, pose_prior=pose_prior(prob.metas, known, cfg))
    iterations, history = 0, []
    for rnd in range(cfg.ba_rounds):
        if cfg.ba_depth_scale == "pass":
            state, report = adjust(state, tracks, sides.log_own[tracks.source], prob.sizes, opt,
                                   sides.group[tracks.source])
        else:
            state, report = adjust(state, tracks, sides.log_depth[tracks.source], prob.sizes, opt)
        iterations += report.iterations
        history += report.history
        err, z = state.reprojection_errors(tracks)
        keep = (err <= cfg.ba_max_error_px) & (z > 0)
        if opt.depth_sigma <= 0:
            angle = triangulation_angle(tracks, state.points, state.centers)
            keep &= angle[tracks.track] >= cfg.ba_min_angle_deg
        log.info("bundle adjustment round %d: %d iterations in %.1f s, cost %.6g -> %.6g, %d tracks, %d "
                 "observations, median error %.3g px, %d observations dropped", rnd + 1, report.iterations,
                 report.seconds, report.cost_start, report.cost_end, tracks.num_tracks, len(tracks),
                 float(np.median(err)), int((~keep).sum()))
        if keep.all() and rnd > 0:
            break
        tracks, survivors = tracks.select(keep)
        state.points = state.points[survivors]
    err, _ = state.reprojection_errors(tracks)
    if opt.depth_sigma > 0 and cfg.ba_depth_scale == "image":
        depth_scale = np.exp(state.log_scale)
    else:
        # per image, the median ratio of refined to coarse depths (one sort, not a pass per image)
        depth_scale = np.exp(group_scales(state, tracks, sides.log_depth[tracks.source], tracks.image, len(rot)))
    stats.update(fine_iters=iterations, fine_seconds=time.perf_counter() - t0, fine_cost_history=history,
                 fine_objective_start=history[0], fine_objective_end=report.cost_end,
                 tracks_final=tracks.num_tracks, observations_final=len(tracks),
                 mean_track_length=float(len(tracks) / max(tracks.num_tracks, 1)),
                 reprojection_error_px_median=float(np.median(err)) if len(err) else None,
                 reprojection_error_px_mean=float(np.mean(err)) if len(err) else None)
    c2w = state.rotation.transpose(0, 2, 1)
    return Refined(rotation=c2w, center=state.centers, focal=np.exp(state.log_focal), pp=state.pp,
                   depth_scale=depth_scale, tracks=tracks, points=state.points,
                   unit=1.0 if len(known) else None), stats


def sparse_from_tracks(refined: Refined, colors: list[np.ndarray | None], unit: float) -> SparsePoints:
    """The refined tracks as sparse points (in the input's units) with their observations."""
    t = refined.tracks
    rgb = np.full((t.num_tracks, 3), GREY, np.uint8)
    first = t.starts[:-1]
    for i, col in enumerate(colors):
        sel = first[t.image[first] == i]
        if col is not None and len(sel):
            px = np.rint(t.uv[sel]).astype(np.int64)
            rgb[t.track[sel]] = col[px[:, 1], px[:, 0]]
    obs = [(int(i), float(x), float(y)) for i, (x, y) in zip(t.image, t.uv)]
    bounds = t.starts
    observations = [obs[bounds[k]:bounds[k + 1]] for k in range(t.num_tracks)]
    scale = unit if refined.unit is None else refined.unit
    return SparsePoints(xyz=(refined.points * scale).astype(np.float32), rgb=rgb, observations=observations)
