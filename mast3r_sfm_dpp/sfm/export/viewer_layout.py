"""Where the viewer page puts things: the initial view axes, components side by side, point budget, colour bins."""
from __future__ import annotations

import numpy as np

from mast3r_sfm_dpp.sfm.export.ply import PointCloud
from mast3r_sfm_dpp.sfm.export.viewer_scene import ViewerComponent

COLOUR_LEVELS = 6
"""Points are drawn in at most COLOUR_LEVELS**3 colours (one plotly trace each): per-point colours
cost plotly.js a string parse per point, which makes large clouds several times slower to open."""


def colour_bins(rgb: np.ndarray, levels: int = COLOUR_LEVELS) -> list[tuple[np.ndarray, str]]:
    """Groups of (N, 3) uint8 colours quantised to ``levels`` per channel: ``(indices, '#rrggbb' mean colour)``."""
    rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
    q = rgb.astype(np.int64) * levels // 256
    key = (q[:, 0] * levels + q[:, 1]) * levels + q[:, 2]
    order = np.argsort(key, kind="stable")
    _, starts = np.unique(key[order], return_index=True)
    groups = np.split(order, starts[1:]) if len(order) else []
    return [(np.sort(g), "#{:02x}{:02x}{:02x}".format(*rgb[g].mean(0).round().astype(int))) for g in groups]


def _robust_box(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """2nd and 98th percentiles per axis of (N, 3) points (zeros when empty)."""
    points = points[np.isfinite(points).all(1)]
    if not len(points):
        return np.zeros(3), np.zeros(3)
    return tuple(np.percentile(points, [2, 98], axis=0))


def view_axes(components: list[ViewerComponent]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(up, back, right) unit vectors of the initial view, from the first component's cameras.

    up: mean camera up (-y of the OpenCV frame); back: opposite of the mean viewing direction, made
    orthogonal to up (camera 0's when the mean vanishes, e.g. on a full ring); right = up x back.
    """
    images = components[0].images if components and components[0].images else []
    if not images:
        return np.array([0.0, -1, 0]), np.array([0.0, 0, -1]), np.array([1.0, 0, 0])
    rot = np.array([im.cam2world[:3, :3] for im in images])
    up = -rot[:, :, 1].mean(0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else np.array([0.0, -1, 0])
    back = None
    for forward in (rot[:, :, 2].mean(0), rot[0, :, 2], np.cross(up, [1.0, 0, 0]), np.cross(up, [0, 0, 1.0])):
        b = -(forward - (forward @ up) * up)
        if np.linalg.norm(b) > 0.1 * np.linalg.norm(forward) > 0:
            back = b / np.linalg.norm(b)
            break
    return up, back, np.cross(up, back)


def component_offsets(components: list[ViewerComponent], axis: np.ndarray, side_by_side: bool = True) -> np.ndarray:
    """(C, 3) display translation of each component: side by side along ``axis``, gap = 20% of the widest.

    Each component's robust box (2-98th percentiles of its cameras and points) is centred on the
    first one's, then moved along ``axis`` until it clears the previous component.
    """
    offsets = np.zeros((len(components), 3))
    if not side_by_side or len(components) < 2:
        return offsets
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    clouds = [np.vstack([np.array([im.center for im in c.images]).reshape(-1, 3), c.points.xyz]) for c in components]
    centres = [np.mean(_robust_box(c), axis=0) for c in clouds]
    extents = [np.percentile(c @ axis, [2, 98]) - centre @ axis if len(c) else np.zeros(2)
               for c, centre in zip(clouds, centres)]
    gap = 0.2 * max(float(hi - lo) for lo, hi in extents) or 1.0
    right = extents[0][1]
    for k in range(1, len(components)):
        shift = right + gap - extents[k][0]
        offsets[k] = centres[0] - centres[k] + shift * axis
        right = shift + extents[k][1]
    return offsets


def split_points(components: list[ViewerComponent], max_points: int, seed: int) -> list[PointCloud]:
    """Each component's points, uniformly subsampled so that the total is <= ``max_points``."""
    total = sum(len(c.points) for c in components)
    if total <= max_points:
        return [c.points for c in components]
    quota = [int(max_points * len(c.points) / total) for c in components]
    return [c.points.random_subset(q, seed + k) for k, (c, q) in enumerate(zip(components, quota))]


def segment_polyline(pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(3 S, 3) polyline vertices of S segments separated by NaN rows (plotly's gaps)."""
    out = np.full((3 * len(pairs), 3), np.nan)
    for k, (a, b) in enumerate(pairs):
        out[3 * k], out[3 * k + 1] = a, b
    return out
