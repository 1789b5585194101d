"""Synthetic box-room scenes with exact geometry, delivered as pair artefacts (docs/method.md §8.1-§8.2).

What a pairwise predictor would deliver (self and partner point maps, matches, scores), produced exactly
from the geometry of a box room and then corrupted by the §8.2 noise presets; used by the tests, the
benchmarks and the viewer demo. Modules by concern: ``config`` (:class:`SyntheticConfig`), ``room`` (the
room, ray casting, views, overlaps), ``cameras`` (ring and street trajectories), ``noise`` (presets and
random fields), ``pairs`` (matches, decoder passes, graph, doppelganger edges, artefacts) and ``scene``
(:func:`make_scene`, :class:`SyntheticScene`).
"""
from mast3r_sfm_dpp.testing.config import BASE_FOCAL, SyntheticConfig
from mast3r_sfm_dpp.testing.noise import PRESETS, NoisePreset
from mast3r_sfm_dpp.testing.room import WALL_COLOURS, overlap_matrix
from mast3r_sfm_dpp.testing.scene import SyntheticScene, make_scene

__all__ = ["BASE_FOCAL", "PRESETS", "WALL_COLOURS", "NoisePreset", "SyntheticConfig", "SyntheticScene", "make_scene",
           "overlap_matrix"]
