"""Dense outputs on a box room with exact depth maps: clean-up against injected floaters, TSDF mesh of the box,
depth map files, and what export_reconstruction writes and removes."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.dense.clean import clean_images, inconsistent_masks
from mast3r_sfm_dpp.sfm.dense.depth_maps import read_depth_map
from mast3r_sfm_dpp.sfm.dense.marching import CORNER_OFFSETS, marching_tetrahedra
from mast3r_sfm_dpp.sfm.dense.tsdf import fuse_tsdf
from mast3r_sfm_dpp.sfm.export.ply import read_ply
from mast3r_sfm_dpp.sfm.export.writer import export_reconstruction
from mast3r_sfm_dpp.sfm.layout import OutputLayout, depth_map_stem
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

W, H = 64, 48
CONFIG = SyntheticConfig(n_images=12, width=W, height=H, span_deg=360, graph="swin-1", stride=4, min_matches=10)
HALF = np.array(CONFIG.room) / 2
THRESHOLD = 1.5
FLOATER_CONF = 1.6  # above the export threshold: without the clean-up every floater reaches points.ply


@pytest.fixture(scope="module")
def room():
    """12 cameras on a full ring inside the 12 x 6 x 12 m box room, exact depths, confidence 2..5."""
    scene = make_scene(CONFIG)
    rng = np.random.default_rng(7)
    return [RegisteredImage(name, scene.cam2world[k], scene.K[k], (W, H), depth=scene.depth[k].astype(np.float32),
                            depth_conf=rng.uniform(2, 5, (H, W)).astype(np.float32), colors=scene.images[name].colors)
            for k, name in enumerate(scene.names)]


def _with_floaters(room, fraction=0.04, seed=3, pull=(0.3, 0.8)):
    """The room with floaters in the even images: random pixels pulled to ``pull`` (default 30-80 %) of their depth,
    confidence 1.6."""
    rng = np.random.default_rng(seed)
    images, floaters = [], []
    for k, im in enumerate(room):
        mask = (rng.random((H, W)) < fraction) if k % 2 == 0 else np.zeros((H, W), bool)
        depth, conf = im.depth.copy(), im.depth_conf.copy()
        depth[mask] *= rng.uniform(*pull, mask.sum()).astype(np.float32)
        conf[mask] = FLOATER_CONF
        images.append(RegisteredImage(im.name, im.cam2world, im.K, im.size, depth=depth, depth_conf=conf,
                                      colors=im.colors))
        floaters.append(mask)
    return images, floaters


def _box_exit(origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Ray parameter where rays ``origin + s * direction`` leave the room (origin inside)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(direction > 0, (HALF - origin) / direction,
                     np.where(direction < 0, (-HALF - origin) / direction, np.inf))
    return s.min(-1)


def _clearly_seen_through(point: np.ndarray, viewers: list[RegisteredImage], margin: float = 1.1) -> np.ndarray:
    """Ground truth: which (N, 3) points some viewer sees inside its image with the wall > 10 % farther behind."""
    seen = np.zeros(len(point), bool)
    for view in viewers:
        z, u, v = view.project(point)
        inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        exit_s = _box_exit(view.center, point - view.center)  # 1 = the point itself
        seen |= inside & (exit_s > margin)
    return seen


def test_clean_up_removes_the_floaters_another_view_sees_through_and_keeps_the_surface(room):
    images, floaters = _with_floaters(room)
    masks = inconsistent_masks(images)
    removed_surface = sum(int((m & ~f).sum()) for m, f in zip(masks, floaters))
    assert removed_surface == 0  # exact depths: no surface point is in front of another view's surface
    clean_views = images[1::2]  # the odd images have no floater in their depth maps
    expected, removed, total = 0, 0, 0
    for im, m, f in zip(images, masks, floaters):
        if not f.any():
            continue
        truth = _clearly_seen_through(im.world_points()[f], [v for v in clean_views if v.name != im.name])
        assert m[f][truth].all()  # every floater that a clean view clearly sees through is gone
        expected += int(truth.sum())
        removed += int(m[f].sum())
        total += int(f.sum())
    assert total > 300 and expected > 0.85 * total and removed >= expected
    # the cleaned confidences are what points.ply filters on
    cleaned, count = clean_images(images)
    assert count == sum(int(m.sum()) for m in masks)
    for im, m in zip(cleaned, masks):
        assert (im.depth_conf[m] == 0).all()


def test_clean_up_needs_a_more_confident_witness_and_a_clear_gap(room):
    images, floaters = _with_floaters(room)
    # equal confidence everywhere: a floater is no less confident than the view that sees through it
    flat = [RegisteredImage(im.name, im.cam2world, im.K, im.size, depth=im.depth, depth_conf=np.full((H, W), 3.0))
            for im in images]
    assert not any(m.any() for m in inconsistent_masks(flat))
    # a larger tolerance asks for a clearer gap: it removes a subset, and fewer
    strict, loose = inconsistent_masks(images), inconsistent_masks(images, tolerance=0.3)
    assert all((b & ~a).sum() == 0 for a, b in zip(strict, loose))
    assert 0 < sum(int(b.sum()) for b in loose) < sum(int(a.sum()) for a in strict)
    # the default margin is fine (official 0.001): floaters only 1 % in front of the surface are mostly caught
    # (measured 623 of 802), which a 1 % margin does not do (21 of 802); no surface point is removed either way
    shallow, shallow_floaters = _with_floaters(room, pull=(0.99, 0.99))
    total = sum(int(f.sum()) for f in shallow_floaters)

    def caught(masks, floater=True):
        return sum(int((m & (f if floater else ~f)).sum()) for m, f in zip(masks, shallow_floaters))

    default, coarse = inconsistent_masks(shallow), inconsistent_masks(shallow, tolerance=0.01)
    assert caught(default) > 0.6 * total and caught(coarse) < 0.1 * total
    assert caught(default, floater=False) == caught(coarse, floater=False) == 0
    # images without depth are skipped, images without confidence drop nothing and are kept whole
    bare = [RegisteredImage("nodepth", images[0].cam2world, images[0].K, (W, H)), images[0],
            RegisteredImage(images[2].name, images[2].cam2world, images[2].K, (W, H), depth=images[2].depth)]
    masks = inconsistent_masks(bare)
    assert masks[0] is None and not masks[2].any()


def test_export_writes_the_cleaned_points_and_can_keep_them_all(room, tmp_path):
    images, floaters = _with_floaters(room)
    comp = AlignedComponent(images, SparsePoints(np.zeros((0, 3)), np.zeros((0, 3))))
    recon = Reconstruction([comp])
    masks = inconsistent_masks(images)
    export_reconstruction(recon, tmp_path / "clean", None, conf_threshold=THRESHOLD, viewer=False)
    export_reconstruction(recon, tmp_path / "raw", None, conf_threshold=THRESHOLD, viewer=False, clean_depth=False)
    cleaned = read_ply(OutputLayout(tmp_path / "clean").component(0).points_ply)
    raw = read_ply(OutputLayout(tmp_path / "raw").component(0).points_ply)
    assert len(raw) == H * W * len(images)  # every floater passes the confidence filter on its own
    assert len(cleaned) == len(raw) - sum(int(m.sum()) for m in masks)
    surface = np.max(np.abs(cleaned.xyz) / HALF, axis=1)
    n_floaters = sum(int(f.sum()) for f in floaters)
    assert (surface < 0.999).sum() <= 0.15 * n_floaters  # floaters left: those no clean view sees through
    assert (np.abs(surface - 1) < 1e-4).sum() == H * W * len(images) - n_floaters  # the whole surface is kept


def test_marching_tetrahedra_mesh_of_a_sphere_is_closed_accurate_and_outward():
    n = 30
    grid = np.stack(np.meshgrid(*[np.arange(n - 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    centre, radius = np.array([14.3, 14.6, 13.9]), 9.7
    values = np.linalg.norm(grid[:, None, :] + CORNER_OFFSETS[None] - centre, axis=-1) - radius
    vertices, faces = marching_tetrahedra(grid, values)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2
    assert np.abs(np.linalg.norm(vertices - centre, axis=1) - radius).max() < 0.05
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * radius ** 3, rel=0.01)  # > 0: normals point outwards
    values[:5] = np.nan  # cells with an undefined corner are skipped
    assert len(marching_tetrahedra(grid, values)[1]) == len(faces)


def test_tsdf_reproduces_the_box_room(room):
    voxel = 0.2
    mesh = fuse_tsdf(room, voxel, THRESHOLD)
    assert mesh.voxel == voxel and len(mesh.faces) > 10_000
    v = mesh.vertices.astype(np.float64)
    to_wall = np.min(HALF - np.abs(v), axis=1)  # distance to the nearest wall (negative outside)
    assert np.abs(to_wall).max() < voxel  # every vertex within a voxel of the true surface
    assert np.abs(to_wall).mean() < 0.2 * voxel
    np.testing.assert_allclose(v.min(0), -HALF, atol=voxel)  # extent: the whole room, no more
    np.testing.assert_allclose(v.max(0), HALF, atol=voxel)
    # every wall point some camera saw has the mesh within a voxel
    from scipy.spatial import cKDTree

    seen = np.concatenate([im.world_points()[::3, ::3].reshape(-1, 3) for im in room])
    gap, _ = cKDTree(v).query(seen)
    assert np.quantile(gap, 0.99) < voxel
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    facing = (tm.face_normals * -tm.triangles_center).sum(1) > 0  # towards the cameras near the centre
    assert facing.mean() > 0.97
    assert mesh.colors.shape == (len(v), 3) and len(np.unique(mesh.colors, axis=0)) >= 6  # the wall colours


def test_tsdf_coarsens_a_voxel_too_fine_for_the_budget(room, caplog):
    mesh = fuse_tsdf(room[:3], 0.05, THRESHOLD, max_band_voxels=200_000)
    assert mesh.voxel > 0.05 and "too fine" in caplog.text
    assert len(mesh.faces) > 0


def test_depth_maps_mesh_files_and_their_removal(room, tmp_path):
    images = list(room[:4])
    images[1] = RegisteredImage("sub/dir/b.png", images[1].cam2world, images[1].K, (W, H), depth=images[1].depth,
                                depth_conf=images[1].depth_conf, colors=images[1].colors)
    recon = Reconstruction([AlignedComponent(images, SparsePoints(np.zeros((0, 3)), np.zeros((0, 3))))])
    export_reconstruction(recon, tmp_path, None, conf_threshold=3.0, viewer=False, tsdf_voxel=0.25)
    comp = OutputLayout(tmp_path).component(0)
    assert comp.depth_npz("sub/dir/b.png").name == "sub__dir__b.png.npz" == depth_map_stem("sub/dir/b.png") + ".npz"
    points = read_ply(comp.points_ply)
    lifted = []
    for im in images:
        dm = read_depth_map(comp.depth_npz(im.name))
        assert dm.name == im.name and dm.depth.shape == dm.confidence.shape == dm.kept.shape == (H, W)
        assert dm.depth.dtype == np.float32 and dm.kept.dtype == bool and dm.conf_threshold == 3.0
        np.testing.assert_array_equal(dm.depth, im.depth)
        np.testing.assert_array_equal(dm.confidence, im.depth_conf)
        np.testing.assert_array_equal(dm.K, im.K)
        np.testing.assert_array_equal(dm.cam2world, im.cam2world)
        np.testing.assert_array_equal(dm.kept, im.depth_conf > 3.0)  # nothing seen through in the clean room
        lifted.append(dm.to_image().dense_points()[dm.kept])
        preview = Image.open(comp.depth_png(im.name))
        assert preview.size == (2 * W, H) and preview.mode == "RGB"
    np.testing.assert_allclose(np.concatenate(lifted), points.xyz, atol=1e-5)  # the maps give back points.ply
    for path in (comp.mesh_ply, comp.mesh_glb):
        assert path.is_file()
    ply = trimesh.load(comp.mesh_ply)
    assert len(ply.faces) > 0 and np.abs(np.min(HALF - np.abs(ply.vertices), axis=1)).max() < 0.25
    glb = trimesh.load(comp.mesh_glb)
    assert len(glb.geometry) == 1
    # a re-export without mesh, then sparse only, removes what it no longer writes
    export_reconstruction(recon, tmp_path, None, conf_threshold=3.0, viewer=False, depth_maps=True)
    assert not comp.mesh_ply.exists() and not comp.mesh_glb.exists()
    assert len(list(comp.depth_dir.glob("*.npz"))) == 4
    export_reconstruction(Reconstruction([AlignedComponent(images[:2], recon.components[0].sparse)]), tmp_path,
                          None, viewer=False)
    assert sorted(p.name for p in comp.depth_dir.iterdir()) == sorted(
        f"{depth_map_stem(im.name)}.{ext}" for im in images[:2] for ext in ("npz", "png"))
    export_reconstruction(recon, tmp_path, None, viewer=False, sparse_only=True, tsdf_voxel=0.25)
    assert not comp.depth_dir.exists() and not comp.mesh_ply.exists() and not comp.points_ply.exists()


def test_an_empty_tsdf_mesh_is_a_warning_not_a_crash(room, tmp_path, caplog):
    """No pixel above the threshold: the fusion finds no surface, the export warns and writes no mesh."""
    recon = Reconstruction([AlignedComponent(list(room[:2]), SparsePoints(np.zeros((0, 3)), np.zeros((0, 3))))])
    export_reconstruction(recon, tmp_path, None, conf_threshold=10.0, viewer=False, tsdf_voxel=0.25)
    comp = OutputLayout(tmp_path).component(0)
    assert "found no surface" in caplog.text
    assert not comp.mesh_ply.exists() and not comp.mesh_glb.exists() and comp.points_ply.is_file()
