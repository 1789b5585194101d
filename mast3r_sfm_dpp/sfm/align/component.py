"""Orchestration: one connected component -> :class:`AlignedComponent`; a whole run -> :class:`Reconstruction`.

Pipeline per component (:mod:`mast3r_sfm_dpp.sfm.align.problem`): canonical views from its kept pairs only,
streamed pair by pair -> first intrinsics -> pairwise Procrustes similarities of every edge -> global
initialisation (rotation averaging, scales, centres) -> scale normalisation (median depth 1) -> coarse 3D
stage -> fine 2D stage (optional; its best iterate is kept when it lowers the stage's objective, else the
coarse result is) -> outputs in the input's units. ``stats['stage']`` says which stage produced the
result. :func:`align_scene` aligns every component of a :class:`~mast3r_sfm_dpp.sfm.filter.FilteredGraph`
and, given a cache folder, reuses the result of any component whose inputs did not change
(:mod:`mast3r_sfm_dpp.sfm.align.cache`).
"""
from __future__ import annotations

import copy
import logging
import os
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch

from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.geometry import intrinsics_matrix
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction, RegisteredImage
from mast3r_sfm_dpp.sfm.align import losses
from mast3r_sfm_dpp.sfm.align.cache import AlignCache, component_key
from mast3r_sfm_dpp.sfm.align.config import LEVELS, AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.align.model import SceneModel
from mast3r_sfm_dpp.sfm.align.optimize import minimize, torch_threads
from mast3r_sfm_dpp.sfm.align.problem import Problem, prepare
from mast3r_sfm_dpp.sfm.align.refine import Refined, refine, sparse_from_tracks
from mast3r_sfm_dpp.sfm.align.source import StoredArtefacts, Subset
from mast3r_sfm_dpp.sfm.dense.outputs import dense_depths, sparse_points
from mast3r_sfm_dpp.sfm.filter import FilteredGraph
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact

log = logging.getLogger(__name__)

def _set_trainable(model: SceneModel, params: list[torch.nn.Parameter]) -> None:
    chosen = {id(p) for p in params}
    for p in model.parameters():
        p.requires_grad_(id(p) in chosen)


