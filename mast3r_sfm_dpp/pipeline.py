"""Compatibility path: the pipeline lives in :mod:`mast3r_sfm_dpp.sfm.pipeline` (same names)."""
from mast3r_sfm_dpp.sfm.pipeline import (
    RunConfig,
    RunResult,
    reconstruct,
    reconstruct_from_artefacts,
)

__all__ = ["RunConfig", "RunResult", "reconstruct", "reconstruct_from_artefacts"]
