"""Compatibility path: the artefact format lives in :mod:`mast3r_sfm_dpp.sfm.pairwise.artefact` (same names)."""
from mast3r_sfm_dpp.sfm.pairwise.artefact import (
    FORMAT_VERSION,
    ArtefactError,
    ArtefactStore,
    PairArtefact,
    pair_key,
)

__all__ = ["FORMAT_VERSION", "ArtefactError", "ArtefactStore", "PairArtefact", "pair_key"]
