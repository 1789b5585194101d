"""The whole reconstruction as one library call (the ``run`` command is a thin layer over it).

images -> scene graph -> pairwise stage (scores, point maps, matches; artefacts on disk) ->
filtering at tau (keep iff score >= tau) -> connected components -> alignment per component ->
exports (PLY, COLMAP, cameras, report, viewer). Rerunning with the same output folder resumes from
the pair artefacts already written.
"""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU
from mast3r_sfm_dpp.core.errors import NothingToDo, UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.sfm.align.component import align_scene
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.export.writer import (
    DEFAULT_CONF_THRESHOLD,
    export_reconstruction,
)
from mast3r_sfm_dpp.sfm.filter import DEFAULT_MIN_MATCHES, FilteredGraph, filter_graph
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseJob, run_pairwise_job
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig

log = logging.getLogger(__name__)


@dataclass
class RunConfig:
    """Everything ``run`` needs; saved as ``OUT/config.json`` next to the outputs."""

    weights: str = "dgpp"
    """Weights file or known name (dgpp, dgpp-dg); known names are downloaded on first use."""
    graph: str | None = None
    """Scene graph string (complete, swin-N, logwin-N, oneref-K, retrieval-Na-k); None = complete up to 30
    images, retrieval-20-10 beyond."""
    pairs_file: str | None = None
    """Explicit pair list ('name1 name2' lines); overrides ``graph``."""
    tau: float = DEFAULT_TAU
    """Keep a pair iff its doppelganger score >= tau (higher = stricter)."""
    filter_enabled: bool = True
    """False keeps every pair with matches whatever its score (plain MASt3R-SfM)."""
    min_matches: int = DEFAULT_MIN_MATCHES
    """Pairs with fewer matches are dropped before the alignment."""
    on_bad_image: str = "skip"
    """'skip' unreadable/corrupt images (listed in the report) or 'fail' on the first."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Image front-end and network size."""
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    """Pairwise stage (its ``tau`` is kept equal to :attr:`tau`)."""
    align: AlignConfig = field(default_factory=AlignConfig)
    """Alignment level, intrinsics options, schedules."""
    conf_threshold: float = DEFAULT_CONF_THRESHOLD
    """Dense points are exported iff their confidence > this."""
    sparse_only: bool = False
    """Export only the sparse points (no dense points.ply)."""
    glb: bool = False
    """Also write a GLB scene (points + camera frusta) per component."""
    viewer: bool = True
    """Write viewer.html (needs plotly: pip install .[viz])."""
    clean_depth: bool = True
    """Drop the dense points that another view of the component sees through (in front of its depth map
    and less confident there; method notes §5.2) before writing points.ply; False exports them all."""
    tsdf_voxel: float | None = None
    """Also fuse each component's depth maps into a mesh (mesh.ply, mesh.glb) on a TSDF grid of this voxel
    size, in the component's world units; None = no mesh."""
    depth_maps: bool = True
    """Write per-image depth and confidence maps (depth/NAME.npz and a PNG preview) in each component folder."""

    def to_dict(self) -> dict:
        return asdict(self)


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


def reconstruct(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig | None = None,
                progress: bool = True) -> RunResult | None:
    """Reconstruct the images of a folder into ``out`` (see :class:`RunConfig`).

    Under ``torchrun`` every rank computes its share of the pairs; rank 0 then filters, aligns and
    exports alone and returns the result, the other ranks return ``None``.
    """
    cfg = config or RunConfig()
    cfg.pairwise.tau = cfg.tau
    layout = OutputLayout(Path(out))
    _prepare_output(layout, cfg)
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    job = PairwiseJob(images=images, out=layout.root, weights=cfg.weights, graph=cfg.graph,
                      pairs_file=cfg.pairs_file, preprocess=cfg.preprocess, pairwise=cfg.pairwise,
                      on_bad_image=cfg.on_bad_image, progress=progress)
    pw = run_pairwise_job(job)
    if pw is None:  # a torchrun rank other than 0: its share of the pairs is on disk, rank 0 goes on
        return None
    timings["pairwise"] = time.perf_counter() - t0

    metas = _image_metas(pw)
    result = reconstruct_from_artefacts(pw.artefacts, metas, layout.root, cfg, names=[f.name for f in pw.images],
                                        skipped=pw.skipped, timings=timings)
    return result


