"""Tracks, triangulation and the bundle adjuster against exact synthetic geometry (no network, no files)."""
from __future__ import annotations

import numpy as np
import pytest

from mast3r_sfm_dpp.core.geometry import rotation_about_axis
from mast3r_sfm_dpp.sfm.align import bundle
from mast3r_sfm_dpp.sfm.align.bundle import BundleOptions, BundleState, adjust
from mast3r_sfm_dpp.sfm.align.tracks import Tracks, build_tracks, triangulate, triangulation_angle


def _cameras(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera poses on an arc of radius 4 looking at the origin."""
    R, t = [], []
    for k in range(n):
        a = np.radians(-40 + 80 * k / max(n - 1, 1))
        c = np.array([4 * np.sin(a), rng.normal(0, 0.1), -4 * np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
        R.append(rot)
        t.append(-rot @ c)
    return np.array(R), np.array(t)


def _scene(n=5, points=300, seed=0, noise=0.0):
    rng = np.random.default_rng(seed)
    R, t = _cameras(n, rng)
    X = rng.uniform(-1.5, 1.5, (points, 3))
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    xc = np.einsum("nij,pj->npi", R, X) + t[:, None]
    uv = xc[..., :2] / xc[..., 2:] * 300.0 + [160, 120] + rng.normal(0, noise, xc[..., :2].shape)
    track = np.repeat(np.arange(points), n)
    image = np.tile(np.arange(n), points)
    obs = uv.transpose(1, 0, 2).reshape(-1, 2)
    tracks = Tracks(track=track, image=image, uv=obs, weight=np.ones(len(track)), source=np.arange(len(track)),
                    num_tracks=points)
    depth = xc[..., 2].T.ravel()
    return R, t, X, np.repeat(K[None], n, 0), tracks, depth


def test_tracks_join_pixels_across_pairs_and_drop_inconsistent_ones():
    sizes = np.array([[10, 10]] * 3)
    # pixel (1,1) of image 0 matched to image 1 and image 2: one 3-view track
    # pixel (5,5) of image 0 matched to (2,2) and (6,6) of image 1: inconsistent in image 1
    img_a = np.array([0, 0, 0, 0])
    uv_a = np.array([[1, 1], [1, 1], [5, 5], [5, 5]])
    img_b = np.array([1, 2, 1, 1])
    uv_b = np.array([[4, 4], [7, 7], [2, 2], [6, 6]])
    for merge_px in (0.0, 1.0, 3.0):
        t = build_tracks(img_a, uv_a, img_b, uv_b, np.ones(4), sizes, merge_px=merge_px, rule="components")
        assert t.num_tracks == 1  # the second lost both pixels of image 1, leaving one observation
        assert sorted(t.image.tolist()) == [0, 1, 2]
        got = {int(i): tuple(p) for i, p in zip(t.image, t.uv)}
        assert got == {0: (1.0, 1.0), 1: (4.0, 4.0), 2: (7.0, 7.0)}
    assert build_tracks(img_a[:0], uv_a[:0], img_b[:0], uv_b[:0], np.ones(0), sizes).num_tracks == 0


def test_tracks_merge_adjacent_pixels_of_one_image_at_their_weighted_mean():
    sizes = np.array([[10, 10]] * 3)
    # a chain 0 -> 1 -> 2 and the direct match 0 -> 2 land on neighbouring pixels of image 2
    img_a, uv_a = np.array([0, 1, 0]), np.array([[3, 3], [5, 4], [3, 3]])
    img_b, uv_b = np.array([1, 2, 2]), np.array([[5, 4], [7, 2], [8, 2]])
    conf = np.array([1.0, 1.0, 3.0])
    t = build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="components")
    assert t.num_tracks == 1 and sorted(t.image.tolist()) == [0, 1, 2]
    # pixel (7,2) carries confidence 1, pixel (8,2) confidence 3
    np.testing.assert_allclose(t.uv[t.image == 2], [[7.75, 2.0]])
    assert t.weight[t.image == 2] == pytest.approx(2.0)
    # the observation's source is the more confident pixel's match side (side b of match 2)
    assert t.source[t.image == 2] == [2 + 3]
    dropped = build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, merge_px=0.0, rule="components")
    assert sorted(dropped.image.tolist()) == [0, 1]


def _as_sets(t: Tracks) -> list[list]:
    """Each track as its sorted (image, pixel) observations."""
    return sorted(sorted((int(i), tuple(float(x) for x in t.uv[o])) for o, i in enumerate(t.image) if t.track[o] == k)
                  for k in range(t.num_tracks))


def test_star_tracks_take_one_hop_from_the_keypoint_with_most_matches():
    sizes = np.array([[10, 10]] * 5)
    # a chain (0,a) - (1,b) - (2,c), and c also matched in images 3 and 4: c has three matches, b two
    img_a, uv_a = np.array([0, 1, 2, 2]), np.array([[1, 1], [2, 2], [3, 3], [3, 3]])
    img_b, uv_b = np.array([1, 2, 3, 4]), np.array([[2, 2], [3, 3], [4, 4], [5, 5]])
    conf = np.array([1.0, 2.0, 3.0, 4.0])
    joined = build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="components")
    assert joined.num_tracks == 1 and sorted(joined.image.tolist()) == [0, 1, 2, 3, 4]
    t = build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="stars")
    # c's star holds its three neighbours; b keeps the match that c did not take
    assert _as_sets(t) == [[(0, (1.0, 1.0)), (1, (2.0, 2.0))],
                           [(1, (2.0, 2.0)), (2, (3.0, 3.0)), (3, (4.0, 4.0)), (4, (5.0, 5.0))]]
    hub = t.track[(t.image == 2)][0]
    in_hub = t.track == hub
    # the centre weighs the mean of its matches' confidences and points at its first match side (side a of match 2)
    assert t.weight[in_hub & (t.image == 2)] == pytest.approx(3.0)
    assert t.source[in_hub & (t.image == 2)] == [2] and t.source[in_hub & (t.image == 1)] == [1]
    assert t.weight[in_hub & (t.image == 4)] == pytest.approx(4.0)
    with pytest.raises(ValueError, match="unknown track rule"):
        build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="chains")


def test_auto_tracks_are_stars_where_most_keypoints_lie_in_spread_components():
    sizes = np.array([[12, 12]] * 4)
    # a consistent chain over four images (4 keypoints), and a component with two pixels of image 2, 2 px apart
    img_a, uv_a = np.array([0, 1, 2, 0, 0, 1]), np.array([[1, 1], [2, 2], [3, 3], [5, 5], [5, 5], [6, 6]])
    img_b, uv_b = np.array([1, 2, 3, 1, 2, 2]), np.array([[2, 2], [3, 3], [4, 4], [6, 6], [7, 7], [9, 9]])
    conf = np.array([1.0, 1.0, 1.0, 3.0, 3.0, 1.0])
    chain = [(0, (1.0, 1.0)), (1, (2.0, 2.0)), (2, (3.0, 3.0)), (3, (4.0, 4.0))]
    components = _as_sets(build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="components"))
    assert components == [chain, [(0, (5.0, 5.0)), (1, (6.0, 6.0))]]  # union-find drops the spread pixels
    stars = _as_sets(build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes, rule="stars"))
    assert [(0, (5.0, 5.0)), (1, (6.0, 6.0)), (2, (7.0, 7.0))] in stars and chain not in stars
    # 4 of 8 keypoints in the spread component: not more than half, so components
    assert _as_sets(build_tracks(img_a, uv_a, img_b, uv_b, conf, sizes)) == components
    # one more keypoint on the spread side (image 3 matched to image 1's pixel): 5 of 9, so stars
    more = (np.r_[img_a, 3], np.r_[uv_a, [[8, 8]]], np.r_[img_b, 1], np.r_[uv_b, [[6, 6]]], np.r_[conf, 1.0])
    assert _as_sets(build_tracks(*more, sizes)) == _as_sets(build_tracks(*more, sizes, rule="stars"))
    assert _as_sets(build_tracks(*more, sizes)) != _as_sets(build_tracks(*more, sizes, rule="components"))


def test_triangulation_is_exact_on_exact_projections():
    R, t, X, K, tracks, _ = _scene()
    np.testing.assert_allclose(triangulate(tracks, R, t, K), X, atol=1e-8)
    centers = -np.einsum("nji,nj->ni", R, t)
    angle = triangulation_angle(tracks, X, centers)
    assert np.all(angle > 20) and np.all(angle < 180)


def test_jacobians_match_finite_differences():
    R, t, X, K, tracks, depth = _scene(n=3, points=6, noise=2.0)
    st = BundleState(R, t, np.full(3, 0.1), np.log(K[:, 0, 0]), K[:, :2, 2].copy(), X + 0.01)
    opt = BundleOptions(depth_sigma=0.05, loss_scale=1e9)
    lin = bundle._Linearisation(st, tracks, np.log(depth) + 0.02, opt)
    eps = 1e-7
    for k in range(bundle.BLOCK):
        for cam in range(3):
            d = np.zeros((3, bundle.BLOCK))
            d[cam, k] = eps
            moved = bundle._Linearisation(bundle._apply(st, d, np.zeros_like(X)), tracks, np.log(depth) + 0.02, opt)
            num = (moved.residual - lin.residual) / eps
            ana = np.where((tracks.image == cam)[:, None], lin.Jc[:, :, k], 0.0)
            np.testing.assert_allclose(num[:, :2], ana[:, :2], atol=1e-4 * max(1.0, np.abs(ana).max()))


@pytest.mark.slow
@pytest.mark.parametrize("intrinsics", ["fixed", "shared", "per_image"])
def test_adjustment_recovers_the_truth_from_perturbed_cameras_and_points(intrinsics):
    R, t, X, K, tracks, depth = _scene(seed=1)
    rng = np.random.default_rng(2)
    R0 = np.array([rotation_about_axis(rng.normal(size=3), np.radians(1.0)) @ r for r in R])
    R0[0] = R[0]
    t0 = t + np.r_[[0, 0, 0], rng.normal(0, 0.05, (len(t) - 1) * 3)].reshape(-1, 3)
    focal0 = np.log(K[:, 0, 0] * (1.02 if intrinsics != "fixed" else 1.0))
    st = BundleState(R0, t0, np.zeros(len(R)), focal0, K[:, :2, 2].copy(), X + rng.normal(0, 0.05, X.shape))
    # per-image principal points would trade against the rotations (a near-ambiguity of a narrow arc): held
    opt = BundleOptions(intrinsics=intrinsics, focal_sigma=1e4, pp_sigma=1e4, max_iterations=50,
                        function_tolerance=1e-12, optimize_pp=intrinsics != "per_image")
    out, report = adjust(st, tracks, None, np.array([[320, 240]] * len(R), float), opt)
    assert report.cost_end < 1e-8 * report.cost_start
    err, _ = out.reprojection_errors(tracks)
    assert err.max() < 1e-4
    # the root is held, so with exact data everything returns to the truth up to the scale gauge
    scale = np.linalg.norm(out.centers[1] - out.centers[0]) / np.linalg.norm(
        (-np.einsum("nji,nj->ni", R, t))[1] - (-np.einsum("nji,nj->ni", R, t))[0])
    np.testing.assert_allclose(out.rotation, R, atol=1e-6)
    np.testing.assert_allclose(out.points, X * scale + (1 - scale) * (-R[0].T @ t[0]), atol=1e-5)
    np.testing.assert_allclose(np.exp(out.log_focal), K[:, 0, 0], rtol=1e-6)


def test_depth_prior_fixes_the_scale_and_pulls_towards_the_point_maps():
    R, t, X, K, tracks, depth = _scene(seed=3, noise=0.3)
    rng = np.random.default_rng(4)
    st = BundleState(R.copy(), t * 1.1, np.zeros(len(R)), np.log(K[:, 0, 0]), K[:, :2, 2].copy(), X * 1.1)
    st.translation[0] = t[0]
    opt = BundleOptions(intrinsics="fixed", depth_sigma=0.01, max_iterations=50)
    log_depth = np.log(depth) + rng.normal(0, 0.002, len(depth))
    out, _ = adjust(st, tracks, log_depth, np.array([[320, 240]] * len(R), float), opt)
    # the root's depth scale is held at 0, so the scene returns to the point maps' scale
    centers = -np.einsum("nji,nj->ni", R, t)
    np.testing.assert_allclose(out.centers, centers, atol=0.01 * np.ptp(centers, 0).max())
    assert np.abs(out.log_scale).max() < 0.01


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["fixed", "prior"])
def test_known_poses_put_the_component_in_the_users_frame(mode):
    """Half the cameras of a synthetic arc given with their true poses in a shifted, rotated, scaled world: the
    aligned component lands in that world, the given poses are kept (fixed) or nearly (prior), and the other
    cameras follow them."""
    from dataclasses import replace as dc_replace

    from mast3r_sfm_dpp.sfm.align.component import align_component
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig
    from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

    scene = make_scene(SyntheticConfig(n_images=6, width=128, height=96, preset="mild", graph="swin-2-noncyclic"))
    world = np.eye(4)
    world[:3, :3] = rotation_about_axis(np.array([0.3, 1.0, 0.2]), 0.7)
    world[:3, 3] = [5.0, -2.0, 1.0]
    truth = {}
    for k, name in enumerate(scene.names):
        c2w = world @ scene.cam2world[k]
        c2w[:3, 3] = world[:3, 3] + 3.0 * (world[:3, :3] @ scene.cam2world[k][:3, 3])
        truth[name] = c2w
    known = scene.names[::2]
    images = {n: dc_replace(m, cam2world=truth[n] if n in known else None) for n, m in scene.images.items()}
    cfg = AlignConfig(fine_solver="ba", known_poses=mode, niter1=150)
    comp = align_component(scene.artefacts, images, cfg, progress=False)
    got = {im.name: im.cam2world for im in comp.images}
    spread = np.ptp(np.stack([truth[n][:3, 3] for n in scene.names]), 0).max()
    for name in scene.names:
        err = np.linalg.norm(got[name][:3, 3] - truth[name][:3, 3]) / spread
        rot = np.degrees(np.arccos(np.clip((np.trace(got[name][:3, :3].T @ truth[name][:3, :3]) - 1) / 2, -1, 1)))
        if name in known and mode == "fixed":
            assert err < 1e-9 and rot < 1e-6
        else:
            assert err < 0.05 and rot < 2.0, (name, err, rot)


def test_a_focal_prior_pulls_the_focal_to_its_value():
    """Each image's focal goes to the centre of its (strong) prior: image 1's is the truth (an EXIF-like focal),
    the others' their 5 % wrong start, against which the exact reprojections pull."""
    R, t, X, K, tracks, _ = _scene(seed=5)
    n = len(R)
    start = np.log(K[:, 0, 0] * 1.05)
    st = BundleState(R.copy(), t.copy(), np.zeros(n), start, K[:, :2, 2].copy(), X.copy())
    center = start.copy()
    center[1] = np.log(K[1, 0, 0])
    sigma = np.full(n, 1e-6)
    opt = BundleOptions(intrinsics="per_image", optimize_pp=False, focal_prior=(center, sigma), max_iterations=30)
    out, _ = adjust(st, tracks, None, np.array([[320, 240]] * n, float), opt)
    f = np.exp(out.log_focal)
    assert abs(f[1] / K[1, 0, 0] - 1) < 1e-4
    np.testing.assert_allclose(f[[0, 2, 3, 4]], K[[0, 2, 3, 4], 0, 0] * 1.05, rtol=1e-4)


@pytest.mark.slow
def test_open_ring_bundle_adjustment_beats_colmap_on_the_same_matches(tmp_path):
    """The 16-camera open 'mild' ring at 256x192 (examples/benchmarks/cameras.py): the bundle adjustment's cameras
    against the truth, and against COLMAP's incremental mapper on the same kept pairs and matches (seed 0). The
    bounds hold over seeds 0-4 with a margin (measured: ours ATE_rel 0.79, 0.67, 0.84, 0.63, 0.71 %; COLMAP 1.13,
    1.04, 1.16, 2.23, 1.51 %; ratio 0.28-0.72)."""
    pytest.importorskip("pycolmap")
    from mast3r_sfm_dpp.integrations.colmap.backend import ColmapAligner, ColmapBackendConfig
    from mast3r_sfm_dpp.sfm.align.component import align_scene
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig
    from mast3r_sfm_dpp.sfm.filter import filter_graph
    from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

    scene = make_scene(SyntheticConfig(n_images=16, span_deg=337.5, graph="swin-3-noncyclic", preset="mild",
                                       width=256, height=192))
    graph = filter_graph(scene.artefacts, images=scene.names)
    ours = align_scene(scene.artefacts, graph, scene.images, AlignConfig(fine_solver="ba"), progress=False)
    colmap = ColmapAligner(tmp_path, ColmapBackendConfig(num_threads=1))(scene.artefacts, graph, scene.images,
                                                                         AlignConfig())
    ate = {name: scene.evaluate(max(r.components, key=lambda c: len(c.images)))["ate_rel"]
           for name, r in (("ours", ours), ("colmap", colmap))}
    print("\nATE_rel:", ate)
    assert len(ours.components[0].images) == 16
    assert ate["ours"] < 0.011
    assert ate["ours"] < 0.85 * ate["colmap"]


def test_depth_cells_cap_the_weight_of_an_images_depth_prior():
    """With ``depth_cells`` c, an image's N depth residuals shrink by sqrt(N / c): together they weigh as c."""
    R, t, X, K, tracks, depth = _scene(n=3, points=40, seed=6)
    st = BundleState(R, t, np.zeros(3), np.log(K[:, 0, 0]), K[:, :2, 2].copy(), X)
    log_depth = np.log(depth) + 0.01
    full = bundle._Linearisation(st, tracks, log_depth, BundleOptions(depth_sigma=0.05))
    capped = bundle._Linearisation(st, tracks, log_depth, BundleOptions(depth_sigma=0.05, depth_cells=10))
    ratio = capped.residual[:, 2] / full.residual[:, 2]
    np.testing.assert_allclose(ratio, np.sqrt(10 / 40), rtol=0.02)  # (the Cauchy weights differ slightly)


@pytest.mark.parametrize("kwargs", [dict(fine_solver="adam"), dict(level="coarse"), dict(niter2=0)])
def test_known_poses_without_a_bundle_adjustment_are_refused(kwargs):
    """Known poses are applied by the bundle adjustment: a configuration that would skip it says so up front."""
    from mast3r_sfm_dpp.core.errors import UserError
    from mast3r_sfm_dpp.sfm.align.config import AlignConfig

    with pytest.raises(UserError, match="known poses"):
        AlignConfig(**{"fine_solver": "ba", "known_poses": "fixed", **kwargs})
