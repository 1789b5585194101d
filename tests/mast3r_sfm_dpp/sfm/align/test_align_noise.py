"""Noisy synthetic scenes against the official figures of docs/method.md §8.2 (rows 10-12), and outliers."""
from __future__ import annotations

import pytest

from mast3r_sfm_dpp.sfm.align.component import align_component_levels
from mast3r_sfm_dpp.sfm.align.config import LEVELS, AlignConfig
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

pytestmark = pytest.mark.slow  # minutes of CPU: the slow tier (pytest -m slow)

COLUMNS = ("ate_rel", "ate_depth", "rre_med", "rre_max", "rte_med", "focal_med", "focal_max", "depth")

# §8.2, official sparse GA on the same kind of scene (8 cameras / 120 degrees, swin-2-noncyclic), as
# printed there; "0 (init)" focal errors read as 1e-4 (our initial focal is that close); None: not given
OFFICIAL = {
    ("mild", "coarse"): (0.062, 0.011, 0.77, 1.5, 3.2, 1e-4, 1e-4, 0.016),  # row 10
    ("mild", "refine"): (0.037, 0.006, 0.43, 1.2, 2.5, 0.009, 0.029, None),  # row 11b
    ("mild", "refine+depth"): (0.19, 0.033, 0.21, 0.85, 4.5, 0.010, 0.117, 0.065),  # row 11
    ("hard", "coarse"): (0.30, 0.05, 2.3, 4.1, 14.0, 1e-4, 1e-4, 0.16),  # row 12a
    ("hard", "refine"): (0.72, 0.12, 1.5, 4.4, 26.0, 0.05, 1.36, 0.75),  # row 12 (no refine-only row)
    ("hard", "refine+depth"): (0.72, 0.12, 1.5, 4.4, 26.0, 0.05, 1.36, 0.75),  # row 12
}
# the headline preset at the official 512x384; the hard one at 384x288 to save test time (pixel noise is
# then relatively larger: a harder case than the official one)
SIZES = {"mild": (512, 384), "hard": (384, 288)}


def _half_unit(x: float) -> float:
    """Half a unit of the last printed digit of an official figure (they are given to 2 significant digits)."""
    digits = f"{x:.2g}"
    mantissa = digits.split("e")[0]
    decimals = len(mantissa.split(".")[1]) if "." in mantissa else 0
    exponent = int(digits.split("e")[1]) if "e" in digits else 0
    return 0.5 * 10.0 ** (exponent - decimals)


@pytest.fixture(scope="module", params=["mild", "hard"])
def noisy_run(request):
    preset = request.param
    w, h = SIZES[preset]
    scene = make_scene(SyntheticConfig(preset=preset, width=w, height=h))
    results = align_component_levels(scene.artefacts, scene.images, AlignConfig(num_threads=1), LEVELS)
    return preset, {level: scene.evaluate(comp) for level, comp in results.items()}, results


@pytest.mark.slow
def test_at_least_as_good_as_the_official_figures(noisy_run):
    preset, metrics, _ = noisy_run
    failures = []
    for level in LEVELS:
        ours = metrics[level]
        print(f"\n{preset:5s} {level:13s} " + " ".join(f"{c} {ours[c]:.3g} (official {o})" for c, o in
                                                      zip(COLUMNS, OFFICIAL[preset, level])))
        for column, official in zip(COLUMNS, OFFICIAL[preset, level]):
            if official is not None and ours[column] > official + _half_unit(official):
                failures.append((level, column, ours[column], official))
    assert not failures


def test_fine_stage_does_not_degrade_the_coarse_result(noisy_run):
    _, metrics, results = noisy_run
    coarse = metrics["coarse"]
    for level in ("refine", "refine+depth"):
        fine = metrics[level]
        assert fine["ate"] <= 1.05 * coarse["ate"]
        assert fine["depth"] <= 1.05 * coarse["depth"]
        # the initial focal is exact here: the bundle adjustment's prior (std ba_focal_prior, 1e-3) keeps it within
        # 3 std ('hard' pulls it by 2.8e-3: 1.5 px noise, 25 % outliers, 8 cameras)
        assert fine["focal_max"] < 3 * AlignConfig().ba_focal_prior
        assert results[level].stats["fine_kept"]


@pytest.mark.slow
def test_outlier_matches_barely_move_the_result():
    cfg = dict(preset="mild", width=192, height=144)
    ref = make_scene(SyntheticConfig(**cfg, outlier_frac=0.0))
    bad = make_scene(SyntheticConfig(**cfg, outlier_frac=0.25))
    out = {}
    for name, scene in (("clean", ref), ("outliers", bad)):
        res = align_component_levels(scene.artefacts, scene.images, AlignConfig(num_threads=1), ["coarse", "refine"])
        out[name] = {level: scene.evaluate(c)["ate_rel"] for level, c in res.items()}
    print("\nATE_rel without / with 25 % outlier matches:", out)
    for level in ("coarse", "refine"):
        assert out["outliers"][level] < 3 * out["clean"][level]
