"""Whole runs: filtering, components, isolated images, doppelganger edges, outputs and options."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mast3r_sfm_dpp.core.geometry import transform_points
from mast3r_sfm_dpp.sfm.align.component import align_component, align_scene
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.source import StoredArtefacts
from mast3r_sfm_dpp.sfm.filter import filter_graph
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

SMALL = dict(width=128, height=96, n_images=6)
FAST = AlignConfig(num_threads=1, niter2=100)


def _align(artefacts, scene, **filtering):
    """Filter (once, here) and align: align_scene itself never filters."""
    return align_scene(artefacts, filter_graph(artefacts, images=scene.names, **filtering), scene.images,
                       config=FAST, progress=False)


@pytest.mark.slow
def test_two_components_isolated_image_and_zero_match_pair(tmp_path):
    scene = make_scene(SyntheticConfig(**SMALL, components=2, isolated_image=True, zero_match_pair=True,
                                       preset="mild"))
    store = ArtefactStore(tmp_path)
    scene.write(store)
    graph = filter_graph(StoredArtefacts(store), images=scene.names)
    recon = align_scene(store, graph, scene.images, config=FAST, progress=False)
    lonely = scene.names[-1]
    assert recon.unregistered == {lonely: "in no evaluated pair"}
    assert len(recon.components) == 2
    groups = {tuple(sorted(n for n, g in zip(scene.names, scene.group) if g == k)) for k in (0, 1)}
    assert {tuple(c.names) for c in recon.components} == groups
    zero = set(scene.zero_match_pairs[0])
    record = filter_graph(scene.artefacts, images=scene.names).record
    assert [e.reason for e in record.edges if {e.image_i, e.image_j} == zero] == ["too few matches (0 < 16)"]
    for comp in recon.components:
        m = scene.evaluate(comp)
        # each part matches its own ground truth (measured, bundle adjustment: ATE_rel 0.015 / 0.018, RRE max
        # 0.36 / 1.2 degrees; the Adam stage 0.019 / 0.029, 0.45 / 0.88)
        assert m["ate_rel"] < 0.05 and m["rre_max"] < 2.0
        assert not any(set(e) == zero for e in comp.edges)  # the pair without matches is not used


@pytest.mark.slow
def test_doppelganger_edges_are_dropped_and_do_damage_when_kept():
    cfg = dict(SMALL, n_images=8, preset="mild")
    clean = make_scene(SyntheticConfig(**cfg))
    fooled = make_scene(SyntheticConfig(**cfg, doppelgangers=2))
    assert len(fooled.doppelganger_pairs) == 2
    base = _align(clean.artefacts, clean)
    filtered = _align(fooled.artefacts, fooled, tau=0.8)
    assert [c.names for c in filtered.components] == [c.names for c in base.components]
    for x, y in zip(filtered.components[0].images, base.components[0].images):
        assert np.array_equal(x.cam2world, y.cam2world) and np.array_equal(x.K, y.K)
    unfiltered = _align(fooled.artefacts, fooled, filter_enabled=False)
    good, bad = clean.evaluate(base.components[0]), fooled.evaluate(unfiltered.components[0])
    print(f"\ndoppelganger damage with the filter off: ATE_rel {good['ate_rel']:.3g} -> {bad['ate_rel']:.3g}, "
          f"RRE max {good['rre_max']:.3g} -> {bad['rre_max']:.3g} deg")
    assert bad["ate_rel"] > 10 * good["ate_rel"] and bad["rre_max"] > 5.0


@pytest.mark.slow
@pytest.mark.parametrize("level", ["coarse", "refine"])
def test_outputs_are_consistent_with_the_cameras(level):
    """Sparse points: the coarse stage lifts one point per matched pixel (it reprojects exactly there); the bundle
    adjustment's are its free track points (they reproject within its observation filter, about the match noise
    of 0.7 px in the median), star tracks on these precise matches (a pixel can be the centre of one star and a
    leaf of others, each track sees an image once)."""
    scene = make_scene(SyntheticConfig(**SMALL, preset="mild"))
    cfg = replace(FAST, level=level)
    comp = align_component(scene.artefacts, scene.images, cfg)
    for im in comp.images:
        meta = scene.images[im.name]
        assert np.allclose(im.K_orig, meta.to_orig @ im.K) and im.orig_size == (256, 192)
        assert im.depth.shape == (96, 128) and im.depth_conf.min() > 0
        assert im.colors is meta.colors
    s = scene.evaluate(comp)
    assert s["depth"] < (0.03 if level == "refine" else 0.15)  # measured: 0.092 after the coarse stage
    # sparse points: seen where they were observed, coloured from the images
    sp = comp.sparse
    assert len(sp.xyz) == len(sp.observations) == len(sp.rgb) > 100
    if level == "coarse":
        seen = {(o[0][0], o[0][1], o[0][2]) for o in sp.observations}
        assert len(seen) == len(sp.observations)  # one point per matched image pixel
    else:
        assert comp.stats["ba_tracks"] == "stars" and comp.stats["match_noise_px"] < cfg.ba_stars_noise_px
        assert all(len({o[0] for o in obs}) == len(obs) for obs in sp.observations)
    errs = []
    for xyz, obs in zip(sp.xyz[:300], sp.observations[:300]):
        i, x, y = obs[0]
        im = comp.images[i]
        cam = transform_points(np.linalg.inv(im.cam2world), xyz[None].astype(np.float64))[0]
        errs.append(np.hypot(*(im.K[:2, :2] @ (cam[:2] / cam[2]) + im.K[:2, 2] - (x, y))))
        assert len(obs) >= 2 and all(o[0] != i for o in obs[1:])
        # coloured from the pixel nearest to the observation (merged track pixels sit between pixels)
        nearest = [im.colors[v, u] for v in {int(np.floor(y + 0.5)), int(np.ceil(y - 0.5))}
                   for u in {int(np.floor(x + 0.5)), int(np.ceil(x - 0.5))}]
        assert any(np.array_equal(sp.rgb[len(errs) - 1], c) for c in nearest)
    if level == "coarse":
        assert np.max(errs) < 1e-2  # lifted from the observing pixel
    else:
        assert np.max(errs) <= cfg.ba_max_error_px and np.median(errs) < 1.0


@pytest.mark.slow
def test_intrinsics_options():
    scene = make_scene(SyntheticConfig(**SMALL, preset="mild"))
    K_true = scene.K[0]
    known = align_component(scene.artefacts, scene.images, AlignConfig(known_intrinsics=True, num_threads=1,
                                                                       niter2=50))
    assert all(np.array_equal(im.K, K_true) for im in known.images)
    shared = align_component(scene.artefacts, scene.images, AlignConfig(shared_intrinsics=True, num_threads=1,
                                                                        niter2=50))
    focals = {im.K[0, 0] for im in shared.images}
    assert len(focals) == 1 and abs(focals.pop() / K_true[0, 0] - 1) < 1e-3


def test_disconnected_input_to_align_component_is_refused():
    scene = make_scene(SyntheticConfig(**SMALL, components=2))
    with pytest.raises(ValueError, match="do not connect"):
        align_component(scene.artefacts, scene.images, FAST)


@pytest.mark.parametrize("width, threshold, expected", [(96, None, 0.05), (256, None, 0.0), (96, 50.0, 0.0)])
def test_depth_prior_follows_the_focal_in_pixels(width, threshold, expected):
    """The default fine stage is the bundle adjustment; it holds the point maps' depths as a prior below
    ``ba_depth_focal_px`` (the scene's focal is 60 degrees of field of view: 83 px at width 96, 222 px at 256) and
    not above; the sigma used is recorded in the stats."""
    scene = make_scene(SyntheticConfig(n_images=4, width=width, height=width * 3 // 4, span_deg=30.0))
    cfg = AlignConfig(num_threads=1, niter1=60, niter2=20, **({} if threshold is None else
                                                                 {"ba_depth_focal_px": threshold}))
    comp = align_component(scene.artefacts, scene.images, cfg, progress=False)
    assert cfg.fine_solver == "ba"
    assert comp.stats["ba_depth_sigma"] == expected
    assert comp.stats["stage"] == "refine"
