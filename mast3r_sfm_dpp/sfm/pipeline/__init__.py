"""The whole reconstruction as library calls; the ``run``, ``pairwise`` and ``align`` commands are thin layers.

images -> scene graph -> pairwise stage (scores, point maps, matches; artefacts on disk) ->
filtering at tau (keep iff score >= tau) -> connected components -> alignment per component ->
exports (PLY, COLMAP, cameras, report, viewer).

``OUT/config.json`` is the run manifest (:class:`RunManifest`): the resolved :class:`RunConfig`, the input
folder, every input image's content hash, the pairs and the producer id of their artefacts. It is what
:func:`align_output` reads to re-filter, re-align and re-export a folder without the network, and what
``run --config`` reads to reproduce a run. Rerunning with the same output folder resumes from the pair
artefacts already written.

Every entry point (:func:`reconstruct`, :func:`run_pairwise`, :func:`reconstruct_from_artefacts`,
:func:`align_output`) holds the output folder's lock and builds its results in a staging folder that replaces
the previous results only when it succeeds (:mod:`mast3r_sfm_dpp.core.staging`): a failed call leaves the
folder as it was, a concurrent one stops at once naming the holder. The manifest records the weights by
content (``weights_id``, SHA-256, with the absolute path), so that a replay refuses another file.
"""
from __future__ import annotations

from .from_artefacts import RunResult, add_to_report, reconstruct_from_artefacts
from .inputs import (
    check_image_inputs,
    check_weights,
    image_metas,
    prepare_output,
    run_known_cameras,
    run_masks,
    video_frames,
)
from .manifest import MANIFEST_VERSION, RunManifest, input_changes, load_run_artefacts, previous_manifest
from .pairwise_run import record_scene_graph, run_pairwise
from .run_config import Aligner, RunConfig
from .runs import align_output, reconstruct

__all__ = ["MANIFEST_VERSION", "Aligner", "RunConfig", "RunManifest", "RunResult", "add_to_report", "align_output",
           "check_image_inputs", "check_weights", "image_metas", "input_changes", "load_run_artefacts",
           "prepare_output", "previous_manifest", "reconstruct", "reconstruct_from_artefacts", "record_scene_graph",
           "run_known_cameras", "run_masks", "run_pairwise", "video_frames"]
