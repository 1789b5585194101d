"""The synthetic generator against the room's analytic geometry."""
from __future__ import annotations

import numpy as np
import pytest

from mast3r_sfm_dpp.core.geometry import pixel_grid, pixel_rays, transform_points
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

pytestmark = pytest.mark.slow  # minutes of CPU: the slow tier (pytest -m slow)

SMALL = dict(width=128, height=96, n_images=6)


def _by_pair(scene):
    return {(a.image_i, a.image_j): a for a in scene.artefacts}


def _reprojection(scene, art, c2w_j=None):
    """Pixel distance between xy_j and the projection of xy_i lifted with the true depth of image i."""
    i, j = scene.index([art.image_i, art.image_j])
    xy_i, xy_j = art.geometry["xy_i"], art.geometry["xy_j"]
    K = scene.K[i]
    world = transform_points(scene.cam2world[i], pixel_rays(K, xy_i) * scene.depth[i][xy_i[:, 1], xy_i[:, 0], None])
    cam = transform_points(np.linalg.inv(scene.cam2world[j] if c2w_j is None else c2w_j), world)
    uv = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]
    return np.linalg.norm(uv - xy_j, axis=1)


def test_clean_maps_lie_on_the_room_and_agree_across_views():
    scene = make_scene(SyntheticConfig(**SMALL))
    half = np.array([6.0, 3.0, 6.0])
    for art in scene.artefacts:
        i, j = scene.index([art.image_i, art.image_j])
        g = art.geometry
        world = transform_points(scene.cam2world[i], g["pts_ii"].astype(np.float64))
        assert np.allclose(np.max(np.abs(world) / half, axis=-1), 1.0, atol=1e-5)  # on a wall
        grid = pixel_grid(96, 128, art.partner_stride)
        partner = transform_points(scene.cam2world[i], g["pts_ji"].astype(np.float64))
        own = transform_points(scene.cam2world[j], g["pts_jj"][grid[..., 1], grid[..., 0]].astype(np.float64))
        assert np.abs(partner - own).max() < 1e-4
        assert _reprojection(scene, art).max() < 1.0  # only the rounding (on either side)
        assert g["conf_ii"].min() >= 1.0 and len(g["xy_i"]) >= 20


def test_noise_presets_corrupt_as_specified():
    clean = _by_pair(make_scene(SyntheticConfig(**SMALL)))
    noisy_scene = make_scene(SyntheticConfig(**SMALL, preset="hard"))
    noisy = _by_pair(noisy_scene)
    art = noisy[("img_000.png", "img_001.png")]
    err = _reprojection(noisy_scene, art)
    assert np.mean(err > 20) == pytest.approx(0.25, abs=0.05)  # outliers: uniformly random pixels
    assert 1.0 < np.median(err[err < 20]) < 3.0  # 1.5 px Gaussian noise, then rounding
    ratio = noisy[("img_000.png", "img_001.png")].geometry["pts_ii"][..., 2] / \
        clean[("img_000.png", "img_001.png")].geometry["pts_ii"][..., 2]
    assert 0.02 < np.std(ratio / np.median(ratio)) < 0.1  # multiplicative depth noise of ~5 %


def test_doppelganger_edges_come_from_a_rotated_room():
    scene = make_scene(SyntheticConfig(**SMALL, doppelgangers=1))
    (ni, nj), = scene.doppelganger_pairs
    art = _by_pair(scene)[(ni, nj)]
    assert art.score < 0.5
    i, j = scene.index([ni, nj])
    assert np.median(_reprojection(scene, art)) > 20  # inconsistent with the true cameras
    best = min(np.median(_reprojection(scene, art, G @ scene.cam2world[j]))
               for G in _quarter_turns())
    assert best <= 0.5  # consistent with camera j seeing a copy of the room turned about the vertical


def _quarter_turns():
    for q in (1, 2, 3):
        c, s = np.cos(q * np.pi / 2), np.sin(q * np.pi / 2)
        G = np.eye(4)
        G[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        yield G


def test_deterministic_and_pairs_independent_of_each_other():
    a = make_scene(SyntheticConfig(**SMALL, preset="mild"))
    b = make_scene(SyntheticConfig(**SMALL, preset="mild", doppelgangers=2, zero_match_pair=True))
    pa, pb = _by_pair(a), _by_pair(b)
    assert set(pa) < set(pb) and len(pb) == len(pa) + 3
    for key, art in pa.items():
        for name, arr in art.geometry.items():
            assert np.array_equal(arr, pb[key].geometry[name]), (key, name)
    (zi, zj), = b.zero_match_pairs
    assert pb[(zi, zj)].num_matches == 0 and pb[(zi, zj)].has_geometry


def test_components_isolated_image_scale_and_store(tmp_path):
    cfg = dict(SMALL, components=2, isolated_image=True)
    scene = make_scene(SyntheticConfig(**cfg))
    group = dict(zip(scene.names, scene.group))
    assert all(group[a.image_i] == group[a.image_j] >= 0 for a in scene.artefacts)
    lonely = [n for n, g in group.items() if g == -1]
    assert len(lonely) == 1 and lonely[0] in scene.images
    assert all(lonely[0] not in (a.image_i, a.image_j) for a in scene.artefacts)
    big = make_scene(SyntheticConfig(**cfg, scale=20.0))
    for x, y in zip(scene.artefacts, big.artefacts):
        assert np.allclose(y.geometry["pts_ij"], 20 * x.geometry["pts_ij"], rtol=1e-5)
        assert np.array_equal(x.geometry["xy_i"], y.geometry["xy_i"])
    store = ArtefactStore(tmp_path)
    keys = scene.write(store)
    back = store.load(keys[0])
    assert np.array_equal(back.geometry["pts_ji"], scene.artefacts[0].geometry["pts_ji"])
    assert back.score == scene.artefacts[0].score
