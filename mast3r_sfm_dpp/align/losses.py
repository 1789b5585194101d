"""Robust kernels and the two match losses (coarse 3D, fine 2D), vectorised over flat match tensors."""
from __future__ import annotations

import torch

from mast3r_sfm_dpp.align.matches import MatchSet
from mast3r_sfm_dpp.align.model import MIN_DEPTH, Cameras, SceneModel, lift, project, project_along


def gamma_loss(r: torch.Tensor, gamma: float) -> torch.Tensor:
    """The official "gamma loss" ``(r + r0)^g - r0^g`` with ``r0 = (1/g)^(1/(g-1))`` (slope 1 at 0);
    ``g = 1`` is plain L1."""
    if gamma == 1.0:
        return r
    r0 = (1.0 / gamma) ** (1.0 / (gamma - 1.0))
    return (r + r0) ** gamma - r0**gamma


def robust(r: torch.Tensor, kind: str, scale: float) -> torch.Tensor:
    """Robust kernel of non-negative residuals ``r``, all with ``rho(r) ~ r^2 / 2`` near 0 for scale 1.

    * ``cauchy``: ``c^2/2 log(1 + (r/c)^2)`` -- influence decays as ``1/r``;
    * ``geman-mcclure``: ``(r^2/2) / (1 + (r/c)^2)`` -- redescending faster, influence ``~1/r^3``;
    * ``l1``: ``r``; ``gamma-<g>``: :func:`gamma_loss` (scale ignored).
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


def _lifts(cams: Cameras, m: MatchSet) -> tuple[torch.Tensor, ...]:
    """World points and depths of both sides of every match."""
    xa, da = lift(cams, m.img_a, m.anchor_a, m.offset_a, m.uv_a)
    xb, db = lift(cams, m.img_b, m.anchor_b, m.offset_b, m.uv_b)
    return xa, xb, da, db


def coarse_residuals(cams: Cameras, m: MatchSet, ray_weight: float = 1.0) -> torch.Tensor:
    """(M,) 3D distance between the two lifts of every match, divided by their mean current depth.

    The component of the difference along the mean viewing ray of the two lifts is multiplied by
    ``ray_weight``: point maps are far less accurate in depth than in direction, so this is closer to
    the Mahalanobis distance of the actual error. Dividing by the *current* depths keeps every residual
    invariant to scaling the cameras' depths: a plain 3D distance can always be lowered by shrinking the
    non-fixed cameras, which biases the optimum towards a smaller scene when matches are noisy.
    """
    xa, xb, da, db = _lifts(cams, m)
    diff = xa - xb
    if ray_weight != 1.0:
        ray = torch.nn.functional.normalize(xa - cams.center[m.img_a], dim=-1) + \
            torch.nn.functional.normalize(xb - cams.center[m.img_b], dim=-1)
        ray = torch.nn.functional.normalize(ray, dim=-1)
        diff = diff - (1.0 - ray_weight) * (diff * ray).sum(-1, keepdim=True) * ray
    return 2.0 * torch.linalg.vector_norm(diff, dim=-1) / (da + db).clamp_min(MIN_DEPTH)


def coarse_loss(cams: Cameras, m: MatchSet, kind: str, scale: float, ray_weight: float = 1.0) -> torch.Tensor:
    """Confidence-weighted mean of the robust 3D matching residuals."""
    return (m.conf * robust(coarse_residuals(cams, m, ray_weight), kind, scale)).sum() / m.conf.sum()


def reprojection_residuals(cams: Cameras, m: MatchSet, ray_weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(M,) pixel errors: b's lift reprojected into a against ``uv_a``, and a's into b against ``uv_b``.

    The error component along the epipolar line -- where an error of the lifted point's depth moves its
    projection -- is multiplied by ``ray_weight`` (the 2D counterpart of :func:`coarse_residuals`).
    """
    xa, xb, _, _ = _lifts(cams, m)
    out = []
    for img, uv, pts, other in ((m.img_a, m.uv_a, xb, m.img_b), (m.img_b, m.uv_b, xa, m.img_a)):
        proj, along = project_along(cams, img, pts, None if ray_weight == 1.0 else pts - cams.center[other])
        err = proj - uv
        if along is not None:
            along = torch.nn.functional.normalize(along, dim=-1)
            err = err - (1.0 - ray_weight) * (err * along).sum(-1, keepdim=True) * along
        out.append(torch.linalg.vector_norm(err, dim=-1))
    return out[0], out[1]


def fine_loss(cams: Cameras, m: MatchSet, kind: str, scale: float, ray_weight: float = 1.0) -> torch.Tensor:
    """Confidence-weighted mean of the robust kernel of both reprojection errors of every match (px)."""
    ea, eb = reprojection_residuals(cams, m, ray_weight)
    return (m.conf * (robust(ea, kind, scale) + robust(eb, kind, scale))).sum() / (2 * m.conf.sum())


def consistency_loss(cams: Cameras, m: MatchSet, ray_weight: float, kind: str, scale: float) -> torch.Tensor:
    """The coarse 3D residuals in pixel-equivalent units (relative residual x focal) under a robust kernel:
    the fine stage keeps them as a prior, because the 2D reprojection error alone does not see depth
    disagreements along the rays, and lets the depth / baseline ratio drift."""
    r = coarse_residuals(cams, m, ray_weight) * (cams.focal[m.img_a] + cams.focal[m.img_b]) / 2
    return (m.conf * robust(r, kind, scale)).sum() / m.conf.sum()


def prior_loss(model: SceneModel, focal_sigma: float, pp_sigma: float, depth_sigma: float | None) -> torch.Tensor:
    """Gaussian priors of the fine stage: log focals and principal points around their initial values,
    and (when ``depth_sigma`` is given) relative anchor depths around the canonical ones; each term is a
    mean over its parameters, so one sigma deviation costs about one unit of the data term."""
    loss = (((model.log_focal - model.log_focal0) / focal_sigma) ** 2).mean()
    loss = loss + (((model.pp - model.pp_init) / pp_sigma) ** 2).sum(-1).mean()
    if depth_sigma is not None:
        loss = loss + (((model.depth - model.depth0) / (model.depth0 * depth_sigma)) ** 2).mean()
    return loss
