"""First estimates: focal (Weiszfeld), spanning tree, pairwise Procrustes poses composed along the tree.

Unlike the official sparse GA (every camera at identity), each camera starts where the kept pairs put it:
for a tree edge parent -> child, a weighted Umeyama similarity maps the child's canonical points at the
partner-map pixels onto the partner map ``X_child-in-parent`` of the pair, and the depth ratio of the
parent's canonical map to that pass's self map brings it to the parent's canonical scale. Composing along a
maximum spanning tree (weights: matches x mean match confidence) from the tree's centre gives every camera a
pose and a relative depth scale in the root's canonical frame.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from mast3r_sfm_dpp.core.geometry import pixel_grid, umeyama
from mast3r_sfm_dpp.sfm.align.canonical import CONF_OFFSET, CanonicalView
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

FOCAL_CLIP = (0.5, 3.5)
"""Initial focal limits, in units of the 60-degree focal ``max(H, W) / (2 tan 30deg)``."""


def weiszfeld_focal(points: np.ndarray, pp: tuple[float, float], iters: int = 10) -> float:
    """Focal minimising ``sum_p ||(p - pp) - f (X/Z, Y/Z)||`` over a point map ``(H, W, 3)``.

    Closed-form least-squares start, then ``iters`` re-weighted (1 / residual) steps; clipped to
    :data:`FOCAL_CLIP` x the 60-degree focal.
    """
    H, W = points.shape[:2]
    a = (pixel_grid(H, W) - np.asarray(pp)).reshape(-1, 2)
    pts = points.reshape(-1, 3)
    ok = np.isfinite(pts).all(1) & (pts[:, 2] > 0)
    ax, ay = a[ok, 0], a[ok, 1]
    bx, by = pts[ok, 0] / pts[ok, 2], pts[ok, 1] / pts[ok, 2]
    ab, bb = ax * bx + ay * by, bx * bx + by * by
    f = float(ab.sum() / bb.sum())
    for _ in range(iters):
        w = 1.0 / np.maximum(np.hypot(ax - f * bx, ay - f * by), 1e-8)
        f = float((w * ab).sum() / (w * bb).sum())
    f60 = max(H, W) / (2 * np.tan(np.radians(30)))
    return float(np.clip(f, FOCAL_CLIP[0] * f60, FOCAL_CLIP[1] * f60))


def edge_weight(art: PairArtefact) -> float:
    """Spanning-tree weight of a pair: number of matches x mean match confidence."""
    conf = art.geometry["match_conf"]
    return float(len(conf) * conf.mean()) if len(conf) else 0.0


def spanning_tree(n: int, edges: list[tuple[int, int]], weights: list[float]) -> list[tuple[int, int]]:
    """Maximum spanning tree as (parent, child) pairs in BFS order from the tree's centre.

    The root (the first parent) is the middle of a longest path of the tree, which keeps chains short.
    Raises ``ValueError`` when the edges do not connect all ``n`` nodes.
    """
    if n == 1:
        return []
    i, j = np.array(edges).T
    w = np.asarray(weights, np.float64)
    # negated weights so that scipy's minimum spanning tree is our maximum one; +1 keeps them non-zero
    mst = minimum_spanning_tree(coo_matrix((-(w + 1.0), (i, j)), shape=(n, n)).tocsr()).tocoo()
    if mst.nnz != n - 1:
        raise ValueError(f"the pairs do not connect all {n} images")
    adj: list[list[int]] = [[] for _ in range(n)]
    for a, b in zip(mst.row, mst.col):
        adj[a].append(int(b))
        adj[b].append(int(a))
    for nb in adj:
        nb.sort()

    far = _bfs(adj, 0)[0][-1]
    order, parent = _bfs(adj, far)
    path = [order[-1]]
    while parent[path[-1]] != -1:
        path.append(parent[path[-1]])
    order, parent = _bfs(adj, path[len(path) // 2])
    return [(parent[v], v) for v in order[1:]]


def _bfs(adj: list[list[int]], start: int) -> tuple[list[int], dict[int, int]]:
    """Visit order and parent (-1 for ``start``) of a breadth-first search."""
    parent, order, queue = {start: -1}, [], deque([start])
    while queue:
        u = queue.popleft()
        order.append(u)
        for v in adj[u]:
            if v not in parent:
                parent[v] = u
                queue.append(v)
    return order, parent


@dataclass
class PoseInit:
    """Initial cameras in the root's canonical frame (units of the root's canonical depth)."""

    rotation: np.ndarray
    """(N, 3, 3) camera-to-world rotations."""
    center: np.ndarray
    """(N, 3) camera centres."""
    scale: np.ndarray
    """(N,) factor applied to each canonical point map to bring it to the world's units."""
    root: int
    """Index of the tree root (identity pose, scale 1)."""


def relative_pose(art: PairArtefact, child_view: CanonicalView, parent_view: CanonicalView
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity ``(s, R, t)`` with ``X_parent ~= s R X_child + t`` from a pair oriented (parent, child).

    Both sides are in canonical units: the child's canonical points at the partner-map pixels against the
    pair's partner map, rescaled by the parent's canonical / self-map depth ratio.
    """
    g, stride = art.geometry, art.partner_stride
    grid = pixel_grid(*child_view.conf.shape, stride)
    src = child_view.points_at(stride).reshape(-1, 3)
    dst = g["pts_ji"].reshape(-1, 3).astype(np.float64)
    child_conf = child_view.conf[grid[..., 1], grid[..., 0]].ravel().astype(np.float64)
    w = (g["conf_ji"].reshape(-1).astype(np.float64) - CONF_OFFSET) * child_conf
    ok = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & (w > 0)
    if ok.sum() < 3:
        raise ValueError(f"pair {art.image_i} / {art.image_j}: too few valid partner points for a pose")
    s, R, t = umeyama(src[ok], dst[ok], w[ok])
    self_z = g["pts_ii"][..., 2].astype(np.float64)
    ratio = parent_view.depth / self_z
    lam = float(np.median(ratio[np.isfinite(ratio) & (self_z > 0)]))
    return lam * s, R, lam * t


def initial_poses(n: int, tree: list[tuple[int, int]], oriented: dict[tuple[int, int], PairArtefact],
                  views: list[CanonicalView]) -> PoseInit:
    """Compose :func:`relative_pose` along ``tree`` (parent, child) from its root.

    ``oriented[(p, c)]`` is the pair artefact of each tree edge seen as (p, c).
    """
    return compose_tree(n, tree, {(p, c): relative_pose(oriented[(p, c)], views[c], views[p]) for p, c in tree})


def compose_tree(n: int, tree: list[tuple[int, int]],
                 relative: dict[tuple[int, int], tuple[float, np.ndarray, np.ndarray]]) -> PoseInit:
    """Compose the similarities ``relative[(p, c)]`` (``X_p ~= s R X_c + t``) along ``tree`` from its root."""
    rot = np.repeat(np.eye(3)[None], n, 0)
    center = np.zeros((n, 3))
    scale = np.ones(n)
    for p, c in tree:
        s, R, t = relative[(p, c)]
        rot[c] = rot[p] @ R
        center[c] = center[p] + scale[p] * rot[p] @ t
        scale[c] = scale[p] * s
    return PoseInit(rotation=rot, center=center, scale=scale, root=tree[0][0] if tree else 0)
