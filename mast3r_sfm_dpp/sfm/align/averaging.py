"""Global initialisation from every kept edge: rotation averaging, then scales, then camera centres.

Each edge measurement is a similarity ``X_i ~= s R X_j + t`` (camera ``j``'s canonical points in camera
``i``'s canonical frame, see :func:`mast3r_sfm_dpp.sfm.align.init.relative_pose`). With camera-to-world
rotations ``R_k``, canonical-to-world scales ``a_k`` and centres ``c_k`` the edge says

* ``R_j = R_i R``  (rotations),
* ``a_j = a_i s``  (scales, linear in ``log a``),
* ``c_j = c_i + a_i R_i t``  (centres, linear once rotations and scales are known).

Each is solved in the least-squares sense over *all* edges at once (sparse normal equations, one gauge
camera fixed), re-weighted a few times with a Cauchy kernel of the edge residuals so that a bad edge
(a wrong pair that passed the filter, a poor pairwise pose) loses its influence. Unlike composing the
poses along a spanning tree, every loop of the graph is closed in the least-squares sense, so the
error does not pile up along long chains (docs/method.md §10.2: chordal L2 rotation averaging, Martinec &
Pajdla 2007; translation averaging with known rotations). Cost: one sparse solve of ``3n`` unknowns per
re-weighting round, milliseconds for thousands of cameras.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mast3r_sfm_dpp.core.geometry import nearest_rotation, rotation_angle_deg

log = logging.getLogger(__name__)

ROTATION_SCALE_DEG = 2.0
"""Cauchy scale (degrees) of the rotation-averaging re-weighting."""
SCALE_SCALE = 0.05
"""Cauchy scale of the log-scale residuals."""
CENTER_SCALE = 0.05
"""Cauchy scale of the centre residuals, relative to the edge's canonical depth."""
IRLS_ROUNDS = 4
"""Re-weighting rounds of each averaging step."""


@dataclass
class EdgePoses:
    """Relative similarities of ``E`` directed edges ``(i, j)``: ``X_i ~= s R X_j + t``."""

    i: np.ndarray
    """(E,) int."""
    j: np.ndarray
    """(E,) int."""
    scale: np.ndarray
    """(E,) ``s``."""
    rotation: np.ndarray
    """(E, 3, 3) ``R``."""
    translation: np.ndarray
    """(E, 3) ``t`` in camera ``i``'s canonical units."""
    weight: np.ndarray
    """(E,) > 0 confidence of each edge (e.g. matches x mean confidence)."""
    depth: np.ndarray
    """(E,) typical canonical depth of camera ``i`` (the unit of ``t``'s error)."""


@dataclass
class GlobalPoses:
    """Output of :func:`average_poses` (same conventions as :class:`~mast3r_sfm_dpp.sfm.align.init.PoseInit`)."""

    rotation: np.ndarray
    """(n, 3, 3) camera-to-world rotations."""
    center: np.ndarray
    """(n, 3)."""
    scale: np.ndarray
    """(n,)."""
    root: int
    rotation_residual_deg: np.ndarray
    """(E,) final rotation residual of every edge."""
    edge_weight: np.ndarray
    """(E,) final robust weight of every edge (0..1 times its input weight)."""


def _cauchy(r: np.ndarray, c: float) -> np.ndarray:
    return 1.0 / (1.0 + (r / c) ** 2)


def _laplacian_solve(n: int, i: np.ndarray, j: np.ndarray, w: np.ndarray, blocks: np.ndarray | None,
                     rhs_edge: np.ndarray, root: int, root_value: np.ndarray) -> np.ndarray:
    """Weighted least squares ``min sum_e w_e ||x_j - B_e x_i - d_e||^2`` with ``x_root`` fixed.

    ``x`` has ``n`` blocks of ``D`` values, ``blocks`` (E, D, D) are the ``B_e`` (identity if ``None``),
    ``rhs_edge`` (E, D, K) the ``d_e`` for ``K`` right-hand sides, ``root_value`` (D, K). Returns (n, D, K).
    """
    E, D, K = rhs_edge.shape
    eye = np.broadcast_to(np.eye(D), (E, D, D))
    B = eye if blocks is None else blocks
    # normal equations: L_jj += w I, L_ii += w B^T B, L_ij += -w B^T, L_ji += -w B
    BtB = np.einsum("eki,ekj->eij", B, B)
    rows, cols, vals = [], [], []

    def add(r_node, c_node, mats):
        rr = r_node[:, None, None] * D + np.arange(D)[None, :, None]
        cc = c_node[:, None, None] * D + np.arange(D)[None, None, :]
        rows.append(np.broadcast_to(rr, mats.shape).ravel())
        cols.append(np.broadcast_to(cc, mats.shape).ravel())
        vals.append(mats.ravel())

    wm = w[:, None, None]
    add(j, j, wm * eye)
    add(i, i, wm * BtB)
    add(i, j, -wm * np.swapaxes(B, 1, 2))
    add(j, i, -wm * B)
    L = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n * D, n * D))
    # right-hand side: b_j += w d, b_i += -w B^T d
    b = np.zeros((n, D, K))
    np.add.at(b, j, w[:, None, None] * rhs_edge)
    np.add.at(b, i, -np.einsum("eki,ekm->eim", B, w[:, None, None] * rhs_edge))
    b = b.reshape(n * D, K)
    keep = np.ones(n * D, bool)
    keep[root * D:(root + 1) * D] = False
    fixed = root_value.reshape(D, K)
    b_free = b[keep] - L[keep][:, ~keep] @ fixed
    L_free = L[keep][:, keep].tocsc()
    # a tiny ridge keeps the system solvable if some weights went to ~0
    L_free = L_free + sp.identity(L_free.shape[0], format="csc") * (1e-9 * max(float(w.max()), 1e-12))
    sol = spla.splu(L_free).solve(np.ascontiguousarray(b_free))
    x = np.zeros((n * D, K))
    x[keep] = sol.reshape(-1, K)
    x[~keep] = fixed
    return x.reshape(n, D, K)


