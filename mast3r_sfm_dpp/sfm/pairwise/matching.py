"""Reciprocal nearest-neighbour matching of dense local descriptors (docs/method.md §3.3).

Pure functions on tensors, on whatever device the descriptors live. Conventions:

* Descriptor maps are ``(H, W, D)``; similarity is the dot product (the network's descriptors are
  unit vectors), computed in float32. The nearest neighbour of a pixel is searched exactly over
  **all** pixels of the other image; ties go to the lowest flat pixel index ``y * W + x``.
* Pixels are returned as ``(x, y)`` integer pixel-centre coordinates (see :mod:`mast3r_sfm_dpp.core.types`).
* Start grids are the pixels ``subsample // 2 + k * subsample`` along both axes (rows and columns
  4, 12, 20, ... for ``subsample=8``).

Speed: the similarity is evaluated in matrix-multiply blocks of ``block_size`` database rows by
``_BLOCK_ELEMENTS // block_size`` queries, so no ``HW x HW`` matrix is ever formed;
every nearest neighbour is computed once and memoised per direction (duplicated queries and the
several runs of a symmetric pair share it), and only the points that have not converged are
tracked from one iteration to the next.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from mast3r_sfm_dpp.core.checks import check_finite, check_int
from mast3r_sfm_dpp.core.config import check_field_types

_BLOCK_ELEMENTS = 1 << 20
"""Similarity entries per matrix-multiply block (4 MiB of float32: stays in the CPU caches)."""
_CHUNK = 64
"""Database rows summarised by one maximum in the first pass of :func:`nearest_neighbours`."""


@dataclass(frozen=True)
class MatchingConfig:
    """Parameters of :func:`match_pair_symmetric`.

    The defaults reproduce the official MASt3R-SfM pairwise stage (no threshold, no border filter,
    iteration to a reciprocal fixed point); ``min_conf`` and ``border`` are the filters that docs/method.md
    (§3.3, §10.3) notes are missing there and are off by default so that the alignment sees the same
    matches as the official pipeline unless asked otherwise.
    """

    subsample: int = 8
    """Grid step of the start points in both images (official: 8)."""
    max_iter: int = 10
    """Maximum number of back-and-forth iterations of a run (official: 10)."""
    block_size: int = 8192
    """Database rows per similarity block (official: 2**13)."""
    pixel_tol: float = 0.0
    """0: iterate to a reciprocal fixed point (official sparse GA). > 0: one round trip per start point,
    kept when it returns strictly closer than ``pixel_tol`` pixels (Euclidean) to its start."""
    min_conf: float = 0.0
    """Keep a match iff its confidence ``sqrt(desc_conf_i * desc_conf_j)`` is >= this (0 keeps all)."""
    border: int = 0
    """Drop matches closer than this many pixels to the edge of either image (0 keeps all)."""

    def __post_init__(self) -> None:
        check_int("subsample", "grid step of the match start points", self.subsample, 1, 1024)
        check_int("max_iter", "matching iterations", self.max_iter, 1, 10**6)
        check_int("block_size", "database rows per similarity block", self.block_size, 1, 1 << 24)
        check_finite("pixel_tol", "round-trip tolerance in pixels", self.pixel_tol, 0.0, 1e6)
        check_finite("min_conf", "smallest match confidence", self.min_conf, 0.0, 1e12)
        check_int("border", "pixels dropped at the image edges", self.border, 0, 1 << 16)
        check_field_types(self)


class PassDescriptors(NamedTuple):
    """Descriptor outputs of one ordered pass of the network for the pair (i, j)."""

    desc_i: torch.Tensor
    """(Hi, Wi, D) descriptors of image i in this pass."""
    desc_j: torch.Tensor
    """(Hj, Wj, D) descriptors of image j in this pass."""
    conf_i: torch.Tensor
    """(Hi, Wi) descriptor confidences of image i (>= 0)."""
    conf_j: torch.Tensor
    """(Hj, Wj) descriptor confidences of image j."""


def subsample_grid(height: int, width: int, subsample: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Flat indices ``y * width + x`` (Q,) int64 of the grid ``x, y = subsample // 2 + k * subsample``, row-major."""
    start = subsample // 2
    ys = torch.arange(start, max(start, height), subsample, device=device)
    xs = torch.arange(start, max(start, width), subsample, device=device)
    return (ys[:, None] * width + xs[None, :]).reshape(-1)


def flat_to_xy(index: torch.Tensor, width: int) -> torch.Tensor:
    """(M,) flat pixel indices -> (M, 2) int64 ``(x, y)``."""
    return torch.stack([index % width, torch.div(index, width, rounding_mode="floor")], dim=1)


