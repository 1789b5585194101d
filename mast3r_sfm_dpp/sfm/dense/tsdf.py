"""TSDF fusion of a component's depth maps into a surface mesh (``run --tsdf VOXEL``; written by
:func:`mast3r_sfm_dpp.sfm.export.mesh.write_mesh` as ``mesh.ply``, ``mesh.glb``).

A truncated signed distance field on a voxel grid of side ``voxel`` (world units of the component),
integrated the classic way (Curless & Levoy; KinectFusion's projective distance): each voxel centre is
projected into every image; where it lands on a kept pixel (confidence > the threshold, after the
clean-up), ``sdf = D(pixel) - z`` (positive in front of the surface) counts if ``sdf >= -truncation``,
as ``min(1, sdf / truncation)`` with weight 1. The field is the weighted mean; voxels no image
observed stay undefined. Only a band of voxels around the dense points is stored (each point's ray
sampled over ``[-truncation, truncation]``), so memory follows the surface area, not the volume. The
zero level set is meshed by :func:`mast3r_sfm_dpp.sfm.dense.marching.marching_tetrahedra` (no
dependency); vertex colours come from the nearest dense point.

This is not the demo's ``TSDFPostProcess`` (docs/method.md §5.5), which refines each pixel's depth by sampling
candidate depths; it is the standard fusion that turns the depth maps into one watertight-where-seen surface.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mast3r_sfm_dpp.core.types import GREY, RegisteredImage
from mast3r_sfm_dpp.sfm.dense.depth_maps import kept_mask
from mast3r_sfm_dpp.sfm.dense.marching import CORNER_OFFSETS, marching_tetrahedra

log = logging.getLogger(__name__)

TRUNCATION_VOXELS = 4.0
"""Truncation distance, in voxels."""

MAX_BAND_VOXELS = 30_000_000
"""Band size above which the voxel is doubled (with a warning) until the band fits (keys and field: 12 bytes
a voxel, about 0.4 GB)."""

_CHUNK = 2_000_000
"""Voxels projected at a time."""


@dataclass
class Mesh:
    """A triangle mesh with optional vertex colours."""

    vertices: np.ndarray
    """(V, 3) float32 world coordinates (the component's frame)."""
    faces: np.ndarray
    """(F, 3) int64 vertex indices; normals (right-hand rule) point to the side the cameras saw."""
    colors: np.ndarray | None = None
    """(V, 3) uint8 vertex colours."""
    voxel: float = 0.0
    """Voxel size actually used."""


def _band_keys(images: list[RegisteredImage], kept: list[np.ndarray | None], origin: np.ndarray,
               dims: np.ndarray, voxel: float, truncation: float, limit: int) -> np.ndarray | None:
    """Sorted linear indices of the voxels near the dense points (``None`` if more than ``limit``).

    Per image, the voxels of its kept points, then samples every voxel along the ray from the camera
    through each of them over ``[-truncation, truncation]``; then each voxel's cell corners."""
    steps = np.arange(-np.ceil(truncation / voxel), np.ceil(truncation / voxel) + 1) * voxel
    per_chunk = max(1, _CHUNK // len(steps))
    parts: list[np.ndarray] = []
    pending = 0
    for image, mask in zip(images, kept):
        if mask is None or not mask.any():
            continue
        surface = np.unique(_linear(np.rint((image.world_points()[mask] - origin) / voxel).astype(np.int64), dims))
        for start in range(0, len(surface), per_chunk):  # pixels sharing a voxel are sampled once
            centres = origin + _unlinear(surface[start:start + per_chunk], dims) * voxel
            rays = centres - image.cam2world[:3, 3]
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            samples = centres[:, None, :] + steps[None, :, None] * rays[:, None, :]
            grid = np.rint((samples.reshape(-1, 3) - origin) / voxel).astype(np.int64)
            inside = ((grid >= 0) & (grid < dims - 1)).all(1)
            parts.append(np.unique(_linear(grid[inside], dims)))
            pending += len(parts[-1])
            if pending > 2 * limit:
                parts = [np.unique(np.concatenate(parts))]
                pending = len(parts[0])
                if pending > limit:
                    return None
    if not parts:
        return np.zeros(0, np.int64)
    keys = np.unique(np.concatenate(parts))
    keys = np.unique((keys[:, None] + _linear(CORNER_OFFSETS, dims)[None]).reshape(-1))
    return None if len(keys) > limit else keys


def _linear(grid: np.ndarray, dims: np.ndarray) -> np.ndarray:
    return (grid[..., 2] * dims[1] + grid[..., 1]) * dims[0] + grid[..., 0]


def _unlinear(keys: np.ndarray, dims: np.ndarray) -> np.ndarray:
    x = keys % dims[0]
    y = (keys // dims[0]) % dims[1]
    return np.stack([x, y, keys // (dims[0] * dims[1])], -1)


def _integrate(images: list[RegisteredImage], kept: list[np.ndarray | None], keys: np.ndarray, dims: np.ndarray,
               origin: np.ndarray, voxel: float, truncation: float) -> np.ndarray:
    """Weighted mean truncated SDF at the centres of voxels ``keys`` (float32, NaN where no image saw it)."""
    tsdf = np.full(len(keys), np.nan, np.float32)
    depths = [None if m is None else np.asarray(im.depth, np.float64) for im, m in zip(images, kept)]
    for start in range(0, len(keys), _CHUNK):
        centres = origin + _unlinear(keys[start:start + _CHUNK], dims) * voxel
        total = np.zeros(len(centres))
        weight = np.zeros(len(centres))
        for image, mask, depth in zip(images, kept, depths):
            if mask is None:
                continue
            H, W = mask.shape
            z, u, v = image.project(centres)
            u, v = np.rint(u), np.rint(v)
            index = np.flatnonzero((z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H))
            ui, vi = u[index].astype(np.int64), v[index].astype(np.int64)
            ok = mask[vi, ui]
            index, ui, vi = index[ok], ui[ok], vi[ok]
            sdf = depth[vi, ui] - z[index]
            near = sdf >= -truncation
            index, sdf = index[near], sdf[near]
            total[index] += np.minimum(1.0, sdf / truncation)
            weight[index] += 1.0
        with np.errstate(invalid="ignore", divide="ignore"):
            tsdf[start:start + _CHUNK] = np.where(weight > 0, total / weight, np.nan)
    return tsdf


def _surface_cells(keys: np.ndarray, tsdf: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grid origins (C, 3) and corner values (C, 8) of the band cells whose corners are all observed and
    straddle zero (the only ones that hold surface)."""
    offsets = _linear(CORNER_OFFSETS, dims)
    origins, values = [], []
    for start in range(0, len(keys), _CHUNK // 8):
        corner_keys = keys[start:start + _CHUNK // 8, None] + offsets[None]
        pos = np.minimum(np.searchsorted(keys, corner_keys), len(keys) - 1)
        vals = np.where(keys[pos] == corner_keys, tsdf[pos], np.nan)
        with np.errstate(invalid="ignore"):
            cells = np.isfinite(vals).all(1) & (vals.min(1) < 0) & (vals.max(1) >= 0)
        origins.append(_unlinear(corner_keys[cells, 0], dims))
        values.append(vals[cells])
    return np.concatenate(origins), np.concatenate(values)


def _sample_points(images: list[RegisteredImage], kept: list[np.ndarray | None], total: int
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """About ``total`` kept dense points drawn evenly from the images, with their colours (``None`` if any
    image has none)."""
    used = [(im, m) for im, m in zip(images, kept) if m is not None and m.any()]
    rng = np.random.default_rng(0)
    xyz, rgb = [], []
    for image, mask in used:
        index = np.flatnonzero(mask)
        if len(index) > total // len(used):
            index = np.sort(rng.choice(index, total // len(used), replace=False))
        xyz.append(image.world_points().reshape(-1, 3)[index])
        rgb.append(None if image.colors is None else np.asarray(image.colors, np.uint8).reshape(-1, 3)[index])
    if not xyz:
        return np.zeros((0, 3)), None
    return np.concatenate(xyz), None if any(c is None for c in rgb) else np.concatenate(rgb)


def _bounds(images: list[RegisteredImage], kept: list[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray] | None:
    """Robust box (0.1 and 99.9 percentiles) of the kept dense points (a sample of a million)."""
    points, _ = _sample_points(images, kept, 1_000_000)
    if not len(points):
        return None
    lo, hi = np.percentile(points, [0.1, 99.9], axis=0)
    return lo, hi


def fuse_tsdf(images: list[RegisteredImage], voxel: float, conf_threshold: float,
              truncation: float | None = None, max_band_voxels: int = MAX_BAND_VOXELS) -> Mesh:
    """TSDF fusion of the images' kept depth pixels and its zero level set (see the module docstring).

    ``voxel``: grid step in world units (doubled, with a warning, while the band would hold more than
    ``max_band_voxels`` voxels); ``truncation`` defaults to :data:`TRUNCATION_VOXELS` voxels.
    """
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    kept = [None if im.depth is None else kept_mask(im, conf_threshold) for im in images]
    box = _bounds(images, kept)
    if box is None:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), voxel=voxel)
    requested = voxel
    while True:
        trunc = truncation if truncation is not None else TRUNCATION_VOXELS * voxel
        margin = trunc + 2 * voxel
        origin = box[0] - margin
        dims = np.ceil((box[1] + margin - origin) / voxel).astype(np.int64) + 2
        keys = _band_keys(images, kept, origin, dims, voxel, trunc, max_band_voxels)
        if keys is not None:
            break
        voxel *= 2
    if voxel != requested:
        log.warning("TSDF voxel %g is too fine for this component (band over %d voxels): using %g",
                    requested, max_band_voxels, voxel)
    tsdf = _integrate(images, kept, keys, dims, origin, voxel, trunc)
    vertices, faces = marching_tetrahedra(*_surface_cells(keys, tsdf, dims))
    vertices = (origin + vertices * voxel).astype(np.float32)
    mesh = Mesh(vertices, faces, _vertex_colours(images, kept, vertices), voxel=voxel)
    log.info("TSDF: voxel %g, %d band voxels, mesh of %d vertices and %d faces", voxel, len(keys),
             len(vertices), len(faces))
    return mesh


def _vertex_colours(images: list[RegisteredImage], kept: list[np.ndarray | None], vertices: np.ndarray
                    ) -> np.ndarray:
    """Colour of the nearest kept dense point (of a sample of 500k) of each vertex; grey without colours."""
    from scipy.spatial import cKDTree

    xyz, rgb = _sample_points(images, kept, 500_000)
    if rgb is None or not len(xyz) or not len(vertices):
        return np.full((len(vertices), 3), GREY, np.uint8)
    _, nearest = cKDTree(xyz).query(vertices, workers=-1)
    return rgb[nearest]
