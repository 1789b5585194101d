"""What the alignment reads besides the pair artefacts: optional per-image metadata."""
from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact


@dataclass
class ImageMeta:
    """Per-image information that is not in the pair artefacts."""

    name: str
    """Image name (as in the artefacts)."""
    size: tuple[int, int]
    """Network-resolution (W, H)."""
    orig_size: tuple[int, int] | None = None
    """Original (W, H); ``None`` if unknown."""
    to_orig: np.ndarray | None = None
    """(3, 3) map of homogeneous network pixels to original pixels (pixel-centre convention);
    ``K_orig = to_orig @ K``. ``None``: no original-resolution intrinsics are reported."""
    colors: np.ndarray | None = None
    """(H, W, 3) uint8 network-resolution image, used to colour sparse points."""
    K: np.ndarray | None = None
    """(3, 3) known intrinsics at network resolution (used with ``AlignConfig.known_intrinsics``)."""
    cam2world: np.ndarray | None = None
    """(4, 4) known camera-to-world pose in the user's world frame (OpenCV camera axes), or None
    (used with ``AlignConfig.known_poses``)."""
    focal_prior: float | None = None
    """Focal length (px, network resolution) from EXIF, used as a prior; None: none."""
    mask: np.ndarray | None = None
    """(H, W) bool network-resolution mask, True = use the pixel (:mod:`mast3r_sfm_dpp.sfm.masks`); ``None``:
    every pixel."""


def metas_for(artefacts: Iterable[PairArtefact], metas: Mapping[str, ImageMeta] | None) -> dict[str, ImageMeta]:
    """Metadata of every image of ``artefacts``: the given entries, else a bare one from the shapes.

    Raises :class:`UserError` when a given size disagrees with an artefact's network shape.
    """
    out: dict[str, ImageMeta] = {}
    for art in artefacts:
        for name, (h, w) in ((art.image_i, art.shape_i), (art.image_j, art.shape_j)):
            meta = (metas or {}).get(name) or ImageMeta(name=name, size=(w, h))
            if tuple(meta.size) != (w, h):
                raise UserError(f"image {name}: metadata size {tuple(meta.size)} but pair artefact "
                                f"{art.image_i} / {art.image_j} has network size {(w, h)}")
            out[name] = meta
    return out