def nearest_neighbours(queries: torch.Tensor, database: torch.Tensor, block_size: int = 8192) -> torch.Tensor:
    """Exact maximum-dot-product neighbour of every query.

    Args:
        queries: (Q, D) float32.
        database: (N, D) float32, N >= 1.
        block_size: database rows per similarity block.
    Returns:
        (Q,) int64 row of ``database`` maximising ``queries @ database.T`` (lowest row on ties).

    Two passes per block of queries: the maximum of every ``_CHUNK`` consecutive database rows is
    found with a value-only reduction (few, large operations: cheap even on a loaded machine), then
    only the winning chunk of each query is re-scored for the index.
    """
    n, dim = database.shape
    q_total = queries.shape[0]
    out = torch.empty(q_total, dtype=torch.int64, device=queries.device)
    if q_total == 0:
        return out
    n_pad = -(-n // _CHUNK) * _CHUNK
    padded = database if n_pad == n else torch.cat([database, database.new_zeros(n_pad - n, dim)])
    block = max(_CHUNK, (block_size // _CHUNK) * _CHUNK)
    q_block = max(1, _BLOCK_ELEMENTS // block)
    sim_buffer = queries.new_empty(min(block, n_pad) * min(q_block, q_total))
    chunk_max = queries.new_empty(n_pad // _CHUNK, min(q_block, q_total))
    offsets = torch.arange(_CHUNK, device=queries.device)
    for q0 in range(0, q_total, q_block):
        q = queries[q0:q0 + q_block]
        m = q.shape[0]
        q_t = q.T.contiguous()
        for d0 in range(0, n_pad, block):
            d1 = min(d0 + block, n_pad)
            sim = torch.mm(padded[d0:d1], q_t, out=sim_buffer[:(d1 - d0) * m].view(d1 - d0, m))
            chunk_max[d0 // _CHUNK:d1 // _CHUNK, :m] = sim.view(-1, _CHUNK, m).amax(dim=1)
        if n_pad > n:  # the last chunk holds padding rows: its maximum over the real rows only
            chunk_max[-1, :m] = (database[n_pad - _CHUNK:] @ q_t).amax(dim=0)
        best_chunk = chunk_max[:, :m].argmax(dim=0)
        rows = best_chunk[:, None] * _CHUNK + offsets
        sim = torch.bmm(padded.view(-1, _CHUNK, dim)[best_chunk], q[:, :, None])[:, :, 0]
        out[q0:q0 + m] = rows.gather(1, sim.masked_fill(rows >= n, -math.inf).argmax(dim=1, keepdim=True))[:, 0]
    return out


class _MemoNN:
    """Nearest neighbours of pixels of a source map among all pixels of a target map, memoised."""

    def __init__(self, source: torch.Tensor, target: torch.Tensor, block_size: int):
        self.source, self.target, self.block_size = source, target, block_size
        self.table = torch.full((source.shape[0],), -1, dtype=torch.int64, device=source.device)

    def __call__(self, index: torch.Tensor) -> torch.Tensor:
        """(Q,) flat source pixels -> (Q,) flat target pixels."""
        todo = torch.unique(index[self.table[index] < 0])
        if todo.numel():
            self.table[todo] = nearest_neighbours(self.source[todo], self.target, self.block_size)
        return self.table[index]


def _memo_pair(desc_a: torch.Tensor, desc_b: torch.Tensor, block_size: int) -> tuple[_MemoNN, _MemoNN]:
    """Memoised nearest neighbours a -> b and b -> a of two (H, W, D) descriptor maps."""
    for name, desc in (("desc_a", desc_a), ("desc_b", desc_b)):
        if desc.ndim != 3:
            raise ValueError(f"{name} must be (H, W, D), got shape {tuple(desc.shape)}")
    if desc_a.shape[-1] != desc_b.shape[-1]:
        raise ValueError(f"descriptor dimensions differ: {desc_a.shape[-1]} vs {desc_b.shape[-1]}")
    fa, fb = desc_a.reshape(-1, desc_a.shape[-1]).float(), desc_b.reshape(-1, desc_b.shape[-1]).float()
    return _MemoNN(fa, fb, block_size), _MemoNN(fb, fa, block_size)


def _check_conf(desc: torch.Tensor, conf: torch.Tensor, name: str) -> None:
    if tuple(conf.shape) != tuple(desc.shape[:2]):
        raise ValueError(f"{name} must be (H, W) = {tuple(desc.shape[:2])}, got shape {tuple(conf.shape)}")


def _reciprocal_fixed_points(start: torch.Tensor, nn12: _MemoNN, nn21: _MemoNN, max_iter: int
                             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Track start pixels of image 1 through 1->2->1 until they stop moving.

    Returns (M,) flat pixels of image 1 (unique, ascending) and their (M,) partners in image 2:
    the reciprocal pairs reached within ``max_iter`` round trips.
    """
    current = start.clone()
    active = torch.arange(start.numel(), device=start.device)
    for _ in range(max_iter):
        back = nn21(nn12(current[active]))
        moved = back != current[active]
        current[active] = back
        active = active[moved]
        if active.numel() == 0:
            break
    converged = torch.ones_like(current, dtype=torch.bool)
    converged[active] = False
    idx1 = torch.unique(current[converged])
    return idx1, nn12(idx1)


def _round_trip(start: torch.Tensor, nn12: _MemoNN, nn21: _MemoNN, width1: int, pixel_tol: float
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """One 1->2->1 trip; keep start pixels that return strictly within ``pixel_tol`` px. (M,), (M,)."""
    partner = nn12(start)
    back = nn21(partner)
    offset = flat_to_xy(back, width1) - flat_to_xy(start, width1)
    keep = (offset * offset).sum(dim=1) < pixel_tol * pixel_tol
    return start[keep], partner[keep]


def _one_way(start: torch.Tensor, nn12: _MemoNN, nn21: _MemoNN, width1: int, max_iter: int, pixel_tol: float
             ) -> tuple[torch.Tensor, torch.Tensor]:
    if pixel_tol > 0:
        return _round_trip(start, nn12, nn21, width1, pixel_tol)
    return _reciprocal_fixed_points(start, nn12, nn21, max_iter)


def _both_ways(desc_a: torch.Tensor, desc_b: torch.Tensor, subsample: int, max_iter: int, block_size: int,
               pixel_tol: float) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """The runs started from the grid of image a and from the grid of image b, as flat (idx_a, idx_b)."""
    (ha, wa), (hb, wb) = desc_a.shape[:2], desc_b.shape[:2]
    ab, ba = _memo_pair(desc_a, desc_b, block_size)
    from_a = _one_way(subsample_grid(ha, wa, subsample, desc_a.device), ab, ba, wa, max_iter, pixel_tol)
    idx_b, idx_a = _one_way(subsample_grid(hb, wb, subsample, desc_a.device), ba, ab, wb, max_iter, pixel_tol)
    return [from_a, (idx_a, idx_b)]


def _merge(runs: Sequence[tuple[torch.Tensor, torch.Tensor]], n_b: int
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Union of runs of flat pairs, de-duplicated, sorted by (idx_a, idx_b).

    Returns idx_a (M,), idx_b (M,) and (M,) the position in the concatenated runs of each pair's
    first occurrence.
    """
    idx_a = torch.cat([r[0] for r in runs])
    idx_b = torch.cat([r[1] for r in runs])
    key, inverse = torch.unique(idx_a * n_b + idx_b, return_inverse=True)
    position = torch.arange(idx_a.numel(), device=idx_a.device)
    first = torch.full_like(key, idx_a.numel()).scatter_reduce(0, inverse, position, reduce="amin")
    return torch.div(key, n_b, rounding_mode="floor"), key % n_b, first


def fast_reciprocal_nn(desc1: torch.Tensor, desc2: torch.Tensor, subsample: int = 8, max_iter: int = 10,
                       block_size: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
    """Reciprocal nearest neighbours reached from a grid of image 1 (official ``fast_reciprocal_NNs``, ``dist='dot'``).

    Every grid pixel of image 1 goes to its nearest neighbour in image 2 and back, up to ``max_iter``
    times, until the pixel of image 1 no longer moves; pixels that never settle are dropped.

    Args:
        desc1: (H1, W1, D) descriptors of image 1.
        desc2: (H2, W2, D) descriptors of image 2.
        subsample: grid step in image 1.
        max_iter: maximum number of round trips.
        block_size: database rows per similarity block.
    Returns:
        xy1 (M, 2) int64 and xy2 (M, 2) int64, columns ``(x, y)``, one row per reciprocal pair, sorted by the
        flat pixel index of image 1 (each pixel of image 1 at most once).
    """
    h1, w1 = desc1.shape[:2]
    idx1, idx2 = _reciprocal_fixed_points(subsample_grid(h1, w1, subsample, desc1.device),
                                          *_memo_pair(desc1, desc2, block_size), max_iter)
    return flat_to_xy(idx1, w1), flat_to_xy(idx2, desc2.shape[1])


def extract_correspondences(desc1: torch.Tensor, desc2: torch.Tensor, desc_conf1: torch.Tensor,
                            desc_conf2: torch.Tensor, subsample: int = 8, pixel_tol: float = 5,
                            max_iter: int = 10, block_size: int = 8192
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sparse correspondences of one pass (official ``extract_correspondences_nonsym``).

    From the grid of each image, one round trip to the other image and back; a start pixel is kept
    when it comes back strictly closer than ``pixel_tol`` pixels (Euclidean; a 5 px return is dropped
    for ``pixel_tol=5``), paired with the pixel it reached. Both directions are merged and de-duplicated.
    ``pixel_tol=0`` (no tolerance) keeps exact reciprocal pairs only, reached by iterating as
    :func:`fast_reciprocal_nn` does from both grids.

    Args:
        desc1, desc2: (H1, W1, D), (H2, W2, D) descriptors.
        desc_conf1, desc_conf2: (H1, W1), (H2, W2) descriptor confidences.
    Returns:
        xy1 (K, 2) int64, xy2 (K, 2) int64 ``(x, y)`` and conf (K,) float32 = ``min(desc_conf1, desc_conf2)``
        at the two pixels; sorted by (pixel index in image 1, pixel index in image 2).
    """
    _check_conf(desc1, desc_conf1, "desc_conf1")
    _check_conf(desc2, desc_conf2, "desc_conf2")
    runs = _both_ways(desc1, desc2, subsample, max_iter, block_size, pixel_tol)
    n2 = desc2.shape[0] * desc2.shape[1]
    idx1, idx2, _ = _merge(runs, n2)
    conf = torch.minimum(desc_conf1.reshape(-1)[idx1], desc_conf2.reshape(-1)[idx2]).float()
    return flat_to_xy(idx1, desc1.shape[1]), flat_to_xy(idx2, desc2.shape[1]), conf


def match_pair_symmetric(passes: Sequence[PassDescriptors], config: MatchingConfig = MatchingConfig()
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Matches of an unordered pair (i, j) from the descriptors of its passes (docs/method.md §3.3).

    For each pass (normally two: i->j and j->i), runs started from the grid of image i and from the
    grid of image j; the union of all runs is de-duplicated on the pixel pair (first occurrence kept,
    in the order pass, then grid i before grid j), the confidence of a match is
    ``sqrt(conf_i * conf_j)`` of the pass that produced it, and ``config.min_conf`` / ``config.border``
    are applied. At most ``2 * len(passes)`` matches per grid point.

    Args:
        passes: one :class:`PassDescriptors` per ordered pass; all of the same pair and shapes.
        config: matching parameters.
    Returns:
        xy_i (M, 2) int32, xy_j (M, 2) int32 ``(x, y)`` at network resolution and conf (M,) float32, sorted
        by (pixel index in i, pixel index in j), on the descriptors' device — the ``xy_i``/``xy_j``/
        ``match_conf`` arrays of a :class:`~mast3r_sfm_dpp.sfm.pairwise.artefact.PairArtefact`.
    """
    if not passes:
        raise ValueError("match_pair_symmetric needs at least one pass")
    (hi, wi), (hj, wj) = passes[0].desc_i.shape[:2], passes[0].desc_j.shape[:2]
    runs, confs = [], []
    for p in passes:
        if p.desc_i.shape[:2] != (hi, wi) or p.desc_j.shape[:2] != (hj, wj):
            raise ValueError("all passes must have the same image shapes")
        _check_conf(p.desc_i, p.conf_i, "conf_i")
        _check_conf(p.desc_j, p.conf_j, "conf_j")
        for idx_i, idx_j in _both_ways(p.desc_i, p.desc_j, config.subsample, config.max_iter, config.block_size,
                                       config.pixel_tol):
            runs.append((idx_i, idx_j))
            confs.append(torch.sqrt(p.conf_i.reshape(-1)[idx_i].float() * p.conf_j.reshape(-1)[idx_j].float()))
    idx_i, idx_j, first = _merge(runs, hj * wj)
    conf = torch.cat(confs)[first]
    xy_i, xy_j = flat_to_xy(idx_i, wi), flat_to_xy(idx_j, wj)
    keep = conf >= config.min_conf
    if config.border > 0:
        keep &= _inside(xy_i, hi, wi, config.border) & _inside(xy_j, hj, wj, config.border)
    return xy_i[keep].to(torch.int32), xy_j[keep].to(torch.int32), conf[keep]


def _inside(xy: torch.Tensor, height: int, width: int, border: int) -> torch.Tensor:
    """(M,) bool: pixel at least ``border`` px away from every edge."""
    x, y = xy[:, 0], xy[:, 1]
    return (x >= border) & (x < width - border) & (y >= border) & (y < height - border)
