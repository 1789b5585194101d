"""Parametrisation and forward model of one component (docs/method.md §4.1-§4.2, with our changes).

Per image ``i`` (``n`` images; lengths in normalised units, median canonical depth ~ 1):

* rotation ``R_i = R0_i @ exp([w_i]x)`` -- ``w_i`` (3,) starts at 0 on top of the Procrustes rotation;
* ``ref_i`` (3,): world position of the optical-axis point at distance ``z_i`` (official "dolly-zoom"
  parametrisation: when the focal grows the camera backs away so that the median-depth plane keeps its size);
* ``log s_i``: log of a depth-scale correction (0 at start); ``m_i`` (fixed) the initial median depth;
* ``log f_i``, principal point ``c_i`` as a fraction of (W, H) (shared by all images if asked);
* anchor depths ``d`` (one per ``s x s`` cell, relative to ``m_i``, 1 = median).

``z_i = s_i m_i f_i / f0_i``; camera centre ``ref_i - R_i z_i ((W/2 - cx)/f, (H/2 - cy)/f, 1)``; anchor depth
``D(a) = z_i + (d(a) - 1) s_i m_i``; a pixel ``p`` of anchor ``a`` with canonical relative depth ``o`` has depth
``D(a) (1 + (o - 1) f0_i / f_i)`` and is lifted with ``K_i`` and the pose. The root camera's rotation,
reference point and scale are frozen (the gauge), instead of the official ``1 / min_i s_i`` scale guard.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import roma
import torch

FOCAL_BOUNDS = (0.25, 10.0)
"""Focal limits during optimisation, in units of the image diagonal (official values)."""
MIN_DEPTH = 1e-3
"""Depth clip (normalised units) before perspective division."""


@dataclass
class Cameras:
    """The forward model's per-iteration state (tensors, ``n`` images, ``A`` anchors in total)."""

    rotation: torch.Tensor
    """(n, 3, 3) camera-to-world rotations."""
    center: torch.Tensor
    """(n, 3) camera centres."""
    focal: torch.Tensor
    """(n,) focal lengths (px)."""
    pp: torch.Tensor
    """(n, 2) principal points (px)."""
    focal_ratio: torch.Tensor
    """(n,) ``f0 / f`` (compensates the anchor offsets)."""
    anchor_depth: torch.Tensor
    """(A,) anchor depths."""


class SceneModel(torch.nn.Module):
    """Trainable cameras and anchor depths of one component."""

    def __init__(self, rot0: np.ndarray, center0: np.ndarray, med: np.ndarray, focal0: np.ndarray,
                 pp0: np.ndarray, sizes: np.ndarray, depth0: np.ndarray, anchor_image: np.ndarray, root: int,
                 shared_intrinsics: bool = False, dtype: torch.dtype = torch.float32, device: str = "cpu"):
        """``rot0`` (n, 3, 3), ``center0`` (n, 3), ``med`` (n,), ``focal0`` (n,), ``pp0`` (n, 2) px,
        ``sizes`` (n, 2) as (W, H), ``depth0`` (A,) relative anchor depths, ``anchor_image`` (A,)."""
        super().__init__()
        n = len(rot0)
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=dtype, device=device)  # noqa: E731
        self.n, self.root = n, root
        self.register_buffer("rot0", t(rot0))
        self.register_buffer("med", t(med))
        self.register_buffer("focal0", t(focal0))
        self.register_buffer("sizes", t(sizes))
        self.register_buffer("anchor_image", torch.as_tensor(anchor_image, dtype=torch.long, device=device))
        self.register_buffer("depth0", t(depth0))
        diag = torch.linalg.vector_norm(self.sizes, dim=-1)
        self.register_buffer("focal_min", FOCAL_BOUNDS[0] * diag)
        self.register_buffer("focal_max", FOCAL_BOUNDS[1] * diag)
        k = 1 if shared_intrinsics else n
        self.log_focal = torch.nn.Parameter(t(np.log(focal0[:k])))
        self.pp = torch.nn.Parameter(t(pp0[:k] / sizes[:k]))
        self.rotvec = torch.nn.Parameter(torch.zeros(n, 3, dtype=dtype, device=device))
        self.log_scale = torch.nn.Parameter(torch.zeros(n, dtype=dtype, device=device))
        self.depth = torch.nn.Parameter(t(depth0).clone())
        with torch.no_grad():
            axis_point = self._axis_point(self.med, self.focal0, t(pp0))
            self.ref = torch.nn.Parameter(t(center0) + torch.einsum("nij,nj->ni", self.rot0, axis_point))
        self.register_buffer("log_focal0", self.log_focal.detach().clone())
        self.register_buffer("pp_init", self.pp.detach().clone())

    def _axis_point(self, z: torch.Tensor, focal: torch.Tensor, pp: torch.Tensor) -> torch.Tensor:
        """(n, 3) camera-frame point at depth ``z`` that projects to the image centre."""
        xy = (self.sizes / 2 - pp) / focal[:, None]
        return z[:, None] * torch.cat([xy, torch.ones_like(xy[:, :1])], -1)

    def forward(self) -> Cameras:
        focal = torch.minimum(torch.maximum(self.log_focal.exp().expand(self.n), self.focal_min), self.focal_max)
        pp = self.pp.expand(self.n, 2) * self.sizes
        rot = self.rot0 @ roma.rotvec_to_rotmat(self.rotvec)
        depth_scale = self.log_scale.exp() * self.med
        z = depth_scale * focal / self.focal0
        center = self.ref - torch.einsum("nij,nj->ni", rot, self._axis_point(z, focal, pp))
        img = self.anchor_image
        anchor_depth = z[img] + (self.depth - 1.0) * depth_scale[img]
        return Cameras(rotation=rot, center=center, focal=focal, pp=pp, focal_ratio=self.focal0 / focal,
                       anchor_depth=anchor_depth)

    def freeze_gauge(self) -> None:
        """Zero the gradients of the root's rotation, reference point and scale (call after backward)."""
        for p in (self.rotvec, self.ref, self.log_scale):
            if p.grad is not None:
                p.grad[self.root] = 0.0

    def stage_parameters(self, intrinsics: bool, pp: bool, depth: bool) -> list[torch.nn.Parameter]:
        """Trainable tensors of a stage: poses and scales always, then the optional groups."""
        params = [self.rotvec, self.ref, self.log_scale]
        params += [self.log_focal] if intrinsics else []
        params += [self.pp] if intrinsics and pp else []
        params += [self.depth] if depth else []
        return params


