"""Issue 15 at test size: loop closure with a global initialisation, streaming from a store, the
alignment cache (rerun after a crash in export, invalidation, corrupt files), the fine stage on exact data
and on a small-baseline ring."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mast3r_sfm_dpp.core.geometry import rotation_angle_deg
from mast3r_sfm_dpp.sfm.align import component
from mast3r_sfm_dpp.sfm.align.cache import AlignCache, component_key
from mast3r_sfm_dpp.sfm.align.component import (
    align_component,
    align_component_levels,
    align_scene,
)
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.source import StoredArtefacts
from mast3r_sfm_dpp.sfm.filter import filter_graph
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

pytestmark = pytest.mark.usefixtures("one_thread")

FAST = dict(niter1=150, niter2=60)


def _closure_error(scene, comp) -> tuple[float, float]:
    """Rotation (degrees) and relative translation error of the pose of the last camera seen from the first,
    against the truth: the two ends of the loop."""
    names = comp.names
    a, b = names.index(scene.names[0]), names.index(scene.names[-1])
    est = [comp.images[k].cam2world for k in (a, b)]
    gt = [scene.cam2world[k] for k in (0, len(scene.names) - 1)]
    rel_e, rel_g = np.linalg.inv(est[0]) @ est[1], np.linalg.inv(gt[0]) @ gt[1]
    rot = float(rotation_angle_deg(rel_e[:3, :3].T @ rel_g[:3, :3]))
    scale = np.linalg.norm(gt[1][:3, 3] - gt[0][:3, 3]) / np.linalg.norm(est[1][:3, 3] - est[0][:3, 3])
    trans = float(np.linalg.norm(scale * rel_e[:3, 3] - rel_g[:3, 3]) / np.linalg.norm(rel_g[:3, 3]))
    return rot, trans


@pytest.fixture(scope="module")
def loop48():
    """48 cameras on a 360-degree ring, retrieval graph (neighbours across the seam too), mild noise
    with 25 % outlier matches, 96x72 images."""
    return make_scene(SyntheticConfig(n_images=48, span_deg=360.0, graph="retrieval-20-10", width=96, height=72,
                                      preset="mild", outlier_frac=0.25, dtype="float16"))


@pytest.mark.slow
def test_48_camera_loop_closes(loop48):
    scene = loop48
    assert any({scene.names.index(a.image_i), scene.names.index(a.image_j)} == {0, 47} for a in scene.artefacts)
    comp = align_component(scene.artefacts, scene.images, AlignConfig(level="coarse", niter1=200), progress=False)
    m = scene.evaluate(comp)
    rot, trans = _closure_error(scene, comp)
    print(f"\n48-camera loop: ATE_rel {m['ate_rel']:.4f}, RRE med {m['rre_med']:.3f} max {m['rre_max']:.3f} deg, "
          f"closure {rot:.3f} deg / {trans:.3f}; init {comp.stats['init']}")
    assert comp.stats["init"] == "global" and comp.stats["stage"] == "coarse"
    # bounds with margin over seeds 0-4 (measured: ATE_rel 0.021-0.025, RRE max 1.16-1.44 deg, closure
    # 0.08-0.50 deg / 0.033-0.133; the first poses: global 0.023-0.025 vs tree 0.13-0.19 ATE_rel)
    assert m["ate_rel"] < 0.04 and m["rre_max"] < 2.5
    assert rot < 1.0 and trans < 0.2  # the two ends of the loop agree


@pytest.mark.slow
def test_global_init_beats_the_spanning_tree_chain(loop48):
    scene = loop48
    errors = {}
    for init in ("global", "tree"):
        comp = align_component(scene.artefacts, scene.images, AlignConfig(level="coarse", niter1=0, init=init),
                               progress=False)
        errors[init] = scene.evaluate(comp)["ate_rel"]
    print("\nATE_rel of the first poses:", errors)
    assert errors["global"] < errors["tree"]


@pytest.mark.slow
def test_streamed_from_a_store_equals_in_memory(tmp_path):
    cfg = SyntheticConfig(n_images=6, width=64, height=48, preset="mild", graph="swin-2", span_deg=180)
    memory = make_scene(cfg)
    stored = make_scene(cfg, store=ArtefactStore(tmp_path))
    assert isinstance(stored.artefacts, StoredArtefacts) and len(stored.artefacts) == len(memory.artefacts)
    a = align_component(memory.artefacts, memory.images, AlignConfig(**FAST), progress=False)
    b = align_component(stored.artefacts, stored.images, AlignConfig(**FAST), progress=False)
    for x, y in zip(a.images, b.images):
        assert np.array_equal(x.cam2world, y.cam2world) and np.array_equal(x.depth, y.depth)


@pytest.mark.slow
@pytest.mark.parametrize("scene_cfg", [dict(n_images=12, span_deg=360.0, graph="swin-2", width=192, height=144),
                                       dict(n_images=8, span_deg=105.0, width=192, height=144)])
def test_fine_stage_never_worsens_its_objective_and_says_what_it_did(scene_cfg):
    scene = make_scene(SyntheticConfig(**scene_cfg))
    res = align_component_levels(scene.artefacts, scene.images, AlignConfig(niter2=100), ["coarse", "refine"],
                                 progress=False)
    st = res["refine"].stats
    print(f"\nexact scene {scene_cfg}: fine objective {st['fine_objective_start']:.6g} -> "
          f"{st['fine_objective_end']:.6g} ({st['fine_iters']} iterations), stage {st['stage']}")
    assert st["fine_objective_end"] <= st["fine_objective_start"]
    assert st["stage"] == ("refine" if st["fine_kept"] else "coarse") and res["coarse"].stats["stage"] == "coarse"
    if not st["fine_kept"]:
        for a, b in zip(res["refine"].images, res["coarse"].images):
            assert np.array_equal(a.cam2world, b.cam2world)
    m = scene.evaluate(res["refine"])
    assert m["ate_rel"] < 5e-3 and m["rre_max"] < 0.3 and m["focal_max"] < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_small_baseline_ring_keeps_its_epipolar_information(seed):
    """48 cameras 7.5 degrees apart on a 360-degree ring, non-cyclic window graph (no loop edge), mild
    noise, 96x72: a few pixels of parallax per pair, which the former one-focal epipolar discount of the
    fine stage mostly threw away. Seed 0, default config: ATE_rel 0.0360 before, 0.0272 with the
    parallax weight (seeds 1, 2: 0.0390 / 0.0418 before, 0.0322 / 0.0319 after). At 24-32 cameras the
    two are within noise of each other (32: 0.033-0.037 before, 0.033-0.035 after), hence 48.

    The bound holds over seeds 0-4, all five in the slow tier (measured with the default bundle-adjustment fine
    stage: 0.0418, 0.0286, 0.0244, 0.0351, 0.0310; with the Adam stage: 0.0272, 0.0322, 0.0319, 0.0310, 0.0446),
    so one seed alone no longer tells the former discount from the parallax weight: it catches a breakdown of the
    fine stage on small baselines, not a few per cent of accuracy."""
    scene = make_scene(SyntheticConfig(n_images=48, span_deg=360.0, graph="swin-3-noncyclic", width=96, height=72,
                                       preset="mild", dtype="float16", seed=seed))
    comp = align_component(scene.artefacts, scene.images, AlignConfig(), progress=False)
    m = scene.evaluate(comp)
    print(f"\n48-camera ring, swin-3-noncyclic, seed {seed}: ATE_rel {m['ate_rel']:.4f}, "
          f"RRE med {m['rre_med']:.3f} deg")
    assert comp.stats["stage"] == "refine"
    assert m["ate_rel"] < 0.05


# ---------------------------------------------------------------------------------------- cache
@pytest.fixture(scope="module")
def small():
    return make_scene(SyntheticConfig(n_images=5, width=64, height=48, preset="mild", graph="swin-2", span_deg=150,
                                      components=2, isolated_image=True))


def _count_optimisations(monkeypatch) -> list:
    calls = []
    real = component._coarse

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(component, "_coarse", counting)
    return calls


@pytest.mark.slow
def test_rerun_after_a_crash_in_export_does_not_optimise_again(small, tmp_path, monkeypatch):
    from mast3r_sfm_dpp.sfm.pipeline import RunConfig, from_artefacts, reconstruct_from_artefacts

    cfg = RunConfig(viewer=False, align=AlignConfig(**FAST))
    real_export = from_artefacts.export_reconstruction

    def crash(*args, **kwargs):
        raise RuntimeError("simulated crash during export")

    monkeypatch.setattr(from_artefacts, "export_reconstruction", crash)
    calls = _count_optimisations(monkeypatch)
    with pytest.raises(RuntimeError, match="simulated crash"):
        reconstruct_from_artefacts(small.artefacts, small.images, tmp_path, cfg, names=small.names)
    assert len(calls) == 2  # two components aligned, then export crashed
    monkeypatch.setattr(from_artefacts, "export_reconstruction", real_export)
    cfg = dataclasses.replace(cfg, sparse_only=True)  # another export option: still the same alignment
    first = reconstruct_from_artefacts(small.artefacts, small.images, tmp_path, cfg, names=small.names)
    assert len(calls) == 2  # nothing optimised again
    assert all(c.stats.get("from_cache") for c in first.reconstruction.components)
    report = json.loads((tmp_path / "report.json").read_text())
    assert [c["stage"] for c in report["components"]] == [c.stats["stage"] for c in first.reconstruction.components]
    assert all(c["stats"]["from_cache"] for c in report["components"])
    again = align_scene(small.artefacts, first.graph, small.images, AlignConfig(**FAST), progress=False)
    assert len(calls) == 4
    for x, y in zip(first.reconstruction.components, again.components):
        assert x.names == y.names
        for a, b in zip(x.images, y.images):
            assert np.array_equal(a.cam2world, b.cam2world) and np.array_equal(a.depth, b.depth)
            assert a.colors is b.colors
        assert np.array_equal(x.sparse.xyz, y.sparse.xyz) and x.sparse.observations == y.sparse.observations


def test_cache_key_follows_artefacts_config_and_images(small):
    graph = filter_graph(small.artefacts, images=small.names)
    arts = [small.artefacts[e] for e in graph.component_edges(0)]
    cfg = AlignConfig(**FAST)
    key = component_key(arts, small.images, cfg)
    assert component_key(arts[::-1], small.images, cfg) == key  # order of the pairs does not matter
    assert component_key(arts, small.images, AlignConfig(**FAST, num_threads=1, device="cpu")) == key
    assert component_key(arts, small.images, AlignConfig(niter1=150, niter2=61)) != key
    assert component_key(arts, small.images, AlignConfig(**FAST, level="coarse")) != key
    changed = arts[0].swapped()
    changed.geometry = dict(changed.geometry, match_conf=changed.geometry["match_conf"] * 1.01)
    assert component_key([changed] + arts[1:], small.images, cfg) != key
    assert component_key(arts[1:], small.images, cfg) != key
    images = dict(small.images)
    name = arts[0].image_i
    images[name] = type(images[name])(**{**vars(images[name]), "colors": images[name].colors[::-1].copy()})
    assert component_key(arts, images, cfg) != key


@pytest.mark.slow
def test_corrupt_or_foreign_cache_files_are_recomputed(small, tmp_path, monkeypatch, caplog):
    graph = filter_graph(small.artefacts, images=small.names)
    cfg = AlignConfig(**FAST)
    calls = _count_optimisations(monkeypatch)
    align_scene(small.artefacts, graph, small.images, cfg, cache=tmp_path, progress=False)
    assert len(calls) == 2
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 2
    data = bytearray(files[0].read_bytes())
    data[len(data) // 2] ^= 0xFF  # flip a byte in the middle: a digest mismatch or an unreadable zip
    files[0].write_bytes(bytes(data))
    files[1].write_bytes(files[1].read_bytes()[:100])  # truncated
    recon = align_scene(small.artefacts, graph, small.images, cfg, cache=tmp_path, progress=False)
    assert len(calls) == 4 and "unusable" in caplog.text
    cache = AlignCache(tmp_path)
    for k, comp in enumerate(recon.components):  # the rewritten files are good again
        arts = [small.artefacts[e] for e in graph.component_edges(k)]
        back = cache.load(component_key(arts, small.images, cfg), small.images)
        assert back is not None and back.names == comp.names
        assert all(np.array_equal(a.cam2world, b.cam2world) for a, b in zip(back.images, comp.images))
    # a file under another component's key is refused
    keys = [p.stem for p in sorted(tmp_path.glob("*.npz"))]
    (tmp_path / f"{keys[0]}.npz").write_bytes((tmp_path / f"{keys[1]}.npz").read_bytes())
    assert cache.load(keys[0], small.images) is None
