"""Orchestration: one connected component -> :class:`AlignedComponent`; a whole run -> :class:`Reconstruction`.

Pipeline per component: canonical views from its kept pairs only -> first intrinsics -> maximum spanning
tree and Procrustes poses -> scale normalisation (median depth 1) -> coarse 3D stage -> fine 2D stage
(optional, kept only if it lowers its own objective) -> outputs in the input's units.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass
from typing import Iterable, Mapping

import numpy as np
import torch

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction, RegisteredImage
from mast3r_sfm_dpp.sfm.align import losses
from mast3r_sfm_dpp.sfm.align.canonical import CanonicalView, canonical_views
from mast3r_sfm_dpp.sfm.align.config import LEVELS, AlignConfig
from mast3r_sfm_dpp.sfm.align.dense import dense_depths, sparse_points
from mast3r_sfm_dpp.sfm.align.geometry import intrinsics_matrix, pixel_grid
from mast3r_sfm_dpp.sfm.align.init import (
    edge_weight,
    initial_poses,
    spanning_tree,
    weiszfeld_focal,
)
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta, metas_for
from mast3r_sfm_dpp.sfm.align.matches import MatchSet, anchor_starts, condense
from mast3r_sfm_dpp.sfm.align.model import SceneModel
from mast3r_sfm_dpp.sfm.align.optimize import minimize, torch_threads
from mast3r_sfm_dpp.sfm.filter import (
    DEFAULT_MIN_MATCHES,
    DEFAULT_TAU,
    FilteredGraph,
    filter_graph,
)
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact

log = logging.getLogger(__name__)


@dataclass
class _Problem:
    """Everything derived from the artefacts before optimisation."""

    names: list[str]
    pairs: list[tuple[int, int, PairArtefact]]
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


def _oriented_pairs(artefacts: Iterable[PairArtefact]) -> list[PairArtefact]:
    """Pairs with matches, each oriented with ``image_i < image_j`` and sorted by names (order-independent)."""
    out = []
    for art in artefacts:
        if art.num_matches == 0:
            log.info("pair %s / %s ignored: no matches", art.image_i, art.image_j)
            continue
        out.append(art if art.image_i < art.image_j else art.swapped())
    return sorted(out, key=lambda a: (a.image_i, a.image_j))


def _intrinsics(views: list[CanonicalView], metas: list[ImageMeta], cfg: AlignConfig) -> tuple[np.ndarray, np.ndarray]:
    """(n,) focals and (n, 2) principal points to start from (or keep, with known intrinsics)."""
    if cfg.known_intrinsics:
        missing = [m.name for m in metas if m.K is None]
        if missing:
            raise UserError(f"known intrinsics requested but no K given for images {missing}")
        return (np.array([(m.K[0, 0] + m.K[1, 1]) / 2 for m in metas]),
                np.array([[m.K[0, 2], m.K[1, 2]] for m in metas]))
    pp = np.array([[m.size[0] / 2, m.size[1] / 2] for m in metas], np.float64)
    focal = np.array([weiszfeld_focal(v.points, tuple(c), cfg.weiszfeld_iters) for v, c in zip(views, pp)])
    if cfg.shared_intrinsics:
        if len({tuple(m.size) for m in metas}) > 1:
            raise UserError(f"shared intrinsics need one image size, got {sorted({tuple(m.size) for m in metas})}")
        w = np.array([v.conf.mean() for v in views])
        focal = np.full_like(focal, (w * focal).sum() / w.sum())
    return focal, pp


def _anchor_depths(view: CanonicalView, subsample: int) -> np.ndarray:
    """(A,) canonical depths at the anchor pixels, cell-major (the order of :func:`cell_index`)."""
    grid = pixel_grid(*view.conf.shape, subsample)
    return view.depth[grid[..., 1], grid[..., 0]].ravel()


def _prepare(artefacts: Iterable[PairArtefact], images: Mapping[str, ImageMeta] | None, cfg: AlignConfig) -> _Problem:
    t0 = time.perf_counter()
    arts = _oriented_pairs(artefacts)
    if not arts:
        raise ValueError("no pair with matches to align")
    names = sorted({n for a in arts for n in (a.image_i, a.image_j)})
    index = {n: k for k, n in enumerate(names)}
    all_metas = metas_for(arts, images)
    metas = [all_metas[n] for n in names]
    canon = canonical_views(arts, cfg.subsample)
    views = [canon[n] for n in names]
    for name, view in zip(names, views):
        if not np.mean(view.depth > 0) > 0.5:
            raise ValueError(f"{name}: its point map is mostly behind the camera")
    pairs = [(index[a.image_i], index[a.image_j], a) for a in arts]
    focal0, pp0 = _intrinsics(views, metas, cfg)
    tree = spanning_tree(len(names), [(i, j) for i, j, _ in pairs], [edge_weight(a) for _, _, a in pairs])
    oriented = {}
    for i, j, a in pairs:
        oriented[(i, j)], oriented[(j, i)] = a, a.swapped()
    init = initial_poses(len(names), tree, oriented, views)
    sizes = np.array([m.size for m in metas], np.float64)
    s = cfg.subsample
    anchors = [_anchor_depths(v, s) for v in views]
    med = np.array([np.median(a) for a in anchors])
    unit = float(np.median(init.scale * med))
    if not np.isfinite(unit) or unit <= 0:
        raise ValueError(f"degenerate canonical depths (median {unit})")
    starts = anchor_starts([tuple(m.size) for m in metas], s)
    dtype = getattr(torch, cfg.dtype)
    model = SceneModel(init.rotation, init.center / unit, init.scale * med / unit, focal0, pp0, sizes,
                       np.concatenate([a / m for a, m in zip(anchors, med)]),
                       np.repeat(np.arange(len(names)), np.diff(starts)), init.root,
                       cfg.shared_intrinsics and not cfg.known_intrinsics, dtype, cfg.device)
    matches = condense(pairs, views, starts, s, dtype, cfg.device)
    return _Problem(names, pairs, views, metas, sizes, starts, unit, s, cfg.known_intrinsics, model, matches,
                    time.perf_counter() - t0)


def _set_trainable(model: SceneModel, params: list[torch.nn.Parameter]) -> None:
    chosen = {id(p) for p in params}
    for p in model.parameters():
        p.requires_grad_(id(p) in chosen)


def _coarse(prob: _Problem, cfg: AlignConfig) -> dict:
    model, m = prob.model, prob.matches
    params = model.stage_parameters(intrinsics=False, pp=False, depth=False)
    _set_trainable(model, params)
    half = max(cfg.niter1 // 2, 1)

    def loss_fn(it: int) -> torch.Tensor:
        scale = cfg.coarse_scale * cfg.coarse_anneal ** max(0.0, 1.0 - it / half)
        return losses.coarse_loss(model(), m, cfg.coarse_loss, scale, cfg.pixel_sigma, cfg.depth_sigma)

    t0 = time.perf_counter()
    hist = minimize(params, loss_fn, cfg.lr1, cfg.niter1, model.freeze_gauge, desc="coarse")
    dt = time.perf_counter() - t0
    return {"coarse_iters": len(hist), "coarse_seconds": dt, "coarse_s_per_iter": dt / max(len(hist), 1),
            "coarse_loss_first": hist[0] if hist else None, "coarse_loss_last": hist[-1] if hist else None}


def _fine(prob: _Problem, cfg: AlignConfig, level: str) -> dict:
    model = prob.model
    with torch.no_grad():
        r = losses.coarse_residuals(model(), prob.matches, cfg.pixel_sigma, cfg.depth_sigma)
    inliers = r <= cfg.fine_outlier_factor * cfg.coarse_scale
    m = prob.matches.select(inliers)
    opt_depth = level == "refine+depth"
    params = model.stage_parameters(intrinsics=not cfg.known_intrinsics, pp=cfg.opt_pp, depth=opt_depth)
    _set_trainable(model, params)
    depth_sigma = cfg.depth_prior if opt_depth else None

    def objective() -> torch.Tensor:
        cams = model()
        return (losses.fine_loss(cams, m, cfg.fine_loss, cfg.fine_scale, cfg.pixel_sigma, cfg.depth_sigma)
                + losses.prior_loss(model, cfg.focal_prior, cfg.pp_prior, depth_sigma))

    with torch.no_grad():
        start = float(objective())
    before = copy.deepcopy(model.state_dict())
    t0 = time.perf_counter()
    hist = minimize(params, lambda it: objective(), cfg.lr2, cfg.niter2, model.freeze_gauge, desc=level)
    dt = time.perf_counter() - t0
    with torch.no_grad():
        end = float(objective())
    improved = end < start
    if not improved:
        log.info("%s stage did not lower its objective (%.4g -> %.4g): keeping the coarse result", level, start, end)
        model.load_state_dict(before)
    return {"fine_iters": len(hist), "fine_seconds": dt, "fine_s_per_iter": dt / max(len(hist), 1),
            "fine_objective_start": start, "fine_objective_end": end, "fine_kept": improved,
            "fine_inliers": int(inliers.sum()), "fine_matches": len(inliers)}


def _outputs(prob: _Problem, stats: dict) -> AlignedComponent:
    model = prob.model
    with torch.no_grad():
        cams = model()
    rot = cams.rotation.double().cpu().numpy()
    center = cams.center.double().cpu().numpy() * prob.unit
    focal, pp = cams.focal.double().cpu().numpy(), cams.pp.double().cpu().numpy()
    depths = dense_depths(cams, prob.views, prob.starts, prob.subsample)
    images = []
    for i, meta in enumerate(prob.metas):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rot[i], center[i]
        K = np.array(meta.K, np.float64) if prob.known_intrinsics else intrinsics_matrix(focal[i], pp[i, 0], pp[i, 1])
        images.append(RegisteredImage(
            name=meta.name, cam2world=c2w, K=K, size=tuple(meta.size),
            K_orig=None if meta.to_orig is None else meta.to_orig @ K, orig_size=meta.orig_size,
            depth=(depths[i] * prob.unit).astype(np.float32), depth_conf=prob.views[i].conf.astype(np.float32),
            colors=meta.colors))
    sparse = sparse_points(cams, prob.matches, prob.sizes.astype(np.int64), [m.colors for m in prob.metas], prob.unit)
    edges = [(a.image_i, a.image_j) for _, _, a in prob.pairs]
    return AlignedComponent(images=images, sparse=sparse, edges=edges, stats=stats)


def align_component_levels(artefacts: Iterable[PairArtefact], images: Mapping[str, ImageMeta] | None = None,
                           config: AlignConfig | None = None, levels: Iterable[str] = LEVELS
                           ) -> dict[str, AlignedComponent]:
    """Align one connected component at several levels, sharing the setup and the coarse stage.

    ``artefacts``: the component's kept pairs (pairs without matches are ignored); ``images``: optional
    per-image metadata by name. Raises ``ValueError`` if the pairs with matches do not connect all images.
    """
    cfg = config or AlignConfig()
    levels = list(levels)
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown:
        raise ValueError(f"unknown levels {unknown}; choose from {LEVELS}")
    with torch_threads(cfg.num_threads):
        prob = _prepare(artefacts, images, cfg)
        base = {"images": len(prob.names), "pairs": len(prob.pairs), "matches": len(prob.matches),
                "unit": prob.unit, "setup_seconds": prob.setup_seconds}
        base.update(_coarse(prob, cfg))
        coarse_state = copy.deepcopy(prob.model.state_dict())
        out = {}
        for level in levels:
            prob.model.load_state_dict(coarse_state)
            stats = dict(base, level=level)
            if level != "coarse" and cfg.niter2 > 0:
                stats.update(_fine(prob, cfg, level))
            out[level] = _outputs(prob, stats)
    return out


def align_component(artefacts: Iterable[PairArtefact], images: Mapping[str, ImageMeta] | None = None,
                    config: AlignConfig | None = None) -> AlignedComponent:
    """Align one connected component at ``config.level`` (see :func:`align_component_levels`)."""
    cfg = config or AlignConfig()
    return align_component_levels(artefacts, images, cfg, [cfg.level])[cfg.level]


def load_artefacts(store: ArtefactStore) -> list[PairArtefact]:
    """Every readable artefact of ``store`` (unreadable ones are logged and skipped)."""
    out = []
    for key in store.keys():
        try:
            out.append(store.load(key))
        except Exception as exc:  # noqa: BLE001 - ArtefactError and OS errors alike: report, go on
            log.warning("skipping artefact %s: %s", store.path(key), exc)
    return out


def align_scene(source: ArtefactStore | Iterable[PairArtefact], images: Mapping[str, ImageMeta] | None = None,
                tau: float = DEFAULT_TAU, filter_enabled: bool = True, min_matches: int = DEFAULT_MIN_MATCHES,
                config: AlignConfig | None = None, names: Iterable[str] | None = None,
                graph: FilteredGraph | None = None) -> Reconstruction:
    """Filter the graph at ``tau`` and align every component with >= 2 images independently.

    ``names``: every input image (default: those of ``images`` and of the artefacts), so that images in no
    pair are reported. ``graph``: a precomputed :func:`~mast3r_sfm_dpp.sfm.filter.filter_graph` result of the same
    artefacts (then ``tau``, ``filter_enabled`` and ``min_matches`` are not used).
    """
    artefacts = load_artefacts(source) if isinstance(source, ArtefactStore) else list(source)
    all_names = list(dict.fromkeys([*(names or []), *(images or {})]))
    graph = graph or filter_graph(artefacts, tau, min_matches, filter_enabled, images=all_names)
    components, unregistered = [], dict(graph.isolated)
    for k, comp in enumerate(graph.components):
        log.info("aligning component %d: %d images", k, len(comp))
        arts = [artefacts[e] for e in graph.component_edges(k)]
        try:
            components.append(align_component(arts, images, config))
        except ValueError as exc:  # unusable network output for this component: report it, align the others
            log.warning("component %d (%d images) not aligned: %s", k, len(comp), exc)
            unregistered.update({name: f"alignment of its component failed: {exc}" for name in comp})
    return Reconstruction(components=components, unregistered=unregistered)