def pixel_depth(cams: Cameras, img: torch.Tensor, anchor: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """(M,) depth of pixels of images ``img`` (M,) from their anchors and canonical relative depths (M,)."""
    return cams.anchor_depth[anchor] * (1.0 + (offset - 1.0) * cams.focal_ratio[img])


def camera_points(cams: Cameras, img: torch.Tensor, anchor: torch.Tensor, offset: torch.Tensor,
                  uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points (M, 3) and depths (M,) of pixels ``uv`` (M, 2) of images ``img`` (M,) with
    anchors and offsets (M,)."""
    depth = pixel_depth(cams, img, anchor, offset)
    xy = (uv - cams.pp[img]) / cams.focal[img, None]
    return depth[:, None] * torch.cat([xy, torch.ones_like(depth)[:, None]], -1), depth


def lift(cams: Cameras, img: torch.Tensor, anchor: torch.Tensor, offset: torch.Tensor, uv: torch.Tensor
         ) -> torch.Tensor:
    """(M, 3) world points of pixels (see :func:`camera_points`)."""
    cam, _ = camera_points(cams, img, anchor, offset, uv)
    return torch.einsum("mij,mj->mi", cams.rotation[img], cam) + cams.center[img]


def relative_poses(cams: Cameras, pairs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R (P, 3, 3), t (P, 3))`` mapping camera ``b`` coordinates into camera ``a`` ones,
    ``X_a = R X_b + t``, for ``pairs`` (P, 2) of image indices ``(a, b)``.

    Losses transform points pair-wise with these instead of going through world coordinates: one
    per-match 3x3 product per direction instead of two.
    """
    ra, rb = cams.rotation[pairs[:, 0]], cams.rotation[pairs[:, 1]]
    rot = ra.transpose(1, 2) @ rb
    return rot, torch.einsum("pji,pj->pi", ra, cams.center[pairs[:, 1]] - cams.center[pairs[:, 0]])


def to_pixels(cams: Cameras, img: torch.Tensor, cam: torch.Tensor, direction: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Pixels (M, 2) of camera-frame points ``cam`` (M, 3) of images ``img`` (M,), depth clipped at
    :data:`MIN_DEPTH`; and the image-plane derivative (M, 2) of moving each point along ``direction``
    (M, 3, camera frame) -- for a point lifted from another camera along that camera's ray, the local
    direction of the epipolar line (``None`` without a direction)."""
    z = cam[:, 2:3].clamp_min(MIN_DEPTH)
    f = cams.focal[img, None]
    uv = f * cam[:, :2] / z + cams.pp[img]
    if direction is None:
        return uv, None
    return uv, f * (direction[:, :2] * z - cam[:, :2] * direction[:, 2:3]) / z**2
