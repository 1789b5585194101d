"""Canonical point map of each image from the self point maps of its kept pairs (method notes §3.4).

For image i and every kept pair e that contains it, with weights ``w = C_ii^e - 0.999``:

* ``points``: per-pixel weighted mean of the self point maps ``X_ii^e``;
* ``rel_depth`` (the official ``canon2``): depth relative to the pixel's anchor (the centre pixel of its
  ``s x s`` cell), from the weighted mean *slope angle* towards the anchor (``avg-angle`` mode, robust to
  per-pair depth scale), ``1`` at anchors;
* ``conf``: ``sum w^2 / sum w``.

Only the pairs passed in contribute, so canonical views always match the filtered edge set.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Iterator

import numpy as np

from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

CONF_OFFSET = 0.999
"""Weights are ``confidence - CONF_OFFSET`` (> 0 since confidences are >= 1)."""


@dataclass
class CanonicalView:
    """Canonical data of one image at network resolution."""

    points: np.ndarray
    """(H, W, 3) float64 weighted-mean point map in the camera frame (units of the predictions)."""
    rel_depth: np.ndarray
    """(H, W) depth relative to the cell anchor's depth (1 at the anchors)."""
    conf: np.ndarray
    """(H, W) canonical confidence."""
    n_pairs: int
    """Number of kept pairs that contributed."""

    @property
    def depth(self) -> np.ndarray:
        """(H, W) canonical depth."""
        return self.points[..., 2]


def cell_index(xy: np.ndarray, width: int, height: int, subsample: int) -> np.ndarray:
    """Flat anchor-cell index ``(y // s) * (W // s) + x // s`` of pixels ``xy (..., 2)`` (edge pixels of
    sizes that are not multiples of ``s`` join the last cell)."""
    cx = np.minimum(xy[..., 0] // subsample, width // subsample - 1)
    cy = np.minimum(xy[..., 1] // subsample, height // subsample - 1)
    return cy * (width // subsample) + cx


def anchor_of_pixels(height: int, width: int, subsample: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) row and column of each pixel's anchor pixel."""
    ys = np.minimum(np.arange(height) // subsample, height // subsample - 1) * subsample + subsample // 2
    xs = np.minimum(np.arange(width) // subsample, width // subsample - 1) * subsample + subsample // 2
    return np.broadcast_to(ys[:, None], (height, width)), np.broadcast_to(xs[None, :], (height, width))


def self_maps(artefacts: Iterable[PairArtefact]) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """``(image, X_ii (H, W, 3), C_ii (H, W))`` for both images of every artefact with geometry."""
    for art in artefacts:
        if art.geometry is None:
            continue
        g = art.geometry
        yield art.image_i, g["pts_ii"], g["conf_ii"]
        yield art.image_j, g["pts_jj"], g["conf_jj"]


class _Accumulator:
    """Running sums for one image."""

    def __init__(self, shape: tuple[int, int], subsample: int):
        self.ay, self.ax = anchor_of_pixels(*shape, subsample)
        self.sw = np.zeros(shape)
        self.sw2 = np.zeros(shape)
        self.swx = np.zeros(shape + (3,))
        self.swa = np.zeros(shape)
        self.sr = np.zeros(shape)
        self.n = 0

    def add(self, pts: np.ndarray, conf: np.ndarray) -> None:
        x = pts.astype(np.float64)
        w = conf.astype(np.float64) - CONF_OFFSET
        anchor = x[self.ay, self.ax]
        r = np.maximum(np.linalg.norm(x[..., :2] - anchor[..., :2], axis=-1), 1e-8)
        self.sw += w
        self.sw2 += w * w
        self.swx += w[..., None] * x
        self.swa += w * np.arctan((x[..., 2] - anchor[..., 2]) / r)
        self.sr += r
        self.n += 1

    def result(self) -> CanonicalView:
        points = self.swx / self.sw[..., None]
        dz = self.sr / self.n * np.tan(self.swa / self.sw)
        rel = 1.0 + dz / points[self.ay, self.ax, 2]
        return CanonicalView(points=points, rel_depth=rel, conf=self.sw2 / self.sw, n_pairs=self.n)


def canonical_views(artefacts: Iterable[PairArtefact], subsample: int = 8) -> dict[str, CanonicalView]:
    """Canonical view of every image that appears in ``artefacts`` (one pass over the pairs)."""
    acc: dict[str, _Accumulator] = {}
    for name, pts, conf in self_maps(artefacts):
        if name not in acc:
            acc[name] = _Accumulator(conf.shape, subsample)
        acc[name].add(pts, conf)
    return {name: a.result() for name, a in acc.items()}