def _check_device(cfg: AlignConfig) -> None:
    """Refuse a device this machine lacks (the config may have been edited after its checks)."""
    device = resolve_device(cfg.device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def _coarse(prob: Problem, cfg: AlignConfig, progress: bool = True) -> dict:
    model, m = prob.model, prob.matches
    params = model.stage_parameters(intrinsics=False, pp=False, depth=False)
    _set_trainable(model, params)
    half = max(cfg.niter1 // 2, 1)

    def loss_fn(it: int) -> torch.Tensor:
        scale = cfg.coarse_scale * cfg.coarse_anneal ** max(0.0, 1.0 - it / half)
        return losses.coarse_loss(model(), m, cfg.coarse_loss, scale, cfg.pixel_sigma, cfg.depth_sigma)

    with stage_timer("coarse") as timing:
        res = minimize(params, loss_fn, cfg.lr1, cfg.niter1, model.freeze_gauge, desc="coarse", progress=progress)
    dt = timing.wall_s
    hist = res.losses
    log.info("coarse stage: %d iterations (%.3g s/iter, %d matches), loss %.4g -> %.4g", len(hist),
             dt / max(len(hist), 1), len(m), hist[0] if hist else float("nan"), hist[-1] if hist else float("nan"))
    return {"coarse_iters": len(hist), "coarse_seconds": dt, "coarse_s_per_iter": dt / max(len(hist), 1),
            "coarse_loss_first": hist[0] if hist else None, "coarse_loss_last": hist[-1] if hist else None}


def _fine_learning_rates(model: SceneModel, params: list[torch.nn.Parameter], cfg: AlignConfig) -> list[float]:
    """Per parameter tensor, the learning rate of :attr:`AlignConfig.fine_step_px` (see there)."""
    if cfg.fine_step_px is None:
        return [cfg.lr2] * len(params)
    with torch.no_grad():
        focal = float(model().focal.mean())
        width = float(model.sizes[:, 0].mean())
    per_unit = {id(model.log_focal): width / 2, id(model.pp): width}
    return [cfg.fine_step_px / per_unit.get(id(p), focal) for p in params]


def _fine(prob: Problem, cfg: AlignConfig, level: str, progress: bool = True) -> dict:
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
        return (losses.fine_loss(cams, m, cfg.fine_loss, cfg.fine_scale, cfg.pixel_sigma, cfg.depth_sigma,
                                 cfg.epipolar_depth_sigma, cfg.fine_depth_weight)
                + losses.prior_loss(model, cfg.focal_prior, cfg.pp_prior, depth_sigma))

    with torch.no_grad():
        start = float(objective())
    lr = _fine_learning_rates(model, params, cfg)
    with stage_timer(level) as timing:
        res = minimize(params, lambda it: objective(), lr, cfg.niter2, model.freeze_gauge, desc=level,
                       keep_best=True, progress=progress)
    dt = timing.wall_s
    with torch.no_grad():
        end = float(objective())
    improved = end < start
    if not improved:
        log.info("%s stage did not lower its objective (%.4g -> %.4g): keeping the coarse result", level, start, end)
    log.info("%s stage: %d iterations (%.3g s/iter, %d matches), objective %.4g -> %.4g (best at iteration %s)",
             level, len(res), dt / max(len(res), 1), len(m), start, end, res.best_iter)
    return {"fine_iters": len(res), "fine_seconds": dt, "fine_s_per_iter": dt / max(len(res), 1),
            "fine_objective_start": start, "fine_objective_end": end, "fine_kept": improved,
            "fine_best_iter": res.best_iter, "fine_inliers": int(inliers.sum()), "fine_matches": len(inliers)}


def _outputs(prob: Problem, stats: dict, refined: Refined | None = None) -> AlignedComponent:
    """The component in the input's units: the model's cameras (coarse stage), or ``refined``'s (fine stage)."""
    model = prob.model
    with torch.no_grad():
        cams = model()
    depths = dense_depths(cams, prob.views, prob.starts, prob.subsample)
    if refined is None:
        rot, center = cams.rotation.double().cpu().numpy(), cams.center.double().cpu().numpy()
        focal, pp = cams.focal.double().cpu().numpy(), cams.pp.double().cpu().numpy()
        sparse = sparse_points(cams, prob.matches, prob.sizes.astype(np.int64), [m.colors for m in prob.metas],
                               prob.unit)
    else:
        rot, center, focal, pp = refined.rotation, refined.center, refined.focal, refined.pp
        depths = [d * s for d, s in zip(depths, refined.depth_scale)]
        sparse = sparse_from_tracks(refined, [m.colors for m in prob.metas], prob.unit)
    unit = prob.unit if refined is None or refined.unit is None else refined.unit
    center = center * unit
    images = []
    for i, meta in enumerate(prob.metas):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = rot[i], center[i]
        K = np.array(meta.K, np.float64) if prob.known_intrinsics else intrinsics_matrix(focal[i], pp[i, 0], pp[i, 1])
        images.append(RegisteredImage(
            name=meta.name, cam2world=c2w, K=K, size=tuple(meta.size),
            K_orig=None if meta.to_orig is None else meta.to_orig @ K, orig_size=meta.orig_size,
            depth=(depths[i] * unit).astype(np.float32), depth_conf=prob.views[i].conf.astype(np.float32),
            colors=meta.colors))
    return AlignedComponent(images=images, sparse=sparse, edges=prob.edges, stats=stats)


def _bundle(prob: Problem, cfg: AlignConfig) -> tuple[Refined | None, dict]:
    """The bundle-adjustment fine stage; ``None`` (coarse result kept) if it produced no finite cameras."""
    with stage_timer("bundle adjustment"):
        refined, stats = refine(prob, cfg)
    ok = all(np.isfinite(a).all() for a in (refined.rotation, refined.center, refined.focal, refined.depth_scale))
    if not ok:
        log.warning("bundle adjustment produced non-finite cameras: keeping the coarse result")
    log.info("bundle adjustment: %d iterations, %d tracks (%d observations), median reprojection error %.3g px",
             stats["fine_iters"], stats["tracks_final"], stats["observations_final"],
             stats["reprojection_error_px_median"] or float("nan"))
    return (refined if ok else None), dict(stats, fine_kept=ok)


def align_component_levels(artefacts: Sequence[PairArtefact], images: Mapping[str, ImageMeta] | None = None,
                           config: AlignConfig | None = None, levels: Iterable[str] = LEVELS,
                           progress: bool = True) -> dict[str, AlignedComponent]:
    """Align one connected component at several levels, sharing the setup and the coarse stage.

    ``artefacts``: the component's kept pairs (pairs without matches are ignored), any sequence (read in
    a few streaming passes, e.g. :class:`~mast3r_sfm_dpp.sfm.align.source.StoredArtefacts`); ``images``:
    optional per-image metadata by name. Raises ``ValueError`` if the pairs with matches do not connect
    all images.
    """
    cfg = config or AlignConfig()
    levels = list(levels)
    unknown = [lv for lv in levels if lv not in LEVELS]
    if unknown:
        raise ValueError(f"unknown levels {unknown}; choose from {LEVELS}")
    artefacts = artefacts if isinstance(artefacts, Sequence) else list(artefacts)
    _check_device(cfg)
    with torch_threads(cfg.num_threads):
        with stage_timer("align setup"):
            prob = prepare(artefacts, images, cfg)
        log.info("setup: %d images, %d pairs, %d matches (%s init)", len(prob.names), len(prob.pairs),
                 len(prob.matches), prob.stats.get("init"))
        base = {"images": len(prob.names), "pairs": len(prob.pairs), "matches": len(prob.matches),
                "unit": prob.unit, "setup_seconds": prob.setup_seconds, **prob.stats}
        base.update(_coarse(prob, cfg, progress))
        coarse_state = copy.deepcopy(prob.model.state_dict())
        out = {}
        for level in levels:
            prob.model.load_state_dict(coarse_state)
            out[level] = finish_level(prob, cfg, level, base, progress)
    return out


def finish_level(prob: Problem, cfg: AlignConfig, level: str, base: dict, progress: bool = True) -> AlignedComponent:
    """The component at ``level`` from ``prob``'s model at its coarse optimum: the fine stage of ``cfg`` (bundle
    adjustment or Adam; none for ``'coarse'``), then the outputs. ``base``: the statistics of setup and coarse
    stage, copied into the result's."""
    stats = dict(base, level=level, stage="coarse")
    refined = None
    if level != "coarse" and cfg.niter2 > 0:
        if cfg.fine_solver == "ba":
            refined, fine_stats = _bundle(prob, cfg)
            stats.update(fine_stats)
        else:
            stats.update(_fine(prob, cfg, level, progress))
        if stats["fine_kept"]:
            stats["stage"] = level
    return _outputs(prob, stats, refined)


def align_component(artefacts: Sequence[PairArtefact], images: Mapping[str, ImageMeta] | None = None,
                    config: AlignConfig | None = None, progress: bool = True) -> AlignedComponent:
    """Align one connected component at ``config.level`` (see :func:`align_component_levels`)."""
    cfg = config or AlignConfig()
    return align_component_levels(artefacts, images, cfg, [cfg.level], progress)[cfg.level]


def load_artefacts(store: ArtefactStore) -> list[PairArtefact]:
    """Every readable artefact of ``store`` (unreadable ones are logged and skipped)."""
    out = []
    for key in store.keys():
        try:
            out.append(store.load(key))
        except Exception as exc:  # noqa: BLE001 - ArtefactError and OS errors alike: report, go on
            log.warning("skipping artefact %s: %s", store.path(key), exc)
    return out


def align_scene(source: ArtefactStore | Sequence[PairArtefact], graph: FilteredGraph,
                images: Mapping[str, ImageMeta] | None = None, config: AlignConfig | None = None,
                cache: AlignCache | str | os.PathLike | None = None, progress: bool = True) -> Reconstruction:
    """Align every component of ``graph`` (with >= 2 images) independently; nothing is filtered here.

    ``source``: the artefacts that ``graph`` was filtered from, in the order of ``graph.edges`` (any
    sequence; an :class:`ArtefactStore` is read lazily in the order of its keys). ``cache``: a folder (or
    :class:`~mast3r_sfm_dpp.sfm.align.cache.AlignCache`) keeping each component's result under a key of
    its pairs' content, the alignment config and the image metadata: a rerun with the same inputs
    (e.g. after a crash during export, or with other export options) reads the result back instead of
    optimising again.
    """
    artefacts = StoredArtefacts(source) if isinstance(source, ArtefactStore) else source
    if not isinstance(artefacts, Sequence):
        artefacts = list(artefacts)
    if len(artefacts) != len(graph.edges):
        raise ValueError(f"{len(artefacts)} artefacts for a graph of {len(graph.edges)} edges")
    cfg = config or AlignConfig()
    store = cache if isinstance(cache, AlignCache) or cache is None else AlignCache(cache)
    components, unregistered = [], dict(graph.isolated)
    for k, comp in enumerate(graph.components):
        with stage_timer(f"align component {k}"):
            result = _align_cached(k, comp, Subset(artefacts, graph.component_edges(k)), images, cfg, store, progress,
                                   unregistered)
        if result is not None:
            components.append(result)
    return Reconstruction(components=components, unregistered=unregistered)


def _align_cached(k: int, comp: list[str], arts: Sequence[PairArtefact], images: Mapping[str, ImageMeta] | None,
                  cfg: AlignConfig, store: AlignCache | None, progress: bool,
                  unregistered: dict[str, str]) -> AlignedComponent | None:
    """Component ``k`` read from ``store`` or aligned (and stored); None, with its images added to
    ``unregistered``, when its network output is unusable."""
    key = None
    try:
        if store is not None:
            key = component_key(arts, images, cfg)
            cached = store.load(key, images)
            if cached is not None:
                log.info("component %d: %d images, alignment read from the cache", k, len(comp))
                return cached
        log.info("aligning component %d: %d images", k, len(comp))
        result = align_component(arts, images, cfg, progress)
    except ValueError as exc:  # unusable network output for this component: report it, align the others
        log.warning("component %d (%d images) not aligned: %s", k, len(comp), exc)
        unregistered.update({name: f"alignment of its component failed: {exc}" for name in comp})
        return None
    if store is not None:
        store.save(key, result)
    return result
