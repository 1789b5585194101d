"""The box room of the synthetic scenes: ray casting, wall colours, the views and their overlaps.

The inside of a box room (12 x 6 x 12 m by default, centred at the origin, world y vertical). Every pixel's
depth is one ray/box intersection, so the self point maps, the partner point maps and the correspondences that
a pairwise predictor would deliver can be produced exactly. Walls have one colour each and a 1 m checker.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mast3r_sfm_dpp.core.geometry import pixel_rays, project, transform_points

WALL_COLOURS = np.array([[200, 70, 60], [60, 160, 80], [230, 210, 200], [90, 80, 70], [70, 110, 200],
                         [210, 180, 60]], np.float64)
"""RGB of the walls -x, +x, -y (ceiling), +y (floor), -z, +z."""


def render(c2w: np.ndarray, K: np.ndarray, xy: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth ``(...)`` and hit points ``(..., 3)`` of pixels ``xy`` inside the box ``[-half, half]``."""
    dirs = pixel_rays(K, xy) @ c2w[:3, :3].T
    origin = c2w[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (half - origin) / dirs, np.where(dirs < 0, (-half - origin) / dirs, np.inf))
    depth = t.min(-1)
    return depth, origin + depth[..., None] * dirs


def texture(hits: np.ndarray, half: np.ndarray) -> np.ndarray:
    """uint8 colours of wall points: one colour per wall, 1 m checker."""
    rel = np.abs(np.abs(hits) - half)
    axis = rel.argmin(-1)
    wall = 2 * axis + (np.take_along_axis(hits, axis[..., None], -1)[..., 0] > 0)
    checker = np.floor(hits).astype(np.int64).sum(-1) % 2
    shade = np.where(checker == 0, 1.0, 0.6)[..., None]
    return np.clip(WALL_COLOURS[wall] * shade, 0, 255).astype(np.uint8)


@dataclass
class View:
    """One camera as the generator sees it."""

    c2w: np.ndarray
    K: np.ndarray
    depth: np.ndarray  # (H, W)
    grid: np.ndarray  # (h, w, 2) stride pixels

    def points_cam(self, xy: np.ndarray) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` of integer pixels ``xy (..., 2)`` at their true depth."""
        return pixel_rays(self.K, xy) * self.depth[xy[..., 1], xy[..., 0]][..., None]

    def world(self, xy: np.ndarray) -> np.ndarray:
        """World points ``(..., 3)`` of integer pixels ``xy (..., 2)``."""
        return transform_points(self.c2w, self.points_cam(xy))

    def project(self, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and camera depths (N,) of world points (N, 3)."""
        z, u, v = project(self.c2w, self.K, world)
        return np.stack([u, v], -1), z


def overlap_matrix(views: list[View], chunk: int = 64) -> np.ndarray:
    """(n, n) fraction of each image's stride grid that projects inside the other image (in front of it);
    the room is convex, so nothing is occluded. Vectorised over the other cameras."""
    n = len(views)
    H, W = views[0].depth.shape
    out = np.zeros((n, n))
    w2c = np.stack([np.linalg.inv(v.c2w) for v in views])  # (n, 4, 4)
    K = views[0].K
    for i, v in enumerate(views):
        pts = v.world(v.grid.reshape(-1, 2))  # (G, 3)
        for start in range(0, n, chunk):
            T = w2c[start:start + chunk]
            cam = np.einsum("nij,gj->ngi", T[:, :3, :3], pts) + T[:, None, :3, 3]
            z = cam[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = K[0, 0] * cam[..., 0] / z + K[0, 2]
                vv = K[1, 1] * cam[..., 1] / z + K[1, 2]
            inside = (z > 0) & (u >= 0) & (u <= W - 1) & (vv >= 0) & (vv <= H - 1)
            out[i, start:start + chunk] = inside.mean(1)
    return out
