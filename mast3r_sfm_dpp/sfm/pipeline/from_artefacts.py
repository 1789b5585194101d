"""Filtering, alignment and export from pair artefacts (:func:`reconstruct_from_artefacts`): the second half
of ``run`` and all of ``align``."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from heads.vote import keep
from mast3r_sfm_dpp.core.checks import check_sequence, check_type
from mast3r_sfm_dpp.core.errors import NothingToDo, UserError
from mast3r_sfm_dpp.core.jsonsafe import write_json
from mast3r_sfm_dpp.core.staging import StagedOutput
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.sfm.align.component import align_scene
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.export.splat import SplatSource, check_splat_source
from mast3r_sfm_dpp.sfm.export.writer import export_reconstruction
from mast3r_sfm_dpp.sfm.filter import FilteredGraph, filter_graph, write_scene_graph
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.masks import mask_artefacts, mask_depth_confidence
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

from .inputs import prepare_output, staged
from .run_config import Aligner, RunConfig, check_config

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """What a run produced (also on disk in ``out``)."""

    reconstruction: Reconstruction
    graph: FilteredGraph
    """Every evaluated edge with its scores and decision, components, isolated images."""
    artefacts: list[PairArtefact]
    out: OutputLayout
    report: dict
    skipped_images: dict[str, str]
    """Input files that were not used, with the reason."""
    images: dict[str, ImageMeta] | None = None
    """Metadata of every valid input image (None when the caller gave none)."""
    image_folder: Path | None = None
    """The input folder (None when the caller gave none)."""


def _check_reconstruct_arguments(artefacts, images, out, config, names, aligner) -> None:
    """The types of :func:`reconstruct_from_artefacts`'s arguments (``TypeError`` naming the first bad one)."""
    artefacts = check_sequence("artefacts", artefacts, "PairArtefacts")
    for k, art in enumerate(artefacts if isinstance(artefacts, (list, tuple)) else ()):  # lazy ones load later
        check_type(f"artefacts[{k}]", art, PairArtefact, "a PairArtefact")
    if images is not None:
        check_type("images", images, dict, "a dict of ImageMeta by image name, or None")
        for name, meta in images.items():
            check_type(f"images[{name!r}]", meta, ImageMeta, "an ImageMeta")
    check_type("out", out, (str, os.PathLike), "an output folder path")
    if config is not None:
        check_type("config", config, RunConfig, "a RunConfig or None")
    if names is not None:
        for k, name in enumerate(check_sequence("names", names, "image names")):
            check_type(f"names[{k}]", name, str, "an image name")
    if aligner is not None and not callable(aligner):
        raise TypeError(f"aligner must be callable like align_scene, got {type(aligner).__name__}")


def reconstruct_from_artefacts(artefacts: list[PairArtefact], images: dict[str, ImageMeta] | None,
                               out: str | os.PathLike, config: RunConfig | None = None,
                               names: list[str] | None = None, skipped: dict[str, str] | None = None,
                               timings: dict[str, float] | None = None, aligner: Aligner | None = None,
                               image_folder: str | os.PathLike | None = None,
                               report_extra: dict | None = None, progress: bool = True) -> RunResult:
    """Filtering, alignment and export from pair artefacts of any pairwise predictor.

    ``images``: per-image metadata (sizes, ``to_orig``, colours) by name, or None (derived from the
    artefacts); ``names``: every input image, so that images in no pair are reported; ``aligner``: the back end
    (:data:`Aligner`, default the MASt3R-SfM alignment; its ``undistort`` method, if any, undistorts the
    photos of ``export_splat``); ``image_folder``: the photos (needed by ``config.export_splat``);
    ``report_extra``: more keys for ``report.json`` (e.g. ``changes``, :func:`input_changes`); ``progress``:
    progress bars of the alignment and the export (not of a custom ``aligner``). Arguments of the
    wrong type are refused first (``TypeError`` naming the argument), before anything in ``out`` is touched.
    """
    _check_reconstruct_arguments(artefacts, images, out, config, names, aligner)
    cfg = check_config(config or RunConfig())
    layout = OutputLayout(Path(out))
    prepare_output(layout)
    with staged(layout, "align") as stage:
        report, recon, graph = _align_and_export(artefacts, images, layout, stage, cfg, names, skipped, timings,
                                                 aligner, image_folder, report_extra, progress)
    log.info("done: %d component(s), %d unregistered image(s); outputs in %s", len(recon.components),
             len(recon.unregistered), layout.root)
    return RunResult(recon, graph, list(artefacts), layout, report, dict(skipped or {}), images,
                     None if image_folder is None else Path(image_folder))


