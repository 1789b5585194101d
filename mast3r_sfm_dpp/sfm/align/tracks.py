"""Multi-view tracks from the pairwise matches of a component, and their triangulation.

A *keypoint* is an (image, pixel) node: matches are integer pixels at network resolution, so a pixel matched
in several pairs is one node. Two rules make tracks of them (:func:`build_tracks`):

* *components*: the connected components of the match graph over the nodes (union-find, as COLMAP's
  correspondence graph). On a window graph they stay small (tens of keypoints) and long in views.
* *stars*: one hop from a keypoint: each match joins the star of its endpoint with more matches. On a dense
  retrieval graph the components percolate into giant ones (on a 128-camera street 5 cm apart: 96,767 keypoints
  in one, 80 % of all keypoints in components that hold distant pixels of one image), because every hop adds the
  rounding of one more integer-pixel match; a star chains none. ``rule='auto'`` picks stars exactly there; the
  fine stage's default also takes stars wherever the matches are precise
  (:func:`~mast3r_sfm_dpp.sfm.align.refine.track_rule`).

A track that holds several pixels of one image keeps one observation there: adjacent pixels (the rounding of one
sub-pixel position through different chains of matches) are merged into their mean; pixels farther apart are
inconsistent (a wrong match, or two surfaces that project close together) and dropped. A track left with fewer
than two images is dropped (COLMAP's mapper also keeps one observation per image).

Memory is linear in the matches: the nodes, one int64 key and a few columns per observation.
"""
from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal, get_args

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class Tracks:
    """``O`` observations of ``T`` tracks, sorted by track."""

    track: np.ndarray
    """(O,) int64 track index in ``[0, T)``, non-decreasing."""
    image: np.ndarray
    """(O,) int64 image index."""
    uv: np.ndarray
    """(O, 2) float64 pixel (x, y), pixel-centre convention."""
    weight: np.ndarray
    """(O,) float64 observation weight (over its pixels, the mean of each pixel's mean match confidence)."""
    source: np.ndarray
    """(O,) int64 one match side of this node: ``k < M`` the side a of match ``k``, else side b of ``k - M``
    (to look up per-pixel data that the matches carry)."""
    num_tracks: int

    def __len__(self) -> int:
        return len(self.track)

    def select(self, keep: np.ndarray) -> tuple[Tracks, np.ndarray]:
        """The observations where ``keep`` (O,) holds, with the tracks left with fewer than two renumbered away;
        and the (T',) former indices of the surviving tracks."""
        cols = {f.name: getattr(self, f.name)[keep] for f in fields(self) if f.name != "num_tracks"}
        counts = np.bincount(cols["track"], minlength=self.num_tracks)
        alive = counts[cols["track"]] >= 2
        cols = {k: v[alive] for k, v in cols.items()}
        survivors, cols["track"] = np.unique(cols["track"], return_inverse=True)
        return Tracks(**cols, num_tracks=len(survivors)), survivors

    @property
    def lengths(self) -> np.ndarray:
        """(T,) observations per track."""
        return np.bincount(self.track, minlength=self.num_tracks)

    @property
    def starts(self) -> np.ndarray:
        """(T + 1,) first observation of each track, and ``O``."""
        return np.concatenate([[0], np.cumsum(self.lengths)])


TrackRule = Literal["auto", "components", "stars"]
RULES: tuple[str, ...] = get_args(TrackRule)
"""Track rules of :func:`build_tracks` (and :attr:`~mast3r_sfm_dpp.sfm.align.config.AlignConfig.ba_tracks`)."""
STARS_ABOVE = 0.5
"""``rule='auto'`` builds stars when more than this fraction of the keypoints lie in spread components."""


