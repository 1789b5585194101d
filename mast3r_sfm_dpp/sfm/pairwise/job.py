"""The pairwise job as one library call: images -> scene graph -> pair artefacts (+ scene-graph record).

Used by the ``pairwise`` command and by ``run`` (:func:`mast3r_sfm_dpp.sfm.pipeline.reconstruct`). Under
``torchrun`` every rank calls :func:`run_pairwise_job`: image validation and retrieval encodings are
split across ranks, rank 0 fixes the pair list, each rank computes its locality-aware share of the
pairs into the shared artefact store (content-keyed files: ranks never write the same file), and after
all ranks are done rank 0 alone loads every artefact and returns; the other ranks return ``None``.
A rank that dies loses only its unfinished pairs: the same command run again skips what is on disk.
"""
from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from backbone.weights import resolve_weights
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.outputs import check_output_folder
from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.distributed import (
    Session,
    assign_pairs,
    contiguous_shares,
    distributed_session,
    images_of,
    single_process_session,
)
from mast3r_sfm_dpp.network import load_network, weights_id
from mast3r_sfm_dpp.sfm.images import ImageFile, scan_folder, validate_images
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.scene_graph.graphs import (
    default_graph,
    make_pairs,
    parse_graph,
    read_pairs_file,
)
from mast3r_sfm_dpp.sfm.scene_graph.retrieval import (
    global_descriptor,
    similarity_matrix,
)

from .artefact import ArtefactStore, PairArtefact, pair_key
from .stage import PairwiseConfig, PairwiseStats, autocast_dtype, compute_artefacts, stage_runner

log = logging.getLogger(__name__)

MIN_IMAGES = 2
"""Fewest valid images a job needs (one pair)."""


class RunSettings(Protocol):
    """The fields of a run's configuration that a job reads: those of
    :class:`~mast3r_sfm_dpp.sfm.pipeline.RunConfig` (the class the pipeline passes; it sits above this layer)."""

    weights: str
    graph: str | None
    pairs_file: str | None
    seed: int
    tau: float
    on_bad_image: str
    preprocess: PreprocessConfig
    pairwise: PairwiseConfig
    timeout_s: float


@dataclass(frozen=True)
class PairwiseJob:
    """What to compute: the inputs of :func:`run_pairwise_job`."""

    images: str | os.PathLike
    """Folder of input images."""
    out: str | os.PathLike
    """Output folder; artefacts go to ``out/artefacts`` (see :mod:`mast3r_sfm_dpp.sfm.layout`)."""
    config: RunSettings
    """The run's configuration (a :class:`~mast3r_sfm_dpp.sfm.pipeline.RunConfig`): weights, scene graph (None =
    :func:`~mast3r_sfm_dpp.sfm.scene_graph.graphs.default_graph` of the image count) or pairs file, retrieval seed,
    tau, preprocessing, pairwise stage, bad images, torchrun timeout."""
    progress: bool = True
    """Progress bars (on rank 0 only under torchrun)."""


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
    """Pairs loaded from the store / computed, summed over all ranks."""
    weights_id: str
    graph: str
    """The scene graph actually used ('pairs file' for an explicit list)."""
    rank_stats: list[PairwiseStats] = field(default_factory=list)
    """Under torchrun: what each rank did with its share (index = rank); empty in one process."""
    changes: dict = field(default_factory=dict)
    """Photos and pairs new since the previous run into the same folder (set by the pipeline)."""
    video: dict = field(default_factory=dict)
    """The frames chosen from a video input, with the reasons for the skipped ones (set by the pipeline)."""
    known_cameras: object | None = None
    """The checked known cameras of the images (a :class:`~mast3r_sfm_dpp.sfm.known_cameras.KnownCameras`, set
    by the pipeline); None: none given."""


class PreparedImages(Sequence):
    """The images of a job, preprocessed on first access (index -> :class:`PreprocessedImage`).

    The network inputs (float32 tensors, about 2.4 MB per 512x384 image) are kept for the ``keep``
    images used last (an image is read again from disk when it is needed after that); the rest of each
    image (network size, ``to_orig``, colours: what the later stages use) is kept for every image and
    is what iterating gives (:meth:`light`).
    """

    def __init__(self, files: Sequence[ImageFile], preprocess: PreprocessConfig, keep: int = 64):
        self._files, self._preprocess, self._keep = files, preprocess, keep
        self._cache: OrderedDict[int, PreprocessedImage] = OrderedDict()
        self._light: dict[int, PreprocessedImage] = {}

    def __len__(self) -> int:
        return len(self._files)

    def __getitem__(self, i: int) -> PreprocessedImage:
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        image = self._preprocess.load(self._files[i].path)
        self._light[i] = replace(image, img=image.img.new_zeros((1, 3, 0, 0)))
        self._cache[i] = image
        while len(self._cache) > self._keep:
            self._cache.popitem(last=False)
        return image

    def light(self, i: int) -> PreprocessedImage:
        """Image ``i`` without its network input (``img`` is an empty tensor); loads it if never seen."""
        if i not in self._light:
            self[i]
        return self._light[i]

    def __iter__(self):
        return (self.light(i) for i in range(len(self)))


