"""Deprecated compatibility path (warns on import): the artefact format is
:mod:`mast3r_sfm_dpp.sfm.pairwise.artefact`."""
from __future__ import annotations

import warnings

from mast3r_sfm_dpp.sfm.pairwise.artefact import (
    FORMAT_VERSION,
    ArtefactError,
    ArtefactStore,
    PairArtefact,
    pair_key,
)

__all__ = ["FORMAT_VERSION", "ArtefactError", "ArtefactStore", "PairArtefact", "pair_key"]

warnings.warn("mast3r_sfm_dpp.pairwise.artefact is deprecated: import from mast3r_sfm_dpp.sfm.pairwise.artefact (or "
              "the top level: from mast3r_sfm_dpp import PairArtefact)", DeprecationWarning, stacklevel=2)
