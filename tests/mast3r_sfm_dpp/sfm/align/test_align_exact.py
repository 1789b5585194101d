"""Clean synthetic scenes: exactness, wide rings, scale equivariance, determinism (docs/method.md §8.3)."""
from __future__ import annotations

import numpy as np
import pytest

from mast3r_sfm_dpp.sfm.align.component import align_component, align_component_levels
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

ONE_THREAD = dict(num_threads=1)


@pytest.mark.slow
@pytest.mark.parametrize("n, span, width", [(8, 105.0, 384), (12, 180.0, 384)])
def test_clean_arcs_are_exact_after_the_coarse_stage(n, span, width):
    # official rows 1 and 3: exact (ATE_rel 2e-4, RRE 0.00, focal 3e-7) after 300 coarse iterations
    scene = make_scene(SyntheticConfig(n_images=n, span_deg=span, width=width, height=width * 3 // 4))
    comp = align_component(scene.artefacts, scene.images, AlignConfig(level="coarse", **ONE_THREAD))
    m = scene.evaluate(comp)
    assert m["ate_rel"] < 1e-3
    assert m["rre_med"] < 0.05 and m["rre_max"] < 0.05
    assert m["focal_max"] < 1e-4
    assert m["depth"] < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["swin-2", "swin-2-noncyclic"])
def test_full_ring_converges_in_the_default_budget(graph):
    # official rows 5, 7, 8: the 360 degree ring folds (ATE_rel 0.66-0.86, RRE max > 100 degrees)
    scene = make_scene(SyntheticConfig(n_images=12, span_deg=360.0, graph=graph, width=192, height=144))
    comp = align_component(scene.artefacts, scene.images, AlignConfig(level="coarse", **ONE_THREAD))
    m = scene.evaluate(comp)
    assert comp.stats["coarse_iters"] == 300
    assert m["ate_rel"] < 1e-2 and m["rre_max"] < 0.5 and m["depth"] < 1e-2


@pytest.mark.slow
def test_scene_scaled_by_20_gives_the_same_result():
    # official row 13: the x20 scene fails (ATE_rel 0.33, RRE 35 degrees)
    cfg = dict(width=128, height=96, preset="mild")
    small, big = make_scene(SyntheticConfig(**cfg)), make_scene(SyntheticConfig(**cfg, scale=20.0))
    short = AlignConfig(niter1=150, niter2=100, **ONE_THREAD)  # equivariance does not need convergence
    res_small = align_component_levels(small.artefacts, small.images, short, ["coarse", "refine"])
    res_big = align_component_levels(big.artefacts, big.images, short, ["coarse", "refine"])
    for level in ("coarse", "refine"):
        a, b = small.evaluate(res_small[level]), big.evaluate(res_big[level])
        assert b["ate_rel"] < 2 * a["ate_rel"] and b["rre_med"] < 2 * a["rre_med"] + 1e-3
        assert b["ate_rel"] < 0.1
        assert res_big[level].stats["unit"] == pytest.approx(20 * res_small[level].stats["unit"], rel=1e-4)
        c_small = np.stack([im.center for im in res_small[level].images])
        c_big = np.stack([im.center for im in res_big[level].images])
        assert np.allclose(c_big, 20 * c_small, rtol=1e-3, atol=1e-3 * np.abs(c_big).max())


@pytest.mark.slow
def test_fixed_inputs_give_identical_outputs():
    cfg = SyntheticConfig(width=128, height=96, n_images=5, preset="mild")
    runs = []
    for _ in range(2):
        scene = make_scene(cfg)
        runs.append(align_component(scene.artefacts[::-1], scene.images, AlignConfig(niter1=60, niter2=60,
                                                                                     **ONE_THREAD)))
    a, b = runs
    assert a.names == b.names
    for x, y in zip(a.images, b.images):
        assert np.array_equal(x.cam2world, y.cam2world) and np.array_equal(x.K, y.K)
        assert np.array_equal(x.depth, y.depth)
    assert np.array_equal(a.sparse.xyz, b.sparse.xyz)