def collect_images(folder: str | os.PathLike, on_error: str = "skip", session: Session | None = None,
                   preprocess: PreprocessConfig | None = None, progress: bool = True
                   ) -> tuple[list[ImageFile], dict[str, str]]:
    """Valid images of a folder and the files skipped (with reasons); validation split across ranks.

    ``preprocess``: images it cannot prepare (too elongated, too large) are skipped like unreadable ones;
    ``progress``: a progress bar (on rank 0).

    Raises:
        UserError: see :func:`~mast3r_sfm_dpp.sfm.images.validate_images`.
    """
    scan = scan_folder(folder)
    skipped = {name: "not an image file (by extension)" for name in scan.skipped}
    if scan.skipped:
        log.info("skipping %d non-image file(s): %s", len(scan.skipped), ", ".join(scan.skipped[:5]))

    def check(indices: list[int]) -> list[ImageFile | str]:
        files = [scan.images[k] for k in indices]
        good, bad = validate_images(files, on_error=on_error, min_images=0, preprocess=preprocess,
                                    progress=progress and session.is_main)
        by_name = {f.name: f for f in good}
        return [by_name.get(f.name) or bad[f.name] for f in files]

    session = session or single_process_session()
    world = session.info.world_size
    checked = session.map_shards(contiguous_shares(range(len(scan.images)), world), check)
    files = [c for c in checked if isinstance(c, ImageFile)]
    skipped.update({f.name: c for f, c in zip(scan.images, checked) if isinstance(c, str)})
    if len(files) < MIN_IMAGES:
        raise UserError(f"{folder}: {len(files)} valid image(s) of {len(scan.images)} "
                        f"({len(scan.images) - len(files)} unusable); at least {MIN_IMAGES} needed")
    return files, skipped


def run_pairwise_job(job: PairwiseJob) -> PairwiseOutput | None:
    """Images of a folder -> pairs -> artefacts in ``out/artefacts`` (resuming from what is there).

    Returns ``None`` on the ranks other than 0 under ``torchrun`` (see the module docstring).
    """
    with distributed_session(job.config.pairwise.device, job.config.timeout_s) as session:
        return _run(job, session)


def _run(job: PairwiseJob, session: Session) -> PairwiseOutput | None:
    run = job.config
    check_output_folder(OutputLayout(Path(job.out)).artefacts, [job.images])  # before any work
    progress = job.progress and session.is_main
    with stage_timer("images"):
        files, skipped = collect_images(job.images, run.on_bad_image, session, run.preprocess, progress)
    if run.pairs_file is None:
        parse_graph(run.graph or default_graph(len(files)))  # a bad string fails before the network loads
    else:
        read_pairs_file(run.pairs_file, [f.name for f in files])  # so does a pairs file naming an unknown image
    with stage_timer("network"):
        model, wid = _load_network(run.weights, session, progress)
    config = replace(run.pairwise, device=str(session.device))
    runner = PairInference(model, device=session.device, batch_size=config.batch_size,
                           autocast_dtype=autocast_dtype(config.autocast), progress=False)
    prepared = PreparedImages(files, run.preprocess)
    with stage_timer("scene graph"):
        pairs, graph = build_pairs(files, job, runner, prepared, session, progress)
    with stage_timer("pair artefacts"):
        # fast CPU mode: probed here
        runner = stage_runner(model, config, prepared.__getitem__, pairs, run.tau, exact=runner)
        store = ArtefactStore(OutputLayout(Path(job.out)).artefacts)
        rank_stats: list[PairwiseStats] = []
        if session.info.is_distributed:
            mine = _my_share(pairs, files, store, config.producer_id(wid, run.preprocess), session)
            runner.forget(set(runner.encodings) - images_of(pairs, mine))
            _, stats = compute_artefacts(files, [pairs[k] for k in mine], model, wid, store, config, run.preprocess,
                                         progress=progress, inference=runner, prepared=prepared, tau=run.tau)
            log.info("rank %d/%d: %d pairs, %d loaded, %d computed (%d with geometry)", session.info.rank,
                     session.info.world_size, len(mine), stats.loaded, stats.computed, stats.with_geometry)
            rank_stats = session.all_gather(stats)  # waits for every rank's share
            if not session.is_main:
                return None
        artefacts, final = compute_artefacts(files, pairs, model, wid, store, config, run.preprocess, progress=progress,
                                             inference=runner, prepared=prepared, tau=run.tau)
        # the merge pass reloads what the ranks wrote: only what it had to compute adds to their counts
        stats = _merge_stats(rank_stats + [replace(final, loaded=0)]) if rank_stats else final
        return PairwiseOutput(files, list(prepared), pairs, artefacts, skipped, stats, wid, graph, rank_stats)


