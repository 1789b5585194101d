"""Reciprocal-NN matching on descriptors built so that the true matches are known analytically."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mast3r_sfm_dpp.sfm.pairwise.matching import (
    MatchingConfig,
    PassDescriptors,
    extract_correspondences,
    fast_reciprocal_nn,
    match_pair_symmetric,
    nearest_neighbours,
    subsample_grid,
)

H, W, D = 40, 56, 16
SHIFT = (3, 2)  # (dx, dy): pixel (x, y) of image 1 is pixel (x + dx, y + dy) of image 2


def unit(shape, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(*shape, generator=g), dim=-1)


def shifted_pair(seed=0, shift=SHIFT):
    """Unique random descriptors per pixel; image 2 shows image 1 shifted by ``shift``, new content elsewhere."""
    dx, dy = shift
    d1 = unit((H, W, D), seed)
    d2 = unit((H, W, D), seed + 100)
    d2[dy:, dx:] = d1[: H - dy, : W - dx]
    return d1, d2


def grid_xy(subsample=8):
    """(Q, 2) (x, y) of the start grid, computed independently of the code under test."""
    return np.array([(x, y) for y in range(subsample // 2, H, subsample) for x in range(subsample // 2, W, subsample)])


def as_set(xy1, xy2):
    return set(map(tuple, np.concatenate([np.asarray(xy1), np.asarray(xy2)], axis=1).tolist()))


def expected_shift_pairs(shift=SHIFT):
    """Every grid point of image 1 with its shifted partner, and every grid point of image 2 (whose source
    lies inside image 1) with its source."""
    g = grid_xy()
    s = np.array(shift)
    from_1 = as_set(g, g + s)
    inside = (g - s >= 0).all(axis=1)
    from_2 = as_set(g[inside] - s, g[inside])
    return from_1, from_2


def test_subsample_grid_rows_and_columns():
    idx = subsample_grid(40, 30, 8).numpy()
    np.testing.assert_array_equal(np.unique(idx // 30), [4, 12, 20, 28, 36])
    np.testing.assert_array_equal(np.unique(idx % 30), [4, 12, 20, 28])
    assert np.all(np.diff(idx) > 0)


@pytest.mark.parametrize("n", [1, 63, 64, 65, 1000, 4099])
@pytest.mark.parametrize("block_size", [64, 100, 8192])
def test_nearest_neighbours_equals_brute_force(n, block_size):
    q, db = unit((37, 8), 1), unit((n, 8), 2)
    expected = np.argmax(q.double().numpy() @ db.double().numpy().T, axis=1)
    np.testing.assert_array_equal(nearest_neighbours(q, db, block_size).numpy(), expected)


def test_nearest_neighbours_ties_go_to_lowest_index():
    db = unit((300, 6), 3)
    db[250] = db[7]  # a duplicate in a later block/chunk...
    db[9] = db[7]  # ... and one in the same chunk
    q = db[[7, 250, 9]] * 2.0
    np.testing.assert_array_equal(nearest_neighbours(q, db, block_size=64).numpy(), [7, 7, 7])


@pytest.mark.parametrize("block_size", [64, 8192])
def test_shifted_image_every_grid_point_matches_its_partner(block_size):
    d1, d2 = shifted_pair()
    xy1, xy2 = fast_reciprocal_nn(d1, d2, block_size=block_size)
    from_1, _ = expected_shift_pairs()
    assert as_set(xy1, xy2) == from_1
    assert xy1.dtype == torch.int64 and xy2.dtype == torch.int64 and xy1.shape == (len(from_1), 2)
    flat = (xy1[:, 1] * W + xy1[:, 0]).numpy()
    assert np.all(np.diff(flat) > 0)


def test_shifted_image_correspondences_and_confidence():
    d1, d2 = shifted_pair()
    c1 = torch.rand(H, W, generator=torch.Generator().manual_seed(5)) * 3
    c2 = torch.rand(H, W, generator=torch.Generator().manual_seed(6)) * 3
    xy1, xy2, conf = extract_correspondences(d1, d2, c1, c2, subsample=8, pixel_tol=5)
    from_1, from_2 = expected_shift_pairs()
    assert as_set(xy1, xy2) == from_1 | from_2
    assert len(xy1) == len(from_1 | from_2)  # de-duplicated
    expected_conf = np.minimum(c1.numpy()[xy1[:, 1], xy1[:, 0]], c2.numpy()[xy2[:, 1], xy2[:, 0]])
    np.testing.assert_array_equal(conf.numpy(), expected_conf)
    assert conf.dtype == torch.float32
    key = (xy1[:, 1] * W + xy1[:, 0]) * (H * W) + xy2[:, 1] * W + xy2[:, 0]
    assert np.all(np.diff(key.numpy()) > 0)


def chain_pair():
    """8x8 images, one grid point each (pixel (4, 4)), designed on a circle of the first two dimensions.

    Image 1: a0 = (4, 4) at 0 deg, a1 = (7, 0) at 18 deg (5 px from a0). Image 2: b0 = (1, 1) at 10 deg,
    b1 = (6, 2) at 20 deg, and its grid pixel (4, 4) is a copy of image 1's pixel (0, 0). All other
    pixels lie in the orthogonal dimensions. Nearest neighbours: a0 -> b0 -> a1 -> b1 -> a1 (the
    iteration walks from a0 to the reciprocal pair (a1, b1)); image 2's grid pixel <-> image 1's (0, 0).
    """
    d1, d2 = torch.zeros(8, 8, 8), torch.zeros(8, 8, 8)
    d1[..., 2:] = unit((8, 8, 6), 7)
    d2[..., 2:] = unit((8, 8, 6), 8)
    def circle(deg):
        return torch.tensor([math.cos(math.radians(deg)), math.sin(math.radians(deg))] + [0.0] * 6)

    d1[4, 4], d1[0, 7] = circle(0), circle(18)
    d2[1, 1], d2[2, 6] = circle(10), circle(20)
    d2[4, 4] = d1[0, 0]
    return d1, d2


def test_iteration_walks_to_the_reciprocal_pair():
    d1, d2 = chain_pair()
    xy1, xy2 = fast_reciprocal_nn(d1, d2)
    assert as_set(xy1, xy2) == {(7, 0, 6, 2)}  # (a1, b1), not the non-reciprocal first step (a0, b0)
    xy2r, xy1r = fast_reciprocal_nn(d2, d1)
    assert as_set(xy2r, xy1r) == {(4, 4, 0, 0)}


def test_empty_when_no_reciprocal_pair_is_reached():
    d1, d2 = chain_pair()
    xy1, xy2 = fast_reciprocal_nn(d1, d2, max_iter=1)  # a0 -> b0 -> a1 moved: never settles in one trip
    assert xy1.shape == (0, 2) and xy2.shape == (0, 2) and xy1.dtype == torch.int64
    xy1, xy2 = fast_reciprocal_nn(d1, d2, max_iter=2)
    assert as_set(xy1, xy2) == {(7, 0, 6, 2)}


def test_empty_when_the_image_has_no_grid_point():
    d1, d2 = unit((3, 3, 4), 0), unit((8, 8, 4), 1)
    xy1, xy2 = fast_reciprocal_nn(d1, d2)
    assert xy1.shape == (0, 2) and xy2.shape == (0, 2)
    xy1, xy2, conf = extract_correspondences(d1, d2, torch.ones(3, 3), torch.ones(8, 8))
    assert xy1.shape[1] == 2 and conf.shape == (len(xy1),)


@pytest.mark.parametrize("pixel_tol, keeps_distractor", [(5, False), (5.01, True), (3, False), (8, True)])
def test_pixel_tol_is_a_strict_euclidean_bound(pixel_tol, keeps_distractor):
    d1, d2 = chain_pair()
    xy1, xy2, _ = extract_correspondences(d1, d2, torch.ones(8, 8), torch.ones(8, 8), pixel_tol=pixel_tol)
    # a0 -> b0 -> a1 lands 5 px (3, 4) from a0; image 2's grid pixel returns exactly.
    expected = {(0, 0, 4, 4)} | ({(4, 4, 1, 1)} if keeps_distractor else set())
    assert as_set(xy1, xy2) == expected


def test_pixel_tol_zero_iterates_to_fixed_points():
    d1, d2 = chain_pair()
    xy1, xy2, _ = extract_correspondences(d1, d2, torch.ones(8, 8), torch.ones(8, 8), pixel_tol=0)
    assert as_set(xy1, xy2) == {(7, 0, 6, 2), (0, 0, 4, 4)}


def symmetric_passes(shift_b=SHIFT):
    """Pass i->j (shift SHIFT) and pass j->i (other descriptors, shift ``shift_b``), with random confidences."""
    g = torch.Generator().manual_seed(11)
    confs = [torch.rand(H, W, generator=g) * 4 for _ in range(4)]
    (a1, a2), (b1, b2) = shifted_pair(0), shifted_pair(50, shift_b)
    return [PassDescriptors(a1, a2, confs[0], confs[1]), PassDescriptors(b1, b2, confs[2], confs[3])]


def pair_conf(p: PassDescriptors, pairs):
    return {(x1, y1, x2, y2): math.sqrt(float(p.conf_i[y1, x1]) * float(p.conf_j[y2, x2])) for x1, y1, x2, y2 in pairs}


def test_symmetric_union_deduplicated_first_pass_confidence():
    passes = symmetric_passes()
    xy_i, xy_j, conf = match_pair_symmetric(passes)
    from_1, from_2 = expected_shift_pairs()
    truth = from_1 | from_2
    assert xy_i.dtype == torch.int32 and xy_j.dtype == torch.int32 and conf.dtype == torch.float32
    assert len(xy_i) == len(truth) and as_set(xy_i, xy_j) == truth  # both passes find the same pairs once
    expected = pair_conf(passes[0], truth)  # pass i->j comes first
    got = {tuple(k): float(c) for k, c in zip(np.concatenate([xy_i, xy_j], 1).tolist(), conf)}
    for k, c in expected.items():
        assert got[k] == pytest.approx(c, rel=1e-6)


def test_symmetric_union_of_different_passes_keeps_each_pass_confidence():
    passes = symmetric_passes(shift_b=(1, 1))
    xy_i, xy_j, conf = match_pair_symmetric(passes)
    a = set().union(*expected_shift_pairs())
    b = set().union(*expected_shift_pairs((1, 1)))
    assert not a & b and as_set(xy_i, xy_j) == a | b
    expected = {**pair_conf(passes[0], a), **pair_conf(passes[1], b)}
    for k, c in zip(np.concatenate([xy_i, xy_j], 1).tolist(), conf.tolist()):
        assert c == pytest.approx(expected[tuple(k)], rel=1e-6)


def test_symmetric_confidence_threshold_and_border():
    passes = symmetric_passes()
    xy_i, xy_j, conf = match_pair_symmetric(passes)
    thr, border = 1.5, 6
    keep = ((conf >= thr) & (xy_i[:, 0] >= border) & (xy_i[:, 0] < W - border) & (xy_i[:, 1] >= border)
            & (xy_i[:, 1] < H - border) & (xy_j[:, 0] >= border) & (xy_j[:, 0] < W - border)
            & (xy_j[:, 1] >= border) & (xy_j[:, 1] < H - border))
    assert 0 < int(keep.sum()) < len(keep)
    fi, fj, fc = match_pair_symmetric(passes, MatchingConfig(min_conf=thr, border=border))
    assert as_set(fi, fj) == as_set(xy_i[keep], xy_j[keep])
    assert float(fc.min()) >= thr


def test_symmetric_single_pass_and_pixel_tol():
    passes = symmetric_passes()[:1]
    xy_i, xy_j, _ = match_pair_symmetric(passes, MatchingConfig(pixel_tol=5))
    assert as_set(xy_i, xy_j) == set().union(*expected_shift_pairs())


def test_bad_values_and_shapes_rejected():
    with pytest.raises(ValueError):
        MatchingConfig(subsample=0)
    with pytest.raises(ValueError):
        MatchingConfig(pixel_tol=-1)
    with pytest.raises(ValueError):
        match_pair_symmetric([])
    d1, d2 = shifted_pair()
    with pytest.raises(ValueError, match="dimensions differ"):
        fast_reciprocal_nn(d1, d2[..., :8])
    with pytest.raises(ValueError, match=r"\(H, W, D\)"):
        fast_reciprocal_nn(d1.reshape(-1, D), d2)
    with pytest.raises(ValueError, match="desc_conf2"):
        extract_correspondences(d1, d2, torch.ones(H, W), torch.ones(W, H))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_same_matches_on_cuda():
    passes = symmetric_passes(shift_b=(1, 1))
    cpu = match_pair_symmetric(passes)
    gpu = match_pair_symmetric([PassDescriptors(*(t.cuda() for t in p)) for p in passes])
    assert all(g.device.type == "cuda" for g in gpu)
    for c, g in zip(cpu, gpu):
        np.testing.assert_allclose(g.cpu().numpy(), c.numpy(), rtol=1e-6)
