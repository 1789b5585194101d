"""Iso-surface of a sampled scalar field on a sparse set of grid cells (marching tetrahedra, no dependency).

Each cube cell is split into the six Kuhn tetrahedra that share its main diagonal (corner 0 to corner 7),
a split that neighbouring cells agree on, so the surface has no cracks. Corner ``k`` of a cell with
origin ``(x, y, z)`` is the grid point ``(x + (k & 1), y + (k >> 1 & 1), z + (k >> 2 & 1))``. A tetrahedron
with one or three corners below the level yields one triangle, with two a quad (two triangles); vertices
are interpolated linearly on the grid edges and shared between the cells that have the edge in common.
Triangles face the side where the field is above the level (the free space of a TSDF).
"""
from __future__ import annotations

from itertools import permutations

import numpy as np

CORNER_OFFSETS = np.array([[k & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], np.int64)
"""(8, 3) grid offsets of the corners of a cell."""

TETRAHEDRA = np.array([[0, a, a | b, 7] for a, b, _ in permutations((1, 2, 4))], np.int64)
"""(6, 4) corners of the Kuhn tetrahedra of a cell: chains 0 < a < a|b < 7, so every edge goes from a
grid point to one of its seven 'upper' neighbours."""


def _case_table() -> list[list[tuple[tuple[int, int], ...]]]:
    """Per sign pattern of a tetrahedron (bit t set = corner t below the level): triangles as edge triples."""
    table = []
    for case in range(16):
        below = [t for t in range(4) if case >> t & 1]
        above = [t for t in range(4) if not case >> t & 1]
        if len(below) in (1, 3):
            lone, others = (below[0], above) if len(below) == 1 else (above[0], below)
            table.append([tuple((lone, o) for o in others)])
        elif len(below) == 2:
            (p, q), (r, s) = below, above
            table.append([((p, r), (p, s), (q, s)), ((p, r), (q, s), (q, r))])
        else:
            table.append([])
    return table


_CASES = _case_table()


def marching_tetrahedra(origins: np.ndarray, values: np.ndarray, level: float = 0.0
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The ``level`` iso-surface of a field sampled at the corners of grid cells.

    ``origins``: (C, 3) integer grid coordinates of the cells (non-negative); ``values``: (C, 8) field
    at their corners (order of :data:`CORNER_OFFSETS`; cells with a non-finite corner are skipped).
    Returns vertices (V, 3) float64 in grid coordinates and faces (F, 3) int64, oriented so that the
    normal (right-hand rule) points towards values above ``level``.
    """
    origins = np.asarray(origins, np.int64).reshape(-1, 3)
    values = np.asarray(values, np.float64).reshape(-1, 8)
    ok = np.isfinite(values).all(1) & (values.min(1) < level) & (values.max(1) >= level)
    origins, values = origins[ok], values[ok]
    if not len(origins):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    dims = origins.max(0) + 2
    point_id = lambda g: (g[..., 2] * dims[1] + g[..., 1]) * dims[0] + g[..., 0]  # noqa: E731
    positions, keys = [], []
    for tet in TETRAHEDRA:
        v = values[:, tet]  # (C, 4)
        case = ((v < level) * (1 << np.arange(4))).sum(1)
        for c in range(1, 15):
            cells = np.flatnonzero(case == c)
            if not len(cells):
                continue
            grid = origins[cells][:, None, :] + CORNER_OFFSETS[tet][None]  # (n, 4, 3)
            vals = v[cells]
            below = vals < level
            towards_above = ((grid * ~below[..., None]).sum(1) / (~below).sum(1, keepdims=True)
                             - (grid * below[..., None]).sum(1) / below.sum(1, keepdims=True))
            for triangle in _CASES[c]:
                corners, corner_keys = [], []
                for a, b in triangle:  # tetrahedron corners; the edge runs from the lower grid point up
                    lo, hi = (a, b) if tet[a] < tet[b] else (b, a)
                    t = (level - vals[:, lo]) / (vals[:, hi] - vals[:, lo])
                    corners.append(grid[:, lo] + t[:, None] * (grid[:, hi] - grid[:, lo]))
                    corner_keys.append(point_id(grid[:, lo]) * 8 + int(tet[hi] - tet[lo]))
                tri, tri_keys = np.stack(corners, 1), np.stack(corner_keys, 1)  # (n, 3, 3), (n, 3)
                normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                flip = (normal * towards_above).sum(1) < 0
                tri[flip], tri_keys[flip] = tri[flip][:, ::-1], tri_keys[flip][:, ::-1]
                positions.append(tri.reshape(-1, 3))
                keys.append(tri_keys.reshape(-1))
    # one shared vertex per grid edge (key: lower grid point * 8 + offset code of the upper one)
    _, first, inverse = np.unique(np.concatenate(keys), return_index=True, return_inverse=True)
    vertices = np.concatenate(positions)[first]
    faces = inverse.reshape(-1, 3)
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return vertices, faces[good]
