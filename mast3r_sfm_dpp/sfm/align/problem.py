"""Everything derived from a component's pairs before optimisation, read in streaming passes.

1. Headers (names, shapes, match counts; :func:`~mast3r_sfm_dpp.sfm.align.source.pair_header`).
2. Canonical views, pair by pair (:class:`~mast3r_sfm_dpp.sfm.align.canonical.CanonicalBuilder`), in an
   order that completes images early; each completed image keeps only compact float32 maps, its focal
   estimate and its points at the partner-map stride.
3. Per pair: the match columns (compact dtypes) and the two pairwise Procrustes similarities (one per
   decoder pass), then the pair's maps are released.
4. First poses: rotation averaging, scales and centres over every edge (``init='global'``, default) or
   composition along the maximum spanning tree (``init='tree'``), then the scene is normalised to
   median depth 1 and the :class:`~mast3r_sfm_dpp.sfm.align.model.SceneModel` is built.

Peak memory: the compact views (about 12 bytes per pixel and image), the match columns (about 40 bytes
per match, then the optimisation tensors) and one pair's maps; never all pairs' maps at once.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.geometry import pixel_grid
from mast3r_sfm_dpp.sfm.align.averaging import EdgePoses, average_poses
from mast3r_sfm_dpp.sfm.align.canonical import CanonicalBuilder, CanonicalView
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.init import (
    PoseInit,
    compose_tree,
    relative_pose,
    spanning_tree,
    weiszfeld_focal,
)
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta, metas_for
from mast3r_sfm_dpp.sfm.align.matches import (
    MatchSet,
    anchor_starts,
    match_set,
    pair_columns,
)
from mast3r_sfm_dpp.sfm.align.model import SceneModel
from mast3r_sfm_dpp.sfm.align.source import PairHeader, pair_header
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

log = logging.getLogger(__name__)


@dataclass
class Problem:
    """A component ready to optimise."""

    names: list[str]
    pairs: list[tuple[int, int, PairHeader]]
    """``(i, j, header)`` with ``i < j`` (by name), in name order; the header as given (maybe ``(j, i)``)."""
    views: list[CanonicalView]
    metas: list[ImageMeta]
    sizes: np.ndarray
    starts: np.ndarray
    unit: float
    """Length of one normalised unit in the input's units."""
    subsample: int
    known_intrinsics: bool
    """Report the given ``K`` of every image unchanged."""
    model: SceneModel
    matches: MatchSet
    setup_seconds: float
    stats: dict = field(default_factory=dict)
    """Setup statistics (initialisation residuals, memory of the views and matches)."""

    @property
    def edges(self) -> list[tuple[str, str]]:
        return [(self.names[i], self.names[j]) for i, j, _ in self.pairs]


def _focal_guess(view: CanonicalView, meta: ImageMeta, cfg: AlignConfig) -> float | None:
    if cfg.known_intrinsics or not np.mean(view.depth > 0) > 0.5:  # (the latter is refused right after)
        return None
    return weiszfeld_focal(view.points, (meta.size[0] / 2, meta.size[1] / 2), cfg.weiszfeld_iters)


