"""The pairwise job as one library call: images -> scene graph -> pair artefacts (+ scene-graph record).

Used by the ``pairwise`` command and by ``run`` (:func:`mast3r_sfm_dpp.pipeline.reconstruct`).
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from mast3r_sfm_dpp.export.layout import OutputLayout
from mast3r_sfm_dpp.images import ImageFile, scan_folder, validate_images
from mast3r_sfm_dpp.network import load_network
from mast3r_sfm_dpp.retrieval import global_descriptor, similarity_matrix
from mast3r_sfm_dpp.scene_graph import default_graph, make_pairs, read_pairs_file

from .artefact import ArtefactStore, PairArtefact
from .stage import PairwiseConfig, PairwiseStats, autocast_dtype, run_pairwise

log = logging.getLogger(__name__)


@dataclass
class PairwiseJob:
    """What to compute: the inputs of :func:`run_pairwise_job`."""

    images: str | os.PathLike
    """Folder of input images."""
    out: str | os.PathLike
    """Output folder; artefacts go to ``out/artefacts`` (see :mod:`mast3r_sfm_dpp.export.layout`)."""
    weights: str = "dgpp"
    """Weights file or known name."""
    graph: str | None = None
    """Scene graph string; None = :func:`~mast3r_sfm_dpp.scene_graph.default_graph` of the image count."""
    pairs_file: str | os.PathLike | None = None
    """Explicit pair list (overrides ``graph``)."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    on_bad_image: str = "skip"
    """'skip' or 'fail' on unreadable images."""
    seed: int = 0
    """Seed of the retrieval graph's key-image sampling."""
    progress: bool = True


@dataclass
class PairwiseOutput:
    """Result of :func:`run_pairwise_job`."""

    images: list[ImageFile]
    """The valid input images (index = position in ``pairs``)."""
    prepared: list[PreprocessedImage]
    """Network-resolution images (same order)."""
    pairs: list[tuple[int, int]]
    artefacts: list[PairArtefact]
    """One per pair, oriented as ``pairs``."""
    skipped: dict[str, str]
    """Input files not used, with the reason (non-image files, unreadable images)."""
    stats: PairwiseStats
    weights_id: str
    graph: str
    """The scene graph actually used ('pairs file' for an explicit list)."""


def collect_images(folder: str | os.PathLike, on_error: str = "skip") -> tuple[list[ImageFile], dict[str, str]]:
    """Valid images of a folder and the files skipped (with reasons)."""
    scan = scan_folder(folder)
    skipped = {name: "not an image file (by extension)" for name in scan.skipped}
    if scan.skipped:
        log.info("skipping %d non-image file(s): %s", len(scan.skipped), ", ".join(scan.skipped[:5]))
    files, bad = validate_images(scan.images, on_error=on_error)
    skipped.update(bad)
    return files, skipped


def run_pairwise_job(job: PairwiseJob) -> PairwiseOutput:
    """Images of a folder -> pairs -> artefacts in ``out/artefacts`` (resuming from what is there)."""
    files, skipped = collect_images(job.images, job.on_bad_image)
    names = [f.name for f in files]
    model, weights_id = load_network(job.weights)
    runner = PairInference(model, device=job.pairwise.device, batch_size=job.pairwise.batch_size,
                           autocast_dtype=autocast_dtype(job.pairwise.autocast), progress=job.progress)
    prepared = [job.preprocess.load(f.path) for f in files]
    if job.pairs_file is not None:
        pairs, graph = read_pairs_file(job.pairs_file, names), "pairs file"
    else:
        graph = job.graph or default_graph(len(files))
        sim = None
        if graph.startswith("retrieval"):
            runner.encode_images(dict(enumerate(prepared)))
            sim = similarity_matrix(np.stack([global_descriptor(runner.encodings[i].tokens)
                                              for i in range(len(files))]))
        pairs = make_pairs(len(files), graph, sim=sim, seed=job.seed)
    log.info("%d images, graph %s: %d pairs", len(files), graph, len(pairs))
    store = ArtefactStore(OutputLayout(Path(job.out)).artefacts)
    artefacts, stats = run_pairwise(files, pairs, model, weights_id, store, job.pairwise, job.preprocess,
                                    progress=job.progress, inference=runner, prepared=prepared)
    return PairwiseOutput(files, prepared, pairs, artefacts, skipped, stats, weights_id, graph)