def _align_and_export(artefacts: list[PairArtefact], images: dict[str, ImageMeta] | None, layout: OutputLayout,
                      stage: StagedOutput, cfg: RunConfig, names: list[str] | None, skipped: dict[str, str] | None,
                      timings: dict[str, float] | None, aligner: Aligner | None,
                      image_folder: str | os.PathLike | None, report_extra: dict | None, progress: bool
                      ) -> tuple[dict, Reconstruction, FilteredGraph]:
    timings = dict(timings or {})
    skipped = dict(skipped or {})
    artefacts = mask_artefacts(artefacts, images)  # unchanged without masks
    with stage_timer("filter"):
        graph = filter_graph(artefacts, cfg.tau, cfg.min_matches, cfg.filter_enabled, images=names)
    if not graph.components:
        _stop(stage.root, graph, _nothing_kept_message(graph, cfg))
    if aligner is not None and hasattr(aligner, "writing_into"):
        aligner = aligner.writing_into(stage.root)
    splat = None
    if cfg.export_splat:  # checked before the alignment
        if image_folder is None:
            raise UserError("--export-splat needs the input photos, and this run does not know their folder")
        splat = SplatSource(Path(image_folder), exif=cfg.preprocess.use_exif,
                            undistort=getattr(aligner, "undistort", None))
        check_splat_source(splat, sorted({n for comp in graph.components for n in comp}))
    with stage_timer("align", timings):
        if aligner is None:
            recon = align_scene(artefacts, graph, images, config=cfg.align, cache=layout.align_cache,
                                progress=progress)
        else:
            recon = aligner(artefacts, graph, images, config=cfg.align)
    if not recon.components:
        reasons = sorted(set(recon.unregistered.values()))
        _stop(stage.root, graph, "no component could be aligned: " + "; ".join(reasons[:3]))
    mask_depth_confidence(recon, images)
    for name, why in skipped.items():
        recon.unregistered.setdefault(name, why)

    report = export_reconstruction(recon, stage.root, graph.record, conf_threshold=cfg.conf_threshold,
                                   sparse_only=cfg.sparse_only, glb=cfg.glb, viewer=cfg.viewer, timings=timings,
                                   clean_depth=cfg.clean_depth, tsdf_voxel=cfg.tsdf_voxel, depth_maps=cfg.depth_maps,
                                   splat=splat, report_extra=report_extra, progress=progress)
    return report, recon, graph


def add_to_report(result: RunResult, extra: dict) -> None:
    """Add keys to ``report.json`` (rewritten atomically) and to ``result.report``."""
    result.report.update(extra)
    write_json(result.out.report_json, result.report)


def _stop(folder: Path, graph: FilteredGraph, message: str) -> None:
    """Keep the scene-graph record (in ``folder``) for inspection, then stop with :class:`NothingToDo`."""
    write_scene_graph(graph.record, folder)
    raise NothingToDo(message)


def _nothing_kept_message(graph: FilteredGraph, cfg: RunConfig) -> str:
    edges = graph.record.edges
    if not cfg.filter_enabled:  # tau played no part
        return (f"no connected pair left ({len(edges)} pair(s) evaluated, doppelganger filter off): no pair has "
                f"{cfg.min_matches} or more matches; check the images (scene graph record: scene_graph.json)")
    scores = np.array([e.score for e in edges if e.score is not None], dtype=float)
    scores = scores[np.isfinite(scores)]
    lines = [f"no connected pair left after filtering ({len(edges)} pair(s) evaluated, tau={cfg.tau:g})."]
    if len(scores):
        q = np.quantile(scores, [0, 0.25, 0.5, 0.75, 1])
        lines.append("pair scores: min {:.3f}, 25% {:.3f}, median {:.3f}, 75% {:.3f}, max {:.3f}".format(*tuple(q)))
        passing = int(keep(scores, cfg.tau).sum())
        lines.append((f"{passing} pair(s) reach tau but have fewer than {cfg.min_matches} matches. " if passing
                      else "no pair reaches tau. ") + "Lower --tau (higher = stricter) or check the images; the "
                     "scene graph record is in scene_graph.json.")
    return "\n".join(lines)
