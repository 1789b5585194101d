"""Robust kernels and the two match losses (coarse 3D, fine 2D), vectorised over flat match tensors."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mast3r_sfm_dpp.sfm.align.matches import MatchSet
from mast3r_sfm_dpp.sfm.align.model import (
    MIN_DEPTH,
    Cameras,
    SceneModel,
    camera_points,
    relative_poses,
    to_pixels,
)


def gamma_loss(r: torch.Tensor, gamma: float) -> torch.Tensor:
    """The official "gamma loss" ``(r + r0)^g - r0^g`` with ``r0 = (1/g)^(1/(g-1))`` (slope 1 at 0);
    ``g = 1`` is plain L1."""
    if gamma == 1.0:
        return r
    r0 = (1.0 / gamma) ** (1.0 / (gamma - 1.0))
    return (r + r0) ** gamma - r0**gamma


def robust(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """Robust kernel of non-negative residuals ``r`` with scale ``c``.

    * ``cauchy``: ``c^2/2 log(1 + (r/c)^2)`` -- ``r^2/2`` near 0, influence decays as ``c^2/r``;
    * ``geman-mcclure``: ``(r^2/2) / (1 + (r/c)^2)`` -- redescending faster, influence ``~c^4/r^3``;
    * ``l1``: ``r``; ``gamma-<g>``: :func:`gamma_loss` (scale not used).
    """
    if kind == "cauchy":
        return 0.5 * scale**2 * torch.log1p((r / scale) ** 2)
    if kind == "geman-mcclure":
        return 0.5 * r**2 / (1.0 + (r / scale) ** 2)
    if kind == "l1":
        return r
    if kind.startswith("gamma-"):
        return gamma_loss(r, float(kind[len("gamma-"):]))
    raise ValueError(f"unknown robust kernel {kind!r} (cauchy, geman-mcclure, l1, gamma-<g>)")


@dataclass
class _PairFrames:
    """The two lifts of every match (M, 3) in camera a's frame, and a's also in b's frame."""

    a_in_a: torch.Tensor
    b_in_a: torch.Tensor
    ray_b_in_a: torch.Tensor
    """b's viewing ray (camera b -> its lift) expressed in a's frame."""
    a_in_b: torch.Tensor | None
    ray_a_in_b: torch.Tensor | None
    depth_a: torch.Tensor
    """(M,) depth of a's lift in camera a."""
    depth_b: torch.Tensor


def _frames(cams: Cameras, m: MatchSet, both: bool) -> _PairFrames:
    """Lifts of both sides of every match, moved pair-wise into the other camera (``a_in_b`` only if ``both``)."""
    ca, da = camera_points(cams, m.img_a, m.anchor_a, m.offset_a, m.uv_a)
    cb, db = camera_points(cams, m.img_b, m.anchor_b, m.offset_b, m.uv_b)
    rot, t = relative_poses(cams, m.pair_images)
    rot, t = rot[m.pair], t[m.pair]
    ray_b = torch.einsum("mij,mj->mi", rot, cb)
    ray_a = torch.einsum("mji,mj->mi", rot, ca) if both else None
    a_in_b = ray_a - torch.einsum("mji,mj->mi", rot, t) if both else None
    return _PairFrames(ca, ray_b + t, ray_b, a_in_b, ray_a, da, db)


def ray_weight(focal: torch.Tensor, pixel_sigma: float, depth_sigma: float) -> torch.Tensor:
    """Weight of an error along a viewing ray relative to one across it: the ratio of the angular error
    of a point map (``pixel_sigma / focal``) to its relative depth error, at most 1 (``depth_sigma = 0``
    gives 1: isotropic)."""
    return (pixel_sigma / (focal.detach() * depth_sigma)).clamp(max=1.0)


