"""``examples/benchmarks/cameras.py --variants``: a fine stage rerun from the shared coarse result is the alignment
the default pipeline gives, and the coarse row is the coarse-only alignment (same scene, ground truth)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "examples" / "benchmarks"
sys.path.insert(0, str(BENCH))
cameras = __import__("cameras")


@pytest.mark.slow
def test_variants_reproduce_the_pipeline_from_one_coarse_result():
    rows = cameras.variants("ring16-open-mild", 64, [{}, {"ba_track_merge_px": 0.0}])
    assert [r["method"] for r in rows] == ["coarse", "{}", '{"ba_track_merge_px": 0.0}']
    full = cameras.one("ring16-open-mild", "ours", 64)
    coarse = cameras.one("ring16-open-mild", "ours-coarse", 64)
    assert rows[1]["ate_rel"] == pytest.approx(full["ate_rel"], rel=1e-6)
    assert rows[0]["ate_rel"] == pytest.approx(coarse["ate_rel"], rel=1e-6)
    assert rows[1]["ate_rel"] < rows[0]["ate_rel"]  # the fine stage improves on its start
    assert rows[2]["observations"] < rows[1]["observations"]  # the former rule drops what the merge keeps


def test_seed_means_average_each_scene_and_method_over_its_seeds():
    rows = [{"scene": "s", "method": "ours", "seed": k, "ate_rel": a, "rre_med": r}
            for k, (a, r) in enumerate([(0.01, 0.2), (0.03, 0.4)])]
    rows += [{"scene": "s", "method": "colmap", "seed": 0, "ate_rel": 0.02, "rre_med": 0.1},
             {"scene": "s", "method": "colmap", "seed": 1, "error": "timeout"}]
    ours, colmap = cameras.seed_means(rows)
    assert (ours["method"], ours["seeds"], ours["of"]) == ("ours", 2, 2)
    assert ours["ate_rel"] == pytest.approx(0.02) and ours["rre_med"] == pytest.approx(0.3)
    assert (ours["ate_min"], ours["ate_max"]) == (0.01, 0.03)
    assert (colmap["seeds"], colmap["of"], colmap["ate_rel"]) == (1, 2, 0.02)  # the failed seed is not a zero