def average_rotations(n: int, edges: EdgePoses, root: int, rounds: int = IRLS_ROUNDS,
                      scale_deg: float = ROTATION_SCALE_DEG) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-to-world rotations with ``R_root = I`` from the relative rotations of ``edges``.

    Chordal L2: ``R_j = R_i R_e`` row by row is linear (``r_j = R_e^T r_i`` for each row ``r`` of the
    rotations), solved for all cameras at once and projected onto SO(3); then ``rounds`` re-weighted
    solves. Returns (rotations (n, 3, 3), residual degrees (E,), robust weights (E,)).
    """
    w0 = edges.weight / edges.weight.mean()
    w = w0.copy()
    Bt = np.swapaxes(edges.rotation, 1, 2)  # r_j = R_e^T r_i
    rhs = np.zeros((len(w), 3, 3))
    rot = None
    for _ in range(rounds + 1):
        # unknowns: per camera the 3 rows of R as column vectors -> x (n, 3 (coords), 3 (rows))
        x = _laplacian_solve(n, edges.i, edges.j, w, Bt, rhs, root, np.eye(3))
        rot = nearest_rotation(np.swapaxes(x, 1, 2))  # x[k][:, r] is row r of R_k
        res = rotation_angle_deg(np.swapaxes(rot[edges.i] @ edges.rotation, 1, 2) @ rot[edges.j])
        w = w0 * _cauchy(res, scale_deg)
    return rot, res, w / w0


def average_scales(n: int, edges: EdgePoses, root: int, edge_weight: np.ndarray,
                   rounds: int = IRLS_ROUNDS) -> np.ndarray:
    """(n,) scales with ``a_root = 1`` from ``log a_j - log a_i = log s`` (re-weighted least squares)."""
    w0 = edge_weight / edge_weight.mean()
    w = w0.copy()
    d = np.log(edges.scale)[:, None, None]
    for _ in range(rounds + 1):
        x = _laplacian_solve(n, edges.i, edges.j, w, None, d, root, np.zeros((1, 1)))[:, 0, 0]
        res = np.abs(x[edges.j] - x[edges.i] - d[:, 0, 0])
        w = w0 * _cauchy(res, SCALE_SCALE)
    return np.exp(x)


def average_centers(n: int, edges: EdgePoses, root: int, rotation: np.ndarray, scale: np.ndarray,
                    edge_weight: np.ndarray, rounds: int = IRLS_ROUNDS) -> np.ndarray:
    """(n, 3) centres with ``c_root = 0`` from ``c_j - c_i = a_i R_i t`` (re-weighted least squares,
    residuals relative to the edge's depth ``a_i * depth``)."""
    unit = scale[edges.i] * edges.depth
    w0 = edge_weight / unit**2
    w0 = w0 / w0.mean()
    w = w0.copy()
    d = scale[edges.i, None] * np.einsum("eij,ej->ei", rotation[edges.i], edges.translation)
    for _ in range(rounds + 1):
        x = _laplacian_solve(n, edges.i, edges.j, w, None, d[:, :, None], root, np.zeros((3, 1)))[:, :, 0]
        res = np.linalg.norm(x[edges.j] - x[edges.i] - d, axis=1) / unit
        w = w0 * _cauchy(res, CENTER_SCALE)
    return x


def average_poses(n: int, edges: EdgePoses, root: int) -> GlobalPoses:
    """Rotations, then scales, then centres from all ``edges`` (see the module docstring).

    Edges whose rotation disagrees with the averaged solution keep their low weight in the scale and
    centre steps.
    """
    rot, res, w_rot = average_rotations(n, edges, root)
    w = edges.weight * w_rot
    scale = average_scales(n, edges, root, w)
    center = average_centers(n, edges, root, rot, scale, w)
    outliers = int((res > 3 * ROTATION_SCALE_DEG).sum())
    log.debug("rotation averaging: %d edges, median residual %.3f deg, %d above %.0f deg", len(res),
              float(np.median(res)) if len(res) else 0.0, outliers, 3 * ROTATION_SCALE_DEG)
    return GlobalPoses(rotation=rot, center=center, scale=scale, root=root, rotation_residual_deg=res,
                       edge_weight=w_rot)
