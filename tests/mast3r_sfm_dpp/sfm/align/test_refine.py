"""The fine stage's match-noise gauge and the track rule it picks: against a synthetic scene's true cameras and the
analytic noise of its matches."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mast3r_sfm_dpp.sfm.align.component import align_component
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.model import Cameras
from mast3r_sfm_dpp.sfm.align.problem import prepare
from mast3r_sfm_dpp.sfm.align.refine import NOISE_FLOOR_PX, epipolar_errors, match_noise_px, near_epipolar, track_rule
from mast3r_sfm_dpp.testing import PRESETS, SyntheticConfig, make_scene

OUTLIERS = 0.3


@pytest.fixture(scope="module")
def truth():
    """A small clean scene with 30 % random matches, and its true cameras in the problem's image order."""
    scene = make_scene(SyntheticConfig(n_images=6, span_deg=90.0, graph="swin-2-noncyclic", width=96, height=72,
                                       outlier_frac=OUTLIERS))
    prob = prepare(scene.artefacts, scene.images, AlignConfig())
    idx = scene.index(prob.names)
    c2w, K = torch.from_numpy(scene.cam2world[idx]), torch.from_numpy(scene.K[idx])
    cams = Cameras(rotation=c2w[:, :3, :3], center=c2w[:, :3, 3], focal=K[:, 0, 0], pp=K[:, :2, 2],
                   focal_ratio=torch.ones(len(idx)), anchor_depth=torch.zeros(0))
    return prob, cams


def test_true_matches_lie_within_their_rounding_of_the_epipolar_lines_and_random_ones_off_them(truth):
    prob, cams = truth
    err = epipolar_errors(cams, prob.matches)
    # a clean match is its true pixel on one side and the rounded projection on the other: at most sqrt(2) / 2 px
    # from its place, so within 0.71 px of the epipolar line; a random pixel pair rarely lands that close
    near = err <= np.sqrt(2) / 2 + 1e-6
    assert near.mean() == pytest.approx(1 - OUTLIERS, abs=0.05)
    assert np.median(err[~near]) > 5.0


def test_the_noise_gauge_is_the_median_and_samples_evenly(truth, monkeypatch):
    prob, cams = truth
    err = epipolar_errors(cams, prob.matches)
    assert match_noise_px(cams, prob.matches) == pytest.approx(float(np.median(err)))
    from mast3r_sfm_dpp.sfm.align import refine
    monkeypatch.setattr(refine, "EPIPOLAR_SAMPLE", len(prob.matches) // 7)
    assert match_noise_px(cams, prob.matches) == pytest.approx(float(np.median(err[::8])))  # every 8th match
    assert match_noise_px(cams, prob.matches, err) == pytest.approx(float(np.median(err[::8])))  # given the errors


def test_auto_takes_stars_for_precise_matches_and_leaves_noisy_ones_to_the_spread_test():
    cfg = AlignConfig()
    assert track_rule(cfg, cfg.ba_stars_noise_px) == "stars"
    assert track_rule(cfg, 1.01 * cfg.ba_stars_noise_px) == "auto"
    assert track_rule(replace(cfg, ba_tracks="components"), 0.0) == "components"


@pytest.mark.parametrize("preset", ["mild", "hard"])
def test_the_fine_stage_reads_the_match_noise_and_keeps_components_for_noisy_matches(preset):
    # a match is one exact pixel and one projection moved by N(0, s) per axis and rounded (variance 1/12): its
    # Sampson distance is about its offset across the epipolar line over sqrt(2), whose median is 0.674 of that std
    scene = make_scene(SyntheticConfig(width=128, height=96, n_images=6, preset=preset))
    comp = align_component(scene.artefacts, scene.images, AlignConfig(num_threads=1, niter2=100), progress=False)
    expected = 0.674 / np.sqrt(2) * np.sqrt(PRESETS[preset].match_px ** 2 + 1 / 12)
    assert comp.stats["match_noise_px"] == pytest.approx(expected, rel=0.1)
    assert comp.stats["ba_tracks"] == ("stars" if preset == "mild" else "auto")  # 'auto': the spread test decides


def test_the_epipolar_filter_keeps_the_true_matches_and_drops_the_random_ones(truth):
    prob, cams = truth
    err = epipolar_errors(cams, prob.matches)
    true = err <= np.sqrt(2) / 2 + 1e-6
    near = near_epipolar(err, match_noise_px(cams, prob.matches), 5.0)
    assert near[true].all()
    # a random pixel pair lands within 5 gauges (about 1.5 px) of its epipolar line in a few percent of the draws
    assert (~near[~true]).mean() > 0.9
    assert not near_epipolar(err, 0.1, 1.0)[err > 0.1 + 1e-9].any()
    # a gauge of zero still keeps what lies within the floor
    np.testing.assert_array_equal(near_epipolar(err, 0.0, 3.0), err <= 3.0 * NOISE_FLOOR_PX)


def test_epipolar_errors_in_blocks_are_those_of_one_block(truth, monkeypatch):
    prob, cams = truth
    whole = epipolar_errors(cams, prob.matches)
    from mast3r_sfm_dpp.sfm.align import refine
    monkeypatch.setattr(refine, "EPIPOLAR_BLOCK", 97)
    assert len(prob.matches) > 3 * 97
    np.testing.assert_allclose(epipolar_errors(cams, prob.matches), whole, rtol=0, atol=1e-12)


def test_the_bundle_adjustment_holds_the_principal_points_unless_asked():
    """The synthetic cameras' principal point is the image centre, where the alignment starts: by default the
    bundle adjustment keeps it there exactly (as COLMAP's mapper), with ``ba_refine_pp`` it moves them within their
    prior (``ba_pp_prior`` of the image size)."""
    scene = make_scene(SyntheticConfig(n_images=4, width=96, height=72, span_deg=30.0, preset="mild"))
    cfg = AlignConfig(num_threads=1, niter1=60, niter2=20)
    centre = scene.K[0, :2, 2]
    held = align_component(scene.artefacts, scene.images, cfg, progress=False)
    assert held.stats["stage"] == "refine"
    assert all(np.array_equal(im.K[:2, 2], centre) for im in held.images)
    freed = align_component(scene.artefacts, scene.images, replace(cfg, ba_refine_pp=True), progress=False)
    moved = np.abs(np.stack([im.K[:2, 2] for im in freed.images]) - centre)
    assert moved.max() > 1e-3
    assert moved.max() < 5 * cfg.ba_pp_prior * 96
