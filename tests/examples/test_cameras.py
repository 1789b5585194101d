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