def reconstruct_from_artefacts(artefacts: list[PairArtefact], images: dict[str, ImageMeta] | None,
                               out: str | os.PathLike, config: RunConfig | None = None,
                               names: list[str] | None = None, skipped: dict[str, str] | None = None,
                               timings: dict[str, float] | None = None) -> RunResult:
    """Filtering, alignment and export from pair artefacts of any pairwise predictor.

    ``images``: per-image metadata (sizes, ``to_orig``, colours) by name, or None (derived from the
    artefacts); ``names``: every input image, so that images in no pair are reported.
    """
    cfg = config or RunConfig()
    layout = OutputLayout(Path(out))
    _prepare_output(layout, cfg)  # idempotent: reconstruct() already checked it before the network ran
    timings = dict(timings or {})
    skipped = dict(skipped or {})
    graph = filter_graph(artefacts, cfg.tau, cfg.min_matches, cfg.filter_enabled, images=names)
    if not graph.components:
        _stop(layout, graph, _nothing_kept_message(graph, cfg))
    t0 = time.perf_counter()
    recon = align_scene(artefacts, images, graph=graph, config=cfg.align)
    timings["align"] = time.perf_counter() - t0
    if not recon.components:
        reasons = sorted(set(recon.unregistered.values()))
        _stop(layout, graph, "no component could be aligned: " + "; ".join(reasons[:3]))
    for name, why in skipped.items():
        recon.unregistered.setdefault(name, why)

    report = export_reconstruction(recon, layout.root, graph.record, conf_threshold=cfg.conf_threshold,
                                   sparse_only=cfg.sparse_only, glb=cfg.glb, viewer=cfg.viewer, timings=timings,
                                   clean_depth=cfg.clean_depth, tsdf_voxel=cfg.tsdf_voxel, depth_maps=cfg.depth_maps)
    log.info("done: %d component(s), %d unregistered image(s); outputs in %s", len(recon.components),
             len(recon.unregistered), layout.root)
    return RunResult(recon, graph, list(artefacts), layout, report, skipped)


def _stop(layout: OutputLayout, graph: FilteredGraph, message: str) -> None:
    """Keep the scene-graph record for inspection, then stop with :class:`NothingToDo`."""
    graph.record.write_json(layout.scene_graph_json)
    graph.record.write_csv(layout.scene_graph_csv)
    raise NothingToDo(message)


def _prepare_output(layout: OutputLayout, cfg: RunConfig) -> None:
    """Create ``out`` (clear error if impossible) and save the resolved config."""
    try:
        layout.root.mkdir(parents=True, exist_ok=True)
        probe = layout.root / ".write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"{layout.root}: output folder is not writable ({exc.strerror or exc})") from None
    text = json.dumps(cfg.to_dict(), indent=2, default=str)
    atomic_write_bytes(layout.config, lambda f: f.write(text.encode()))


def _image_metas(pw) -> dict[str, ImageMeta]:
    """Network size, original-resolution mapping and colours of every image (for the alignment)."""
    metas = {}
    for f, im in zip(pw.images, pw.prepared):
        h, w = im.shape
        metas[f.name] = ImageMeta(name=f.name, size=(w, h), orig_size=tuple(im.orig_size), to_orig=im.to_orig,
                                  colors=im.rgb)
    return metas


def _nothing_kept_message(graph: FilteredGraph, cfg: RunConfig) -> str:
    scores = np.array([e.score for e in graph.record.edges if e.score is not None], dtype=float)
    scores = scores[np.isfinite(scores)]
    lines = [f"no connected pair left after filtering ({len(graph.record.edges)} pairs evaluated, tau={cfg.tau})."]
    if len(scores):
        q = np.quantile(scores, [0, 0.25, 0.5, 0.75, 1])
        lines.append("pair scores: min %.3f, 25%% %.3f, median %.3f, 75%% %.3f, max %.3f" % tuple(q))
        lines.append(f"{int((scores >= cfg.tau).sum())} pairs pass tau but may have too few matches "
                     f"(min_matches={cfg.min_matches}). Lower --tau (higher = stricter) or check the images; "
                     "the scene graph record is in scene_graph.json.")
    return "\n".join(lines)
