"""The reduced camera system of the bundle adjustment: the Schur complement of the point blocks and one
Levenberg-Marquardt step (:mod:`mast3r_sfm_dpp.sfm.align.bundle` linearises; this module eliminates and solves)."""
from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mast3r_sfm_dpp.sfm.align.tracks import Tracks

BLOCK = 10
"""Unknowns per image in the full parametrisation: rotation (3), translation (3), log depth scale, log focal,
principal point (2)."""
DENSE_MAX = 3000
"""Reduced systems of at most this many unknowns are factorised dense (LAPACK Cholesky), larger ones sparse.
Measured on the 96x72 street scenes (one thread): 256 images (2,553 unknowns, 31 % of the blocks non-zero) dense
0.24 s against 0.45 s sparse; 1,000 images (9,993 unknowns, 11 %) dense 7.6 s against 3.9 s sparse."""


CHUNK_ELEMENTS = 1 << 22
"""Elements of the temporaries per chunk of :func:`sum_by` and :func:`gram_by` (32 MiB of float64): their memory
stays bounded at any number of observations (at 1,000 street cameras the unchunked products and their bincount
slots took about 1.6 KB per observation)."""


def sum_by(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Sum of ``values`` (O, ...) grouped by ``index`` (O,) into (size, ...)."""
    flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
    cols = flat.shape[1]
    out = np.zeros(size * cols)
    step = max(1, CHUNK_ELEMENTS // max(cols, 1))
    for start in range(0, len(flat), step):
        slots = (index[start:start + step, None] * cols + np.arange(cols)).ravel()
        out += np.bincount(slots, weights=flat[start:start + step].ravel(), minlength=size * cols)
    return out.reshape((size,) + values.shape[1:])


def gram_by(index: np.ndarray, J: np.ndarray, size: int) -> np.ndarray:
    """Sum of ``J[o]^T J[o]`` over the (O, r, c) matrices ``J`` grouped by ``index`` (O,) into (size, c, c)."""
    c = J.shape[2]
    out = np.zeros((size, c, c))
    step = max(1, CHUNK_ELEMENTS // (c * c))
    for start in range(0, len(J), step):
        part = J[start:start + step]
        out += sum_by(index[start:start + step], part.transpose(0, 2, 1) @ part, size)
    return out


def apply_rows(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M @ v`` row by row: (O, a, b) matrices times (O, b) vectors -> (O, a)."""
    return (M @ v[:, :, None])[:, :, 0]


class SchurPattern:
    """The block-sparse layout of the camera-point coupling (fixed while the tracks are): a (10n, 3T) matrix with
    one 10x3 block per observation, at (its image, its track)."""

    def __init__(self, tracks: Tracks, n: int):
        self.order = np.lexsort((tracks.track, tracks.image))
        """(O,) the observations by image, then track: the order of the blocks."""
        self.columns = tracks.track[self.order]
        self.indptr = np.searchsorted(tracks.image[self.order], np.arange(n + 1))
        self.shape = (BLOCK * n, 3 * tracks.num_tracks)
        self.n = n

    def coupling(self, blocks: np.ndarray) -> sp.bsr_matrix:
        """(10n, 3T) block-sparse matrix of the per-observation blocks ``blocks`` (O, 10, 3)."""
        return sp.bsr_matrix((blocks[self.order], self.columns, self.indptr), shape=self.shape)

    def diagonal(self, blocks: np.ndarray) -> sp.bsr_matrix:
        """(10n, 10n) block-diagonal matrix of the per-image blocks ``blocks`` (n, 10, 10)."""
        return sp.bsr_matrix((blocks, np.arange(self.n), np.arange(self.n + 1)), shape=(self.shape[0],) * 2)


def factorize(S: sp.spmatrix, dense_max: int | None = None) -> Callable[[np.ndarray], np.ndarray] | None:
    """A solver ``b -> S^-1 b`` for the symmetric positive definite ``S``; ``None`` where the factorisation fails
    (dense: not positive definite; sparse: singular).

    Up to ``dense_max`` unknowns (default :data:`DENSE_MAX`) a dense Cholesky; above, a sparse LU with a symmetric
    minimum-degree ordering and diagonal pivots (a positive definite matrix needs no pivoting: this is Cholesky's
    order of elimination; SuperLU's default column ordering with partial pivoting filled the 1,000-image system
    to 65 M entries and took 40 s, against 3.9 s with this ordering)."""
    dense_max = DENSE_MAX if dense_max is None else dense_max
    if S.shape[0] <= dense_max:
        try:
            factor = sla.cho_factor(S.toarray(), check_finite=False)
        except np.linalg.LinAlgError:
            return None
        return lambda b: sla.cho_solve(factor, b, check_finite=False)
    try:
        lu = spla.splu(S.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:
        return None
    return lu.solve


class NormalBlocks(Protocol):
    """The blocks of the linearised normal equations (the bundle adjustment's linearisation provides them)."""

    V: np.ndarray
    """(T, 3, 3) point blocks."""
    U: np.ndarray
    """(n, 10, 10) camera blocks."""
    W: np.ndarray
    """(O, 10, 3) camera-point blocks of every observation."""
    gc: np.ndarray
    """(n, 10) camera gradients."""
    gp: np.ndarray
    """(T, 3) point gradients."""


def solve_step(lin: NormalBlocks, pattern: SchurPattern, tracks: Tracks, A: sp.csr_matrix, prior_h: np.ndarray,
               prior_g: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray] | None:
    """LM step (camera step in full unknowns (n, 10), point step (T, 3)) for damping ``mu``; ``None`` if singular."""
    V = lin.V + mu * np.einsum("tii->ti", lin.V)[:, :, None] * np.eye(3) + 1e-12 * np.eye(3)
    try:
        Vinv = np.linalg.inv(V)
    except np.linalg.LinAlgError:
        return None
    Y = lin.W @ Vinv[tracks.track]  # (O, 10, 3)
    # S = U - W V^-1 W^T over the camera blocks, in the reduced unknowns
    U = lin.U + mu * np.einsum("nii->ni", lin.U)[:, :, None] * np.eye(BLOCK)
    full = pattern.diagonal(U) - pattern.coupling(Y) @ pattern.coupling(lin.W).T
    S = (A.T @ full @ A).tocsr() + sp.diags(prior_h * (1 + mu) + 1e-9)
    rhs_full = -lin.gc + sum_by(tracks.image, apply_rows(Y, lin.gp[tracks.track]), len(U))
    rhs = A.T @ rhs_full.ravel() - prior_g
    solve = factorize(S)
    if solve is None:
        return None
    dc = solve(rhs)
    if not np.isfinite(dc).all():
        return None
    dfull = (A @ dc).reshape(-1, BLOCK)
    wdc = apply_rows(lin.W.transpose(0, 2, 1), dfull[tracks.image])
    dp = apply_rows(Vinv, -lin.gp - sum_by(tracks.track, wdc, tracks.num_tracks))
    return dfull, dp
