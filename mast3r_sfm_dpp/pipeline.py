"""Deprecated compatibility path (warns on import): the pipeline lives in :mod:`mast3r_sfm_dpp.sfm.pipeline`."""
from __future__ import annotations

import warnings

from mast3r_sfm_dpp.sfm.pipeline import (
    RunConfig,
    RunResult,
    reconstruct,
    reconstruct_from_artefacts,
)

__all__ = ["RunConfig", "RunResult", "reconstruct", "reconstruct_from_artefacts"]

warnings.warn("mast3r_sfm_dpp.pipeline is deprecated: import from mast3r_sfm_dpp.sfm.pipeline (or the top level: "
              "from mast3r_sfm_dpp import reconstruct, RunConfig)", DeprecationWarning, stacklevel=2)