def build_tracks(img_a: np.ndarray, uv_a: np.ndarray, img_b: np.ndarray, uv_b: np.ndarray, conf: np.ndarray,
                 sizes: np.ndarray, merge_px: float = 1.0, rule: TrackRule = "auto") -> Tracks:
    """Tracks of ``M`` matches ``(img_a, uv_a) <-> (img_b, uv_b)`` (integer pixels, (M,) and (M, 2)) with
    confidences ``conf`` (M,), for images of ``sizes`` (n, 2) as (W, H).

    ``rule='components'``: the connected components of the match graph over the keypoints (union-find).
    ``rule='stars'``: one hop only: every match goes to the star of its endpoint of higher degree (more matches,
    then more confidence), and a star is that keypoint with the other ends of its matches. A keypoint can then
    be the centre of one star and a leaf of others, but no track chains the roundings of several hops.
    ``rule='auto'``: stars where the components are mostly *spread* (more than :data:`STARS_ABOVE` of the
    keypoints lie in a component that holds pixels of one image farther than ``merge_px`` apart: the match graph
    percolates into giant components, as on dense retrieval graphs), else components.

    Where a track holds several pixels of one image, they become one observation at their confidence-weighted
    mean if they lie within ``merge_px`` of each other along both axes (the rounding of one sub-pixel position
    through different chains of matches), else they are dropped. ``merge_px=0`` (the least) drops every such pixel.
    """
    if rule not in RULES:
        raise ValueError(f"unknown track rule {rule!r}: one of {', '.join(RULES)}")
    m = len(img_a)
    if m == 0:
        none = np.zeros(0, np.int64)
        return Tracks(track=none, image=none, uv=np.zeros((0, 2)), weight=np.zeros(0), source=none, num_tracks=0)
    img = np.concatenate([img_a, img_b]).astype(np.int64)
    uv = np.concatenate([uv_a, uv_b]).astype(np.int64)
    widths = sizes[:, 0].astype(np.int64)
    per_image = int((sizes[:, 0] * sizes[:, 1]).max())
    key = img * per_image + uv[:, 1] * widths[img] + uv[:, 0]
    nodes, first, node_of = np.unique(key, return_index=True, return_inverse=True)
    if rule != "stars":
        graph = coo_matrix((np.ones(m), (node_of[:m], node_of[m:])), shape=(len(nodes), len(nodes)))
        num_components, label = connected_components(graph, directed=False)
        if rule == "components" or (_spread_components(label, img[first], uv[first], num_components, len(sizes),
                                                       merge_px)[label].mean() <= STARS_ABOVE):
            node_conf = np.bincount(node_of, weights=np.concatenate([conf, conf]), minlength=len(nodes))
            node_conf /= np.bincount(node_of, minlength=len(nodes))
            # one candidate per keypoint
            return _one_per_image(label, img[first], uv[first], node_conf, first, len(sizes), merge_px)
    label, sides, weight = _stars(node_of, conf)
    return _one_per_image(label, img[sides], uv[sides], weight, sides, len(sizes), merge_px)


def _spread_components(label: np.ndarray, image: np.ndarray, uv: np.ndarray, num_components: int,
                       num_images: int, merge_px: float) -> np.ndarray:
    """(C,) whether a component holds pixels of one image farther than ``merge_px`` apart along an axis."""
    key = label * num_images + image
    order = np.argsort(key, kind="stable")
    starts = _run_starts(key[order])
    spread = np.zeros(num_components, bool)
    spread[label[order[starts]][_extent(uv[order], starts) > merge_px]] = True
    return spread


def _run_starts(sorted_key: np.ndarray) -> np.ndarray:
    """(G,) first index of each run of equal values in ``sorted_key`` (N,), N > 0."""
    return np.flatnonzero(np.r_[True, sorted_key[1:] != sorted_key[:-1]])


