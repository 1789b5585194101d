"""Deprecated compatibility path: the synthetic scene generator is :mod:`mast3r_sfm_dpp.testing`."""
from __future__ import annotations

import warnings

from mast3r_sfm_dpp.testing import (
    BASE_FOCAL,
    PRESETS,
    WALL_COLOURS,
    NoisePreset,
    SyntheticConfig,
    SyntheticScene,
    make_scene,
    overlap_matrix,
)

__all__ = ["BASE_FOCAL", "PRESETS", "WALL_COLOURS", "NoisePreset", "SyntheticConfig", "SyntheticScene", "make_scene",
           "overlap_matrix"]

warnings.warn("mast3r_sfm_dpp.synthetic is deprecated: import from mast3r_sfm_dpp.testing", DeprecationWarning,
              stacklevel=2)
