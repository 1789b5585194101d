"""Canonical point map of each image from the self point maps of its kept pairs (docs/method.md §3.4).

For image i and every kept pair e that contains it, with weights ``w = C_ii^e - 0.999``:

* ``points``: per-pixel weighted mean of the self point maps ``X_ii^e``;
* ``rel_depth`` (the official ``canon2``): depth relative to the pixel's anchor (the centre pixel of its
  ``s x s`` cell), from the weighted mean *slope angle* towards the anchor (``avg-angle`` mode, robust to
  per-pair depth scale), ``1`` at anchors;
* ``conf``: ``sum w^2 / sum w``.

Only the pairs passed in contribute, so canonical views always match the filtered edge set.

Memory: :class:`CanonicalBuilder` takes the pairs one at a time (a pair's full-resolution maps are
needed only while it is added) and turns an image's running sums into its compact
:class:`CanonicalView` (float32 depth, relative depth and confidence, the focal estimate and the points
at the partner-map strides) as soon as its last pair is in, so only images with pairs still to come hold
full float64 sums.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np

from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

CONF_OFFSET = 0.999
"""Weights are ``confidence - CONF_OFFSET`` (> 0 since confidences are >= 1)."""


@dataclass
class CanonicalView:
    """Canonical data of one image at network resolution."""

    points: np.ndarray | None
    """(H, W, 3) float64 weighted-mean point map in the camera frame (units of the predictions);
    ``None`` in a compact view (see :attr:`strided` and :attr:`focal`)."""
    rel_depth: np.ndarray
    """(H, W) depth relative to the cell anchor's depth (1 at the anchors)."""
    conf: np.ndarray
    """(H, W) canonical confidence."""
    n_pairs: int
    """Number of kept pairs that contributed."""
    depth_map: np.ndarray | None = None
    """(H, W) canonical depth of a compact view (``None``: the z of :attr:`points`)."""
    focal: float | None = None
    """Weiszfeld focal of :attr:`points` about the image centre, computed before they were dropped."""
    strided: dict[int, np.ndarray] | None = None
    """Stride -> (H/s, W/s, 3) points at the pixels ``s//2 + k s`` (what the pairwise poses read)."""

    @property
    def depth(self) -> np.ndarray:
        """(H, W) canonical depth."""
        return self.points[..., 2] if self.points is not None else self.depth_map

    def points_at(self, stride: int) -> np.ndarray:
        """(H/s, W/s, 3) points at the stride-``s`` pixels ``s//2 + k s``."""
        if self.strided is not None and stride in self.strided:
            return self.strided[stride]
        if self.points is None:
            raise KeyError(f"compact canonical view without points at stride {stride}")
        return _strided(self.points, stride)

    def compact(self, strides: Iterable[int], focal: float | None) -> CanonicalView:
        """A float32 copy without the full point map (keeps the points at ``strides`` and ``focal``)."""
        return CanonicalView(points=None, rel_depth=self.rel_depth.astype(np.float32),
                             conf=self.conf.astype(np.float32), n_pairs=self.n_pairs,
                             depth_map=self.depth.astype(np.float32), focal=focal,
                             strided={s: self.points_at(s) for s in strides})

    @property
    def nbytes(self) -> int:
        arrays = [self.points, self.rel_depth, self.conf, self.depth_map, *(self.strided or {}).values()]
        return sum(a.nbytes for a in arrays if a is not None)


def _strided(points: np.ndarray, stride: int) -> np.ndarray:
    H, W = points.shape[:2]
    off = stride // 2 if stride > 1 else 0
    return points[off::stride, off::stride][:H // stride, :W // stride].astype(np.float64, copy=True)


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


class CanonicalBuilder:
    """Canonical views built pair by pair, each image made compact once its last pair is in.

    ``degrees``: the number of pairs with geometry that each image will receive; ``finish(name, view)``
    turns a full view into what is kept (default: :meth:`CanonicalView.compact` at ``strides`` with
    no focal). :attr:`peak_open` is the largest number of images whose float64 sums were held at once.
    """

    def __init__(self, degrees: Mapping[str, int], subsample: int, strides: Iterable[int] = (),
                 finish=None):
        self.remaining = dict(degrees)
        self.subsample = subsample
        self.strides = tuple(sorted(set(strides)))
        self.finish = finish or (lambda name, view: view.compact(self.strides, None))
        self.views: dict[str, CanonicalView] = {}
        self._open: dict[str, _Accumulator] = {}
        self.peak_open = 0

    def add(self, art: PairArtefact) -> None:
        """Add both self maps of one pair with geometry."""
        for name, pts, conf in self_maps([art]):
            if name in self.views:
                raise ValueError(f"{name}: more pairs than announced")
            acc = self._open.get(name)
            if acc is None:
                acc = self._open[name] = _Accumulator(conf.shape, self.subsample)
            acc.add(pts, conf)
            self.peak_open = max(self.peak_open, len(self._open))
            self.remaining[name] -= 1
            if self.remaining[name] == 0:
                self.views[name] = self.finish(name, self._open.pop(name).result())

    def result(self) -> dict[str, CanonicalView]:
        """Every view (images whose announced pairs did not all come are finished as they are)."""
        for name in list(self._open):
            self.views[name] = self.finish(name, self._open.pop(name).result())
        return self.views