def build_pairs(files: Sequence[ImageFile], job: PairwiseJob, runner: PairInference, prepared: Sequence,
                session: Session | None = None, progress: bool = False) -> tuple[list[tuple[int, int]], str]:
    """The pairs of a job (from its pairs file or graph string) and the name of the graph used.

    A ``retrieval-*`` graph encodes every image into ``runner`` (under torchrun, each rank a contiguous
    share) and compares :func:`~mast3r_sfm_dpp.sfm.scene_graph.retrieval.global_descriptor` of the encoder tokens; the
    encodings stay in ``runner`` for the pairwise stage. Every rank returns rank 0's list.

    Raises:
        UserError: bad graph string or pairs file, or no pair at all.
    """
    session = session or single_process_session()
    run = job.config
    if run.pairs_file is not None:
        pairs, graph = read_pairs_file(run.pairs_file, [f.name for f in files]), "pairs file"
    else:
        graph = run.graph or default_graph(len(files))
        sim = None
        if parse_graph(graph)[0] == "retrieval":
            sim = similarity_matrix(np.stack(session.map_shards(
                contiguous_shares(range(len(files)), session.info.world_size),
                lambda indices: _descriptors(runner, prepared, indices, progress, run.pairwise.encoding_budget_mb))))
        pairs = make_pairs(len(files), graph, sim=sim, seed=run.seed)
    pairs = session.broadcast(pairs)  # rank 0's list, even if floating-point ties differ on another machine
    log.info("%d images, graph %s: %d pairs", len(files), graph, len(pairs))
    if not pairs:
        raise UserError(f"{run.pairs_file or job.images}: no pair to compute (graph {graph})")
    return pairs, graph


def _load_network(weights: str, session: Session, progress: bool):
    """The model and its weights id; one process per machine downloads and hashes first, then the others."""
    if session.info.local_rank == 0:
        weights_id(resolve_weights(weights, progress=progress))
    session.all_gather(None)
    return load_network(weights, progress=progress)


def _descriptors(runner: PairInference, prepared: Sequence, indices: list[int], progress: bool,
                 budget_mb: float | None = None) -> list[np.ndarray]:
    """Retrieval descriptors of images ``indices``, encoding them into ``runner``; the encodings are kept
    for the pairs while they fit in ``budget_mb`` (MiB; ``None``: all), the later ones are forgotten."""
    out, kept = [], 0
    budget = None if budget_mb is None else budget_mb * 2**20
    with progress_bar(total=len(indices), enabled=progress, desc="encode for retrieval", unit="img") as bar:
        for start in range(0, len(indices), runner.batch_size):
            chunk = indices[start:start + runner.batch_size]
            runner.encode_images({i: prepared[i] for i in chunk})
            drop = []
            for i in chunk:
                enc = runner.encodings[i]
                out.append(global_descriptor(enc.tokens))
                size = enc.tokens.element_size() * enc.tokens.numel()
                if budget is not None and kept + size > budget:
                    drop.append(i)
                else:
                    kept += size
            runner.forget(drop)
            bar.update(len(chunk))
    return out


def _my_share(pairs: list[tuple[int, int]], files: list[ImageFile], store: ArtefactStore, producer: str,
              session: Session) -> list[int]:
    """This rank's pair indices: pairs without a file and pairs with one are each split evenly.

    Rank 0 lists the store once, before any rank writes, so that every rank splits the same way; files
    that exist are still checked (and recomputed if corrupt, stale or lacking geometry) by their rank.
    """
    present = None
    if session.is_main:
        keys = set(store.keys())
        present = [pair_key(files[i].sha256, files[j].sha256, producer) in keys for i, j in pairs]
    present = session.broadcast(present)
    world = session.info.world_size
    missing = assign_pairs(pairs, world, [k for k, p in enumerate(present) if not p])
    existing = assign_pairs(pairs, world, [k for k, p in enumerate(present) if p])
    return missing[session.info.rank] + existing[session.info.rank]


def _merge_stats(parts: Sequence[PairwiseStats]) -> PairwiseStats:
    """Sum of several runs' statistics."""
    return PairwiseStats(loaded=sum(s.loaded for s in parts), computed=sum(s.computed for s in parts),
                         with_geometry=sum(s.with_geometry for s in parts), encoded=sum(s.encoded for s in parts),
                         recomputed=sum(s.recomputed for s in parts))