def _extent(uv: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """(G,) largest extent along either axis of the pixels ``uv`` (N, 2) in each run beginning at ``starts``."""
    return (np.maximum.reduceat(uv, starts) - np.minimum.reduceat(uv, starts)).max(1)


def _stars(node_of: np.ndarray, conf: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Star candidates of the ``M`` matches (``node_of`` (2M,): the keypoint of every match side; ``conf`` (M,)):
    (label, match side, weight) of every candidate, the centre of each star once (the mean confidence of its
    matches, its first match side), then the leaves."""
    m = len(conf)
    degree = np.bincount(node_of)
    conf_sum = np.bincount(node_of, weights=np.concatenate([conf, conf]))
    rank = np.empty(len(degree), np.int64)
    rank[np.lexsort((-conf_sum, -degree))] = np.arange(len(degree))
    a_leads = rank[node_of[:m]] < rank[node_of[m:]]
    k = np.arange(m)
    centre_side = np.where(a_leads, k, k + m)
    leaf_side = np.where(a_leads, k + m, k)
    star_of_match = np.unique(node_of[centre_side], return_inverse=True)[1]
    num_stars = int(star_of_match.max()) + 1
    centre_first = np.full(num_stars, 2 * m, np.int64)
    np.minimum.at(centre_first, star_of_match, centre_side)
    centre_conf = np.bincount(star_of_match, weights=conf, minlength=num_stars) / np.bincount(star_of_match)
    return (np.concatenate([np.arange(num_stars), star_of_match]), np.concatenate([centre_first, leaf_side]),
            np.concatenate([centre_conf, conf]))


def _one_per_image(label: np.ndarray, image: np.ndarray, uv: np.ndarray, conf: np.ndarray, source: np.ndarray,
                   num_images: int, merge_px: float) -> Tracks:
    """Tracks from candidate observations (track ``label``, ``image``, integer ``uv``, ``conf``, match ``source``):
    the candidates of one (track, image) merged at their confidence-weighted mean when they lie within ``merge_px``
    of each other along both axes, else dropped; then the tracks left with fewer than two images dropped."""
    track_image = label * num_images + image
    order = np.lexsort((-conf, track_image))
    starts = _run_starts(track_image[order])
    counts = np.diff(np.r_[starts, len(order)])
    uv_sorted, conf_sorted = uv[order].astype(np.float64), conf[order]
    consistent = _extent(uv_sorted, starts) <= merge_px  # a single pixel has extent 0
    weight_sum = np.add.reduceat(conf_sorted, starts)
    mean_uv = np.add.reduceat(uv_sorted * conf_sorted[:, None], starts) / weight_sum[:, None]
    head = order[starts]  # the most confident candidate of each group
    num_tracks = int(label.max()) + 1
    # sorted by track: the groups are sorted by (label, image)
    tracks = Tracks(track=label[head], image=image[head], uv=mean_uv, weight=weight_sum / counts,
                    source=source[head], num_tracks=num_tracks)
    return tracks.select(consistent)[0]


def triangulate(tracks: Tracks, rotation: np.ndarray, translation: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(T, 3) world points of every track by linear least squares (DLT normal equations on the
    observations' normalised rays, each row scaled to unit norm).

    ``rotation`` (n, 3, 3) and ``translation`` (n, 3): world-to-camera poses, ``X_cam = R X + t``;
    ``K`` (n, 3, 3) pinhole intrinsics.
    """
    i = tracks.image
    Kinv = np.linalg.inv(K)[i]
    ray = np.einsum("oij,oj->oi", Kinv, np.c_[tracks.uv, np.ones(len(i))])
    P = np.concatenate([rotation[i], translation[i][:, :, None]], 2)  # (O, 3, 4)
    rows = np.stack([ray[:, 0:1] * P[:, 2] - P[:, 0], ray[:, 1:2] * P[:, 2] - P[:, 1]], 1)  # (O, 2, 4)
    rows /= np.linalg.norm(rows, axis=-1, keepdims=True)
    A = np.einsum("oki,okj->oij", rows, rows).reshape(len(i), 16)
    AtA = np.stack([np.bincount(tracks.track, weights=A[:, k], minlength=tracks.num_tracks) for k in range(16)],
                   1).reshape(-1, 4, 4)
    _, vec = np.linalg.eigh(AtA)
    h = vec[:, :, 0]
    w = np.where(np.abs(h[:, 3]) > 1e-12, h[:, 3], 1e-12)
    return h[:, :3] / w[:, None]


def triangulation_angle(tracks: Tracks, points: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(T,) largest angle (degrees) between the rays from a track's cameras (``centers`` (n, 3)) to its point."""
    ray = points[tracks.track] - centers[tracks.image]
    ray /= np.linalg.norm(ray, axis=1, keepdims=True).clip(1e-12)
    # the angle to the track's mean ray bounds the largest pairwise angle within a factor of 2
    mean = np.stack([np.bincount(tracks.track, weights=ray[:, k], minlength=tracks.num_tracks) for k in range(3)], 1)
    mean /= np.linalg.norm(mean, axis=1, keepdims=True).clip(1e-12)
    cos = np.clip((ray * mean[tracks.track]).sum(1), -1.0, 1.0)
    largest = np.zeros(tracks.num_tracks)
    np.maximum.at(largest, tracks.track, np.degrees(np.arccos(cos)))
    return 2.0 * largest
