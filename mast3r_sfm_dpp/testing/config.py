"""What the synthetic generator makes: :class:`SyntheticConfig` (cameras, images, graph, noise, extras)."""
from __future__ import annotations

from dataclasses import dataclass

from mast3r_sfm_dpp.testing.noise import NoisePreset

BASE_FOCAL = 443.4
"""Focal (px) of a 60 degree horizontal field of view at width 512."""


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Defaults: 8 cameras on a 120 degree arc at 512x384, swin-2-noncyclic, clean."""

    n_images: int = 8
    """Cameras per component."""
    width: int = 512
    """Network width (px)."""
    height: int = 384
    """Network height (px)."""
    span_deg: float = 120.0
    """Angular span of each arc; >= 360 gives a full ring (cameras 360/n apart)."""
    trajectory: str = "ring"
    """'ring': arcs / rings of radius :attr:`radius` looking at the room centre; 'street': forward-looking
    cameras along a rounded square of half-size :attr:`street_half` (:attr:`laps` laps)."""
    street_half: float = 3.5
    """Half-size (m) of the street trajectory's square."""
    laps: int = 2
    """Laps of the street trajectory; lap ``k`` is shifted ``0.25 k`` m inwards and ``0.1 k`` m up."""
    street_step: float | None = None
    """Distance (m) between consecutive street cameras (the laps then follow from ``n_images``: constant
    density, a longer sequence for more cameras); ``None``: ``n_images`` spread over :attr:`laps` laps."""
    look_yaw_deg: float = 25.0
    """Street cameras look this far from the direction of travel, towards the outer walls."""
    retrieval_noise: float = 0.05
    """Std of the noise added to the true overlaps for a 'retrieval-*' graph."""
    graph: str = "swin-2-noncyclic"
    """Pair graph within each component, any :func:`mast3r_sfm_dpp.sfm.scene_graph.graphs.make_pairs` string
    (e.g. 'complete', 'swin-N' (cyclic), 'swin-N-noncyclic', 'logwin-N', 'retrieval-Na-k' on the true
    overlaps)."""
    preset: str | NoisePreset = "clean"
    """Noise preset name (:data:`PRESETS`) or a :class:`NoisePreset`."""
    outlier_frac: float | None = None
    """Overrides the preset's outlier fraction when set."""
    scale: float = 1.0
    """Scene scale factor (the room, the camera positions and all depths)."""
    radius: float = 2.5
    """Camera ring radius (m)."""
    room: tuple[float, float, float] = (12.0, 6.0, 12.0)
    """Room size (x, y, z) in metres; x and z must be equal for the doppelganger symmetry."""
    components: int = 1
    """1 or 2: a second group of cameras on the opposite arc with no edge to the first."""
    isolated_image: bool = False
    """Add one image that is in no pair."""
    zero_match_pair: bool = False
    """Add a pair with geometry but no matches (between the two cameras farthest apart on an arc)."""
    doppelgangers: int = 0
    """Number of doppelganger edges to inject (non-graph pairs, most overlapping first, one per camera)."""
    true_score: float = 0.95
    """Score of the true edges."""
    doppelganger_score: float = 0.1
    """Score of the doppelganger edges."""
    min_matches: int = 20
    """Pairs with fewer overlapping grid points are not produced."""
    stride: int = 8
    """Partner-map stride and match grid step."""
    height_jitter: float = 0.1
    """Std (m) of the camera heights."""
    roll_jitter_deg: float = 2.0
    """Std (degrees) of the camera roll."""
    target_jitter: float = 0.2
    """Std (m) of the horizontal look-at point around the room centre."""
    orig_factor: float = 2.0
    """Original images are this many times the network size (for ``to_orig`` / ``K_orig``)."""
    dtype: str = "float32"
    """Storage dtype of the point maps ('float32' or 'float16')."""
    seed: int = 0
    """Seed of every random draw."""