def _intrinsics(views: list[CanonicalView], metas: list[ImageMeta], cfg: AlignConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n,) focals and (n, 2) principal points to start from (or keep, with known intrinsics)."""
    if cfg.known_intrinsics:
        missing = [m.name for m in metas if m.K is None]
        if missing:
            raise UserError(f"known intrinsics requested but no K given for images {missing}")
        return (np.array([(m.K[0, 0] + m.K[1, 1]) / 2 for m in metas]),
                np.array([[m.K[0, 2], m.K[1, 2]] for m in metas]))
    pp = np.array([[m.size[0] / 2, m.size[1] / 2] for m in metas], np.float64)
    focal = np.array([v.focal for v in views], np.float64)
    if cfg.shared_intrinsics:
        if len({tuple(m.size) for m in metas}) > 1:
            raise UserError(f"shared intrinsics need one image size, got {sorted({tuple(m.size) for m in metas})}")
        w = np.array([v.conf.mean() for v in views], np.float64)
        focal = np.full_like(focal, (w * focal).sum() / w.sum())
    return focal, pp


def _anchor_depths(view: CanonicalView, subsample: int) -> np.ndarray:
    """(A,) canonical depths at the anchor pixels, cell-major (the order of :func:`cell_index`)."""
    grid = pixel_grid(*view.conf.shape, subsample)
    return view.depth[grid[..., 1], grid[..., 0]].ravel().astype(np.float64)


def _oriented(art: PairArtefact, flip: bool) -> PairArtefact:
    return art.swapped() if flip else art


def prepare(artefacts: Sequence[PairArtefact], images: Mapping[str, ImageMeta] | None, cfg: AlignConfig) -> Problem:
    """Read the pairs of one component and build its :class:`Problem` (see the module docstring).

    Pairs without matches are ignored. Raises ``ValueError`` when no pair has matches, when the pairs
    do not connect all images or when a point map is mostly behind its camera.
    """
    t0 = time.perf_counter()
    headers = [pair_header(artefacts, k) for k in range(len(artefacts))]
    used = []
    for k, h in enumerate(headers):
        if h.num_matches == 0 or not h.has_geometry:
            log.info("pair %s / %s ignored: no matches", h.image_i, h.image_j)
            continue
        used.append(k)
    if not used:
        raise ValueError("no pair with matches to align")
    used.sort(key=lambda k: tuple(sorted((headers[k].image_i, headers[k].image_j))))
    names = sorted({n for k in used for n in (headers[k].image_i, headers[k].image_j)})
    index = {n: k for k, n in enumerate(names)}
    all_metas = metas_for([headers[k] for k in used], images)
    metas = [all_metas[n] for n in names]
    pairs = []  # (i, j, source index, flip)
    for k in used:
        h = headers[k]
        a, b = index[h.image_i], index[h.image_j]
        pairs.append((min(a, b), max(a, b), k, a > b))
    n, s = len(names), cfg.subsample
    # spanning tree first: a disconnected component fails before any map is read
    weights = [headers[k].weight for _, _, k, _ in pairs]
    tree = spanning_tree(n, [(i, j) for i, j, _, _ in pairs], weights)
    root = tree[0][0] if tree else 0

    # pass 1: canonical views, images completed early (pairs ordered by their later image)
    degrees: dict[str, int] = {}
    for i, j, _, _ in pairs:
        for v in (i, j):
            degrees[names[v]] = degrees.get(names[v], 0) + 1
    strides = {headers[k].partner_stride for _, _, k, _ in pairs}
    builder = CanonicalBuilder(degrees, s, strides,
                               finish=lambda name, v: v.compact(strides, _focal_guess(v, all_metas[name], cfg)))
    for _, _, k, _ in sorted(pairs, key=lambda p: (p[1], p[0])):
        builder.add(artefacts[k])
    canon = builder.result()
    views = [canon[name] for name in names]
    for name, view in zip(names, views):
        if not np.mean(view.depth > 0) > 0.5:
            raise ValueError(f"{name}: its point map is mostly behind the camera")
    focal0, pp0 = _intrinsics(views, metas, cfg)
    starts = anchor_starts([tuple(m.size) for m in metas], s)

    # pass 2: match columns and both pairwise similarities of every pair
    columns, rel = [], {}
    for p, (i, j, k, flip) in enumerate(pairs):
        art = _oriented(artefacts[k], flip)
        columns.append(pair_columns(p, i, j, art, views, starts, s))
        rel[(i, j)] = relative_pose(art, views[j], views[i])
        rel[(j, i)] = relative_pose(art.swapped(), views[i], views[j])
        del art
    t_read = time.perf_counter() - t0

    anchors = [_anchor_depths(v, s) for v in views]
    med = np.array([np.median(a) for a in anchors])
    if cfg.init == "tree":
        init = compose_tree(n, tree, rel)
        init_stats = {"init": "tree"}
    else:
        edge_list = list(rel)
        pair_weight = {(i, j): w for (i, j, _, _), w in zip(pairs, weights)}
        edges = EdgePoses(
            i=np.array([e[0] for e in edge_list]), j=np.array([e[1] for e in edge_list]),
            scale=np.array([rel[e][0] for e in edge_list]), rotation=np.stack([rel[e][1] for e in edge_list]),
            translation=np.stack([rel[e][2] for e in edge_list]),
            weight=np.array([max(pair_weight[(min(e), max(e))], 1e-6) for e in edge_list]),
            depth=med[[e[0] for e in edge_list]])
        g = average_poses(n, edges, root)
        init = PoseInit(rotation=g.rotation, center=g.center, scale=g.scale, root=root)
        res = g.rotation_residual_deg
        init_stats = {"init": "global", "init_rotation_residual_deg_median": float(np.median(res)),
                      "init_rotation_residual_deg_max": float(res.max()),
                      "init_downweighted_edges": int((g.edge_weight < 0.5).sum())}
    unit = float(np.median(init.scale * med))
    if not np.isfinite(unit) or unit <= 0:
        raise ValueError(f"degenerate canonical depths (median {unit})")
    dtype = getattr(torch, cfg.dtype)
    device = torch.device(cfg.device)
    model = SceneModel(init.rotation, init.center / unit, init.scale * med / unit, focal0, pp0,
                       np.array([m.size for m in metas], np.float64),
                       np.concatenate([a / m for a, m in zip(anchors, med)]),
                       np.repeat(np.arange(n), np.diff(starts)), init.root,
                       cfg.shared_intrinsics and not cfg.known_intrinsics, dtype, device)
    matches = match_set(columns, np.array([(i, j) for i, j, _, _ in pairs], np.int64), dtype, device)
    del columns
    stats = dict(init_stats, read_seconds=t_read, canonical_peak_open=builder.peak_open,
                 views_mb=sum(v.nbytes for v in views) / 2**20,
                 matches_mb=sum(t.element_size() * t.numel() for t in vars(matches).values()) / 2**20)
    return Problem(names, [(i, j, headers[k]) for i, j, k, _ in pairs], views, metas,
                   np.array([m.size for m in metas], np.float64), starts, unit, s, cfg.known_intrinsics, model,
                   matches, time.perf_counter() - t0, stats)
