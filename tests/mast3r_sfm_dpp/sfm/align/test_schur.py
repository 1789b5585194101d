"""The reduced camera system against the full normal equations solved densely (the Schur complement identity)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

from mast3r_sfm_dpp.sfm.align import schur
from mast3r_sfm_dpp.sfm.align.schur import BLOCK, SchurPattern, factorize, gram_by, solve_step, sum_by
from mast3r_sfm_dpp.sfm.align.tracks import Tracks


def _random_spd(size: int, rng: np.random.Generator) -> sp.csr_matrix:
    J = sp.random(3 * size, size, density=0.05, random_state=np.random.RandomState(int(rng.integers(1 << 31))))
    return (J.T @ J + sp.eye(size)).tocsr()


@pytest.mark.parametrize("chunk", [1 << 22, 7, 1], ids=["one chunk", "chunks", "row by row"])
def test_grouped_sums_and_grams_do_not_depend_on_the_chunking(monkeypatch, chunk):
    rng = np.random.default_rng(3)
    index, J = rng.integers(0, 5, 40), rng.normal(size=(40, 2, 3))
    monkeypatch.setattr(schur, "CHUNK_ELEMENTS", chunk)
    expected = np.zeros((5, 3, 3))
    for k, j in zip(index, J):
        expected[k] += j.T @ j
    np.testing.assert_allclose(gram_by(index, J, 5), expected, rtol=1e-12)
    np.testing.assert_allclose(sum_by(index, J, 6)[:5], [J[index == k].sum(0) for k in range(5)], rtol=1e-12)
    assert not sum_by(index, J, 6)[5].any() and sum_by(index[:0], J[:0], 2).shape == (2, 2, 3)


@pytest.mark.parametrize("dense_max", [10_000, 0], ids=["dense", "sparse"])
def test_factorize_solves_a_positive_definite_system(dense_max):
    rng = np.random.default_rng(0)
    S = _random_spd(120, rng)
    b = rng.normal(size=120)
    x = factorize(S, dense_max)(b)
    np.testing.assert_allclose(x, np.linalg.solve(S.toarray(), b), rtol=1e-10, atol=1e-12)


def test_dense_factorize_refuses_an_indefinite_matrix():
    assert factorize(sp.diags([1.0, -1.0, 2.0]).tocsr(), dense_max=10) is None


def _problem(n: int, num_tracks: int, seed: int):
    """Random per-observation Jacobians (2 residuals) of ``num_tracks`` tracks over ``n`` images, each track in 2 to
    ``n`` distinct images; the normal blocks that the bundle adjustment hands to :func:`solve_step`."""
    rng = np.random.default_rng(seed)
    image = [rng.choice(n, size=rng.integers(2, n + 1), replace=False) for _ in range(num_tracks)]
    track = np.repeat(np.arange(num_tracks), [len(i) for i in image])
    image = np.concatenate(image)
    num_obs = len(track)
    tracks = Tracks(track=track, image=image, uv=np.zeros((num_obs, 2)), weight=np.ones(num_obs),
                    source=np.arange(num_obs), num_tracks=num_tracks)
    Jc, Jp, r = rng.normal(size=(num_obs, 2, BLOCK)), rng.normal(size=(num_obs, 2, 3)), rng.normal(size=(num_obs, 2))
    JcT, JpT = Jc.transpose(0, 2, 1), Jp.transpose(0, 2, 1)
    lin = SimpleNamespace(V=sum_by(track, JpT @ Jp, num_tracks), U=sum_by(image, JcT @ Jc, n), W=JcT @ Jp,
                          gc=sum_by(image, (JcT @ r[:, :, None])[:, :, 0], n),
                          gp=sum_by(track, (JpT @ r[:, :, None])[:, :, 0], num_tracks))
    return tracks, lin, (Jc, Jp)


def _dense_step(tracks, lin, jac, A, prior_h, prior_g, mu):
    """The LM step from the full (cameras + points) damped normal equations, assembled and solved densely."""
    Jc, Jp = jac
    n, T, num_obs = len(lin.U), tracks.num_tracks, len(tracks)
    J = np.zeros((2 * num_obs, BLOCK * n + 3 * T))
    for o in range(num_obs):
        J[2 * o:2 * o + 2, BLOCK * tracks.image[o]:BLOCK * tracks.image[o] + BLOCK] = Jc[o]
        J[2 * o:2 * o + 2, BLOCK * n + 3 * tracks.track[o]:BLOCK * n + 3 * tracks.track[o] + 3] = Jp[o]
    P = A.shape[1]
    M = sp.block_diag([A, sp.eye(3 * T)]).toarray()  # reduced camera unknowns and points -> full unknowns
    H = M.T @ J.T @ J @ M
    g = M.T @ np.concatenate([lin.gc.ravel(), lin.gp.ravel()])
    # damping as solve_step: camera and point blocks on their own diagonals, then the priors
    H[np.arange(P), np.arange(P)] += mu * A.T @ np.concatenate([np.diag(u) for u in lin.U])
    H[np.arange(P), np.arange(P)] += prior_h * (1 + mu) + 1e-9
    pts = P + np.arange(3 * T)
    H[pts, pts] += mu * np.concatenate([np.diag(v) for v in lin.V]) + 1e-12
    g[:P] += prior_g
    step = np.linalg.solve(H, -g)
    return (A @ step[:P]).reshape(n, BLOCK), step[P:].reshape(T, 3)


@pytest.mark.parametrize("dense_max", [10_000, 0], ids=["dense", "sparse"])
@pytest.mark.parametrize("shared", [False, True], ids=["per-image", "shared-unknown"])
def test_step_equals_the_full_system_solved_densely(monkeypatch, dense_max, shared):
    n, T = 6, 40
    tracks, lin, jac = _problem(n, T, seed=1)
    # the gauge: image 0's pose fixed; optionally one unknown shared by every image (as shared intrinsics)
    rows = [img * BLOCK + k for img in range(n) for k in range(BLOCK) if img > 0 or k >= 6]
    if shared:
        rows = [r for r in rows if r % BLOCK != 7]
    A = sp.csr_matrix((np.ones(len(rows)), (rows, np.arange(len(rows)))), shape=(BLOCK * n, len(rows)))
    if shared:
        A = sp.hstack([A, sp.csr_matrix((np.ones(n), (np.arange(n) * BLOCK + 7, np.zeros(n))),
                                        shape=(BLOCK * n, 1))]).tocsr()
    rng = np.random.default_rng(2)
    prior_h, prior_g = rng.uniform(0.1, 1.0, A.shape[1]), rng.normal(size=A.shape[1])
    monkeypatch.setattr(schur, "DENSE_MAX", dense_max)
    dc, dp = solve_step(lin, SchurPattern(tracks, n), tracks, A, prior_h, prior_g, mu=0.01)
    want_c, want_p = _dense_step(tracks, lin, jac, A, prior_h, prior_g, mu=0.01)
    np.testing.assert_allclose(dc, want_c, rtol=1e-7, atol=1e-9 * np.abs(want_c).max())
    np.testing.assert_allclose(dp, want_p, rtol=1e-7, atol=1e-9 * np.abs(want_p).max())
