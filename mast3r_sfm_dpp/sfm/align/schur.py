"""The reduced camera system of the bundle adjustment: the Schur complement of the point blocks and one
Levenberg-Marquardt step (:mod:`mast3r_sfm_dpp.sfm.align.bundle` linearises; this module eliminates and solves)."""
from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mast3r_sfm_dpp.sfm.align.tracks import Tracks

BLOCK = 10
"""Unknowns per image in the full parametrisation: rotation (3), translation (3), log depth scale, log focal,
principal point (2)."""
ENTRIES_PER_CHUNK = 4_000_000
"""Bound on the 10x10 Schur products held at once (memory: 8 bytes each, plus indices)."""


def sum_by(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """Sum of ``values`` (O, ...) grouped by ``index`` (O,) into (size, ...)."""
    flat = values.reshape(len(values), -1)
    cols = flat.shape[1]
    slots = (index[:, None] * cols + np.arange(cols)).ravel()
    out = np.bincount(slots, weights=flat.ravel(), minlength=size * cols)
    return out.reshape((size,) + values.shape[1:])


def apply_rows(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M @ v`` row by row: (O, a, b) matrices times (O, b) vectors -> (O, a)."""
    return (M @ v[:, :, None])[:, :, 0]


class SchurPattern:
    """The camera-block pairs of the reduced system (fixed while the tracks are): for each group of tracks
    of one length, the compact id of every (camera a, camera b) block its observation pairs touch."""

    def __init__(self, tracks: Tracks, n: int):
        starts, lengths = tracks.starts, tracks.lengths
        self.groups = []  # (obs index (T_k, k), block id (T_k, k, k))
        keys = []
        for k in np.unique(lengths):
            first = starts[:-1][lengths == k]
            obs = first[:, None] + np.arange(k)
            cams = tracks.image[obs]
            keys.append((cams[:, :, None] * n + cams[:, None, :]).ravel())
            self.groups.append(obs)
        keys = np.concatenate(keys + [np.arange(n) * (n + 1)])  # diagonal blocks always present
        self.blocks, inverse = np.unique(keys, return_inverse=True)
        self.block_ids, pos = [], 0
        for obs in self.groups:
            size = obs.shape[0] * obs.shape[1] ** 2
            self.block_ids.append(inverse[pos:pos + size].reshape(obs.shape[0], obs.shape[1], obs.shape[1]))
            pos += size
        self.diagonal = inverse[pos:]
        self.n = n

    def matrix(self, data: np.ndarray) -> sp.bsr_matrix:
        """(10n, 10n) block-sparse matrix of the block values ``data`` (B, 10, 10)."""
        rows, cols = self.blocks // self.n, self.blocks % self.n
        return sp.bsr_matrix((data, cols, np.searchsorted(rows, np.arange(self.n + 1))),
                             shape=(BLOCK * self.n, BLOCK * self.n))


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
    WT = lin.W.transpose(0, 2, 1)
    data = np.zeros(len(pattern.blocks) * BLOCK * BLOCK)
    for obs, ids in zip(pattern.groups, pattern.block_ids):
        k = obs.shape[1]
        step = max(1, ENTRIES_PER_CHUNK // (k * k * BLOCK * BLOCK))
        for s in range(0, len(obs), step):
            o = obs[s:s + step]
            prod = Y[o][:, :, None] @ WT[o][:, None]  # (t, k, k, 10, 10): Y_a W_b^T
            slots = (ids[s:s + step].reshape(-1, 1) * (BLOCK * BLOCK) + np.arange(BLOCK * BLOCK)).ravel()
            data -= np.bincount(slots, weights=prod.ravel(), minlength=len(data))
    data = data.reshape(-1, BLOCK * BLOCK)
    U = lin.U + mu * np.einsum("nii->ni", lin.U)[:, :, None] * np.eye(BLOCK)
    np.add.at(data, pattern.diagonal, U.reshape(len(U), -1))
    S = A.T @ pattern.matrix(data.reshape(-1, BLOCK, BLOCK)).tocsr() @ A
    S = S + sp.diags(prior_h * (1 + mu) + 1e-9)
    rhs_full = -lin.gc + sum_by(tracks.image, apply_rows(Y, lin.gp[tracks.track]), len(U))
    rhs = A.T @ rhs_full.ravel() - prior_g
    try:
        dc = spla.splu(S.tocsc()).solve(rhs)
    except RuntimeError:
        return None
    dfull = (A @ dc).reshape(-1, BLOCK)
    wdc = apply_rows(WT, dfull[tracks.image])
    dp = apply_rows(Vinv, -lin.gp - sum_by(tracks.track, wdc, tracks.num_tracks))
    return dfull, dp