def _discount(err: torch.Tensor, direction: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``err`` (M, D) with its component along the unit ``direction`` (M, D) multiplied by ``weight`` (M,)."""
    return err - ((1.0 - weight) * (err * direction).sum(-1))[:, None] * direction


def coarse_residuals(cams: Cameras, m: MatchSet, pixel_sigma: float, depth_sigma: float) -> torch.Tensor:
    """(M,) 3D distance between the two lifts of every match, divided by their mean current depth.

    The component of the difference along the mean viewing ray of the two lifts is multiplied by
    :func:`ray_weight`: point maps are far less accurate in depth than in direction, so this is close to
    the Mahalanobis distance of their errors. Dividing by the *current* depths keeps every residual
    invariant to scaling the cameras' depths: a plain 3D distance can always be lowered by shrinking the
    non-fixed cameras, which biases the optimum towards a smaller scene when matches are noisy.
    """
    f = _frames(cams, m, both=False)
    ray = torch.nn.functional.normalize(f.a_in_a, dim=-1) + torch.nn.functional.normalize(f.ray_b_in_a, dim=-1)
    weight = ray_weight((cams.focal[m.img_a] + cams.focal[m.img_b]) / 2, pixel_sigma, depth_sigma)
    diff = _discount(f.a_in_a - f.b_in_a, torch.nn.functional.normalize(ray, dim=-1), weight)
    return 2.0 * torch.linalg.vector_norm(diff, dim=-1) / (f.depth_a + f.depth_b).clamp_min(MIN_DEPTH)


def coarse_loss(cams: Cameras, m: MatchSet, kind: str, scale: float, pixel_sigma: float,
                depth_sigma: float) -> torch.Tensor:
    """Confidence-weighted mean of the robust 3D matching residuals."""
    r = coarse_residuals(cams, m, pixel_sigma, depth_sigma)
    return (m.conf * robust(r, kind, scale)).sum() / m.conf.sum()


def parallax_weight(epipolar: torch.Tensor, pixel_sigma: float, depth_sigma: float) -> torch.Tensor:
    """(M,) weight of a reprojection error's component along the epipolar line: ``pixel_sigma /
    sqrt(pixel_sigma^2 + (|epipolar| depth_sigma)^2)``, the Mahalanobis weight of a match error of
    ``pixel_sigma`` plus the shift ``|epipolar| depth_sigma`` that a relative depth error of the lifted
    point produces (``epipolar``: the image-plane derivative (M, 2) of scaling the lift's depth, i.e. the
    pair's parallax at that point, px per unit relative depth). ``depth_sigma = 0`` gives 1 (isotropic)."""
    shift = torch.linalg.vector_norm(epipolar.detach(), dim=-1) * depth_sigma
    return pixel_sigma / torch.sqrt(pixel_sigma**2 + shift**2)


def reprojection_residuals(cams: Cameras, m: MatchSet, pixel_sigma: float, depth_sigma: float
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(M,) pixel errors: b's lift reprojected into a against ``uv_a``, and a's into b against ``uv_b``.

    The error component along the epipolar line -- where a depth error of the lifted point moves its
    projection -- is multiplied by :func:`parallax_weight` of the match's actual parallax, with
    ``depth_sigma`` the relative depth error assumed there (:attr:`AlignConfig.epipolar_depth_sigma`).
    """
    f = _frames(cams, m, both=True)
    out = []
    for img, uv, pts, along in ((m.img_a, m.uv_a, f.b_in_a, f.ray_b_in_a), (m.img_b, m.uv_b, f.a_in_b, f.ray_a_in_b)):
        proj, epipolar = to_pixels(cams, img, pts, along)
        err = _discount(proj - uv, torch.nn.functional.normalize(epipolar, dim=-1),
                        parallax_weight(epipolar, pixel_sigma, depth_sigma))
        out.append(torch.linalg.vector_norm(err, dim=-1))
    return out[0], out[1]


def depth_residuals(cams: Cameras, m: MatchSet, pixel_sigma: float, depth_sigma: float) -> torch.Tensor:
    """(M,) disagreement of the two lifts of every match along their mean viewing ray, relative to their
    mean depth, in pixel-equivalent units: ``(delta / depth) / depth_sigma * pixel_sigma``.

    This is the component of :func:`coarse_residuals` that a reprojection error cannot see (a depth
    error moves a point along its own ray): the information on each camera's depth scale and on the
    translation along the viewing direction that the point maps carry. Scaled this way, a depth
    discrepancy of ``depth_sigma`` weighs like a reprojection error of ``pixel_sigma``.
    """
    f = _frames(cams, m, both=False)
    ray = torch.nn.functional.normalize(
        torch.nn.functional.normalize(f.a_in_a, dim=-1) + torch.nn.functional.normalize(f.ray_b_in_a, dim=-1), dim=-1)
    along = ((f.a_in_a - f.b_in_a) * ray).sum(-1).abs()
    return 2.0 * along / (f.depth_a + f.depth_b).clamp_min(MIN_DEPTH) * (pixel_sigma / max(depth_sigma, 1e-12))


def fine_loss(cams: Cameras, m: MatchSet, kind: str, scale: float, pixel_sigma: float,
              depth_sigma: float, epipolar_sigma: float, depth_weight: float = 0.0) -> torch.Tensor:
    """Confidence-weighted mean of the robust kernel of both reprojection errors of every match (px;
    epipolar components weighted with ``epipolar_sigma``), plus ``depth_weight`` times that of the
    :func:`depth_residuals` (same kernel, same units, with ``depth_sigma``)."""
    ea, eb = reprojection_residuals(cams, m, pixel_sigma, epipolar_sigma)
    loss = (m.conf * (robust(ea, kind, scale) + robust(eb, kind, scale))).sum() / (2 * m.conf.sum())
    if depth_weight > 0 and depth_sigma > 0:
        ed = depth_residuals(cams, m, pixel_sigma, depth_sigma)
        loss = loss + depth_weight * (m.conf * robust(ed, kind, scale)).sum() / m.conf.sum()
    return loss


def prior_loss(model: SceneModel, focal_sigma: float, pp_sigma: float, depth_sigma: float | None) -> torch.Tensor:
    """Gaussian priors of the fine stage: log focals and principal points around their initial values,
    and (when ``depth_sigma`` is given) relative anchor depths around the canonical ones; each term is a
    mean over its parameters, so one sigma deviation costs about one unit of the data term."""
    loss = (((model.log_focal - model.log_focal0) / focal_sigma) ** 2).mean()
    loss = loss + (((model.pp - model.pp_init) / pp_sigma) ** 2).sum(-1).mean()
    if depth_sigma is not None:
        loss = loss + (((model.depth - model.depth0) / (model.depth0 * depth_sigma)) ** 2).mean()
    return loss
