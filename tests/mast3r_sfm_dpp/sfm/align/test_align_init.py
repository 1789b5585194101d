"""Canonical views, focal initialisation, spanning tree and Procrustes poses on exact data."""
from __future__ import annotations

import numpy as np
import pytest

from mast3r_sfm_dpp.sfm.align.canonical import (
    anchor_of_pixels,
    canonical_views,
    cell_index,
)
from mast3r_sfm_dpp.sfm.align.init import initial_poses, spanning_tree, weiszfeld_focal
from mast3r_sfm_dpp.sfm.align.metrics import pose_metrics
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.testing import BASE_FOCAL, SyntheticConfig, make_scene

H, W = 96, 128


@pytest.fixture(scope="module")
def clean():
    return make_scene(SyntheticConfig(width=W, height=H, n_images=5))


def _self_only(art: PairArtefact, scale_i: float, conf_i: float) -> PairArtefact:
    g = dict(art.geometry)
    g["pts_ii"] = g["pts_ii"] * scale_i
    g["conf_ii"] = np.full_like(g["conf_ii"], conf_i)
    return PairArtefact(art.image_i, art.image_j, art.hash_i, art.hash_j, art.shape_i, art.shape_j, art.probs,
                        art.score, geometry=g)


def test_canonical_view_is_the_weighted_mean_with_exact_relative_depths(clean):
    a, b = [x for x in clean.artefacts if x.image_i == "img_000.png"][:2]
    views = canonical_views([_self_only(a, 1.0, 3.0), _self_only(b, 1.3, 1.5)], subsample=8)
    v = views["img_000.png"]
    w1, w2 = 3.0 - 0.999, 1.5 - 0.999
    truth = clean.depth[0]
    assert np.allclose(v.depth, truth * (w1 + 1.3 * w2) / (w1 + w2), rtol=1e-5)
    assert np.allclose(v.conf, (w1**2 + w2**2) / (w1 + w2)) and v.n_pairs == 2
    assert "img_004.png" not in views  # only the given pairs contribute
    # slopes averaged over passes of different scale give the exact relative depths (equal weights)
    v = canonical_views([_self_only(a, 1.0, 2.0), _self_only(b, 1.3, 2.0)], subsample=8)["img_000.png"]
    ay, ax = anchor_of_pixels(H, W, 8)
    assert np.allclose(v.rel_depth, truth / truth[ay, ax], rtol=1e-5)


def test_cells_and_anchors():
    xy = np.array([[0, 0], [7, 7], [8, 0], [127, 95], [4, 12]])
    assert cell_index(xy, W, H, 8).tolist() == [0, 0, 1, 16 * 12 - 1, 16]
    ay, ax = anchor_of_pixels(H, W, 8)
    assert (ay[12, 4], ax[12, 4]) == (12, 4) and (ay[0, 0], ax[0, 0]) == (4, 4)


def test_weiszfeld_focal_recovers_the_true_focal(clean):
    pts = clean.artefacts[0].geometry["pts_ii"]
    assert weiszfeld_focal(pts, (W / 2, H / 2)) == pytest.approx(BASE_FOCAL * W / 512, rel=1e-5)
    flat = np.dstack([np.zeros((H, W, 2)), np.ones((H, W))])  # degenerate: clipped to 0.5 x f60
    assert weiszfeld_focal(flat + 1e-9, (W / 2, H / 2)) == pytest.approx(0.5 * W / (2 * np.tan(np.radians(30))))


def test_spanning_tree_keeps_strong_edges_and_starts_at_the_centre():
    edges = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 4), (1, 3)]
    weights = [10, 10, 10, 10, 1, 2]
    tree = spanning_tree(5, edges, weights)
    assert {frozenset(e) for e in tree} == {frozenset(e) for e in edges[:4]}
    assert tree[0][0] == 2 and [c for _, c in tree] == [1, 3, 0, 4]  # BFS from the middle of the chain
    with pytest.raises(ValueError, match="do not connect"):
        spanning_tree(4, [(0, 1), (2, 3)], [1, 1])


def test_procrustes_chain_recovers_the_cameras(clean):
    names = clean.names
    views = canonical_views(clean.artefacts)
    oriented = {}
    for a in clean.artefacts:
        i, j = names.index(a.image_i), names.index(a.image_j)
        oriented[(i, j)], oriented[(j, i)] = a, a.swapped()
    tree = spanning_tree(len(names), [k for k in oriented if k[0] < k[1]], [1.0] * (len(oriented) // 2))
    init = initial_poses(len(names), tree, oriented, [views[n] for n in names])
    c2w = np.repeat(np.eye(4)[None], len(names), 0)
    c2w[:, :3, :3], c2w[:, :3, 3] = init.rotation, init.center
    m = pose_metrics(c2w, clean.cam2world)
    assert m["ate_rel"] < 1e-5 and m["rre_max"] < 1e-3
    assert np.allclose(init.scale, 1.0, atol=1e-5)  # exact maps: every canonical scale agrees
