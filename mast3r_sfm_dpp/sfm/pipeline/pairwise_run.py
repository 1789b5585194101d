"""The pairwise stage of a run: inputs checked, artefacts computed (or resumed), manifest and scene-graph
record written (the ``pairwise`` command; the first half of ``run``)."""
from __future__ import annotations

import logging
import os
from dataclasses import replace
from pathlib import Path

from mast3r_sfm_dpp.sfm.filter import FilteredGraph, filter_graph, pairwise_edges, write_scene_graph
from mast3r_sfm_dpp.sfm.images import scan_folder
from mast3r_sfm_dpp.sfm.known_cameras import KnownCameras
from mast3r_sfm_dpp.sfm.layout import CONFIG, OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseJob, PairwiseOutput, run_pairwise_job
from mast3r_sfm_dpp.sfm.scene_graph.graphs import sequential_graph
from mast3r_sfm_dpp.sfm.video import is_video

from .inputs import (
    check_images_folder,
    check_weights,
    check_weights_id,
    is_main_rank,
    mask_hashes,
    prepare_output,
    run_known_cameras,
    run_masks,
    staged,
    video_frames,
    wants_known_cameras,
)
from .manifest import RunManifest, input_changes, previous_manifest
from .run_config import RunConfig, check_config

log = logging.getLogger(__name__)


def run_pairwise(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                 progress: bool = True, known: KnownCameras | None = None) -> PairwiseOutput | None:
    """The pairwise stage of a run into ``out/artefacts``, its scene-graph record and the run manifest.

    The inputs, the pairs file and the weights (against ``config.weights_id``) are checked before anything
    is written. ``known``: the known cameras already checked (:func:`check_image_inputs`), else read here.
    Returns ``None`` on torchrun ranks other than 0.
    """
    config = check_config(config)
    layout = OutputLayout(Path(out))
    video = None
    if is_video(images) or config.video.frames:
        video = video_frames(images, layout, config, progress)
        images = layout.frames
    scanned = scan_folder(images).images if config.masks or (known is None and wants_known_cameras(config)) else []
    masks = run_masks(config, scanned) if config.masks else {}  # before anything is written
    known = known if known is not None else run_known_cameras(config, scanned)
    images_root = check_images_folder(images)
    weights, _ = check_weights(config)
    graph = config.graph
    if video is not None and graph is None and config.pairs_file is None:
        graph = sequential_graph(len(video.used))
        log.info("video: sequential scene graph %s", graph)
    job = PairwiseJob(images, layout.root, replace(config, weights=weights, graph=graph), progress)
    if not is_main_rank():  # rank 0 holds the folder and writes its results
        return run_pairwise_job(job)
    prepare_output(layout)
    previous = previous_manifest(layout.config)
    record = {} if video is None else video.to_dict()
    with staged(layout, "pairwise") as stage:
        pw = run_pairwise_job(job)
        check_weights_id(weights, pw.weights_id, config.weights_id)  # a known name downloaded just now
        saved = replace(config, weights=weights, weights_id=pw.weights_id,  # paths that do not depend on the cwd
                        pairs_file=str(Path(config.pairs_file).resolve()) if config.pairs_file else None)
        manifest = RunManifest(saved, images=str(images_root), inputs=[(f.name, f.sha256) for f in pw.images],
                               pairs=[tuple(p) for p in pw.pairs],
                               producer_id=config.pairwise.producer_id(pw.weights_id, config.preprocess),
                               skipped=dict(pw.skipped), masks=mask_hashes(masks, pw.images), video=record,
                               known_cameras=known.files)
        manifest.write(stage.path(CONFIG))
        pw.changes = input_changes(previous, manifest)
        pw.video = record
        pw.known_cameras = known
        record_scene_graph(pw.artefacts, [f.name for f in pw.images], stage.root, saved)
    return pw


def record_scene_graph(artefacts: list[PairArtefact], names: list[str], folder: Path,
                       config: RunConfig) -> FilteredGraph:
    """Filter the pairwise stage's edges at ``config``'s settings and write the scene-graph record into ``folder``."""
    graph = filter_graph(pairwise_edges(artefacts), config.tau, config.min_matches, config.filter_enabled, images=names)
    write_scene_graph(graph.record, folder)
    return graph
