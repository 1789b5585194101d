"""Deprecated compatibility path (warns on import): scoring lives in :mod:`mast3r_sfm_dpp.classifier.scoring`."""
from __future__ import annotations

import warnings

from mast3r_sfm_dpp.classifier.scoring import (
    CSV_COLUMNS,
    PairScore,
    read_scores_csv,
    score_pairs,
    write_scores_csv,
)

__all__ = ["CSV_COLUMNS", "PairScore", "read_scores_csv", "score_pairs", "write_scores_csv"]

warnings.warn("mast3r_sfm_dpp.scoring is deprecated: import from mast3r_sfm_dpp.classifier.scoring (or the top "
              "level: from mast3r_sfm_dpp import score_pairs)", DeprecationWarning, stacklevel=2)
