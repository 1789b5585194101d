"""Dense clean-up across views (docs/method.md §5.2; the MASt3R demo's ``clean_depth``, on by default).

A dense point of image i that another image j of the same component sees *through* is a floater: j's
depth map puts a surface behind the point, so the space where the point sits is empty as far as j can
tell. For every ordered pair (i, j) each valid point of i is projected into j; it is marked
inconsistent when it lands inside j (between its border pixel centres: ``0 <= u <= W - 1``,
``0 <= v <= H - 1``), at positive depth, **clearly in front** of j's surface, i.e.
``z_j < (1 - tolerance) * D_j``, and is less confident than j's pixel there. Its confidence is then
set to 0, so the confidence filter of ``points.ply`` drops it. A point *behind* j's surface
(occluded in j) is no evidence of anything and is kept.

Two deliberate differences from the official code, both toward keeping true surface points:

* ``D_j`` is the smallest valid depth of the 2 x 2 pixels around the projection, not the depth of the
  rounded pixel: a point on a slanted plane is never in front of all four (inverse depth is affine on a
  plane), so grazing walls are not eaten at low resolution, and a point next to a depth edge is compared
  with the nearer side;
* every pair is judged against the *original* confidences, so the result does not depend on the order
  of the images (the official loop lowers confidences in place as it goes).

Images without confidence count as equally confident everywhere (nothing of theirs is dropped, and they
drop nothing). Cost O(n^2 H W); pairs whose views do not overlap (no coarse sample of the space i sees
lands in j) are skipped.
"""
from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from mast3r_sfm_dpp.core.types import RegisteredImage

log = logging.getLogger(__name__)

DEFAULT_TOLERANCE = 0.001
"""Relative depth margin: a point is in front of j's surface iff ``z < (1 - tolerance) * D_j`` (official 0.001)."""

_PROBE_STRIDE = 8
"""Pixel step of the coarse overlap check between two views."""


def _view_of(image: RegisteredImage) -> tuple[np.ndarray, np.ndarray] | None:
    """Valid depth (+inf elsewhere) and confidence (+inf when unknown) of ``image``, float32."""
    if image.depth is None:
        return None
    depth = np.asarray(image.depth, np.float32)
    valid = np.isfinite(depth) & (depth > 0)
    conf = (np.full(depth.shape, np.inf, np.float32) if image.depth_conf is None
            else np.asarray(image.depth_conf, np.float32))
    return np.where(valid, depth, np.float32(np.inf)), conf


def _in_front(z: np.ndarray, u: np.ndarray, v: np.ndarray, depth_j: np.ndarray, tolerance: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which projected points lie inside view j and clearly in front of its surface; with their nearest pixel."""
    H, W = depth_j.shape
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    z, u, v = z[inside], u[inside], v[inside]
    u0 = np.minimum(np.floor(u), max(W - 2, 0)).astype(np.int64)
    v0 = np.minimum(np.floor(v), max(H - 2, 0)).astype(np.int64)
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    nearest = np.minimum(depth_j[v0, u0], depth_j[v0, u1])
    nearest = np.minimum(nearest, np.minimum(depth_j[v1, u0], depth_j[v1, u1]))
    front = np.isfinite(nearest) & (z < (1.0 - tolerance) * nearest)
    index = np.flatnonzero(inside)[front]
    ur = np.clip(np.rint(u[front]), 0, W - 1).astype(np.int64)
    vr = np.clip(np.rint(v[front]), 0, H - 1).astype(np.int64)
    return index, vr, ur


def _probe_points(image: RegisteredImage, points: np.ndarray) -> np.ndarray:
    """Coarse samples of the space ``image`` sees: every ``_PROBE_STRIDE``-th pixel's point and the points at
    1/2, 1/4 and 1/8 of its depth (floaters lie between a camera and its surface)."""
    coarse = points[::_PROBE_STRIDE, ::_PROBE_STRIDE].reshape(-1, 3)
    coarse = coarse[np.isfinite(coarse).all(1)]
    centre = image.cam2world[:3, 3]
    return np.concatenate([centre + f * (coarse - centre) for f in (1.0, 0.5, 0.25, 0.125)])


def _sees_any(image: RegisteredImage, world: np.ndarray, shape: tuple[int, int]) -> bool:
    """Whether any of the (N, 3) world points lands inside ``image`` (margin of one stride) at positive depth."""
    H, W = shape
    z, u, v = image.project(world)
    m = _PROBE_STRIDE
    return bool(((z > 0) & (u >= -m) & (u < W + m) & (v >= -m) & (v < H + m)).any())


def inconsistent_masks(images: list[RegisteredImage], tolerance: float = DEFAULT_TOLERANCE
                       ) -> list[np.ndarray | None]:
    """Per image, the (H, W) bool mask of dense points that another view sees through (see the module
    docstring); ``None`` for images without depth."""
    views = [_view_of(im) for im in images]
    masks: list[np.ndarray | None] = [None if v is None else np.zeros(v[0].shape, bool) for v in views]
    for i, (image_i, view_i) in enumerate(zip(images, views)):
        if view_i is None:
            continue
        depth_i, conf_i = view_i
        points_i = image_i.world_points()  # only image i's points are needed: memory O(H W), not O(n H W)
        valid = np.isfinite(depth_i) & np.isfinite(points_i).all(-1)
        flat = np.flatnonzero(valid)
        if not len(flat):
            continue
        world = points_i.reshape(-1, 3)[flat]
        probe = _probe_points(image_i, points_i)
        bad = np.zeros(len(flat), bool)
        for j, (image_j, view_j) in enumerate(zip(images, views)):
            if j == i or view_j is None:
                continue
            depth_j, conf_j = view_j
            if not _sees_any(image_j, probe, depth_j.shape):
                continue  # the views do not overlap: nothing of i can be judged by j
            index, vr, ur = _in_front(*image_j.project(world), depth_j, tolerance)
            less = conf_i.reshape(-1)[flat[index]] < conf_j[vr, ur]
            bad[index[less]] = True
        masks[i].reshape(-1)[flat[bad]] = True
    return masks


def clean_images(images: list[RegisteredImage], tolerance: float = DEFAULT_TOLERANCE
                 ) -> tuple[list[RegisteredImage], int]:
    """Copies of ``images`` whose inconsistent points (:func:`inconsistent_masks`) have confidence 0, and the
    number of points so marked. Images without depth or confidence are returned as they are."""
    out, removed = [], 0
    for image, mask in zip(images, inconsistent_masks(images, tolerance)):
        if mask is None or image.depth_conf is None or not mask.any():
            out.append(image)
            continue
        removed += int(mask.sum())
        conf = np.where(mask, 0.0, image.depth_conf).astype(np.float32)
        out.append(replace(image, depth_conf=conf))
    return out, removed
