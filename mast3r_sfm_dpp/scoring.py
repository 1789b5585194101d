"""Compatibility path: scoring lives in :mod:`mast3r_sfm_dpp.classifier.scoring` (same names)."""
from mast3r_sfm_dpp.classifier.scoring import (
    CSV_COLUMNS,
    PairScore,
    read_scores_csv,
    score_pairs,
    write_scores_csv,
)

__all__ = ["CSV_COLUMNS", "PairScore", "read_scores_csv", "score_pairs", "write_scores_csv"]
