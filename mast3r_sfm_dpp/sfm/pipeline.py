"""The whole reconstruction as library calls; the ``run``, ``pairwise`` and ``align`` commands are thin layers.

images -> scene graph -> pairwise stage (scores, point maps, matches; artefacts on disk) ->
filtering at tau (keep iff score >= tau) -> connected components -> alignment per component ->
exports (PLY, COLMAP, cameras, report, viewer).

``OUT/config.json`` is the run manifest (:class:`RunManifest`): the resolved :class:`RunConfig`, the input
folder, every input image's content hash, the pairs and the producer id of their artefacts. It is what
:func:`align_output` reads to re-filter, re-align and re-export a folder without the network, and what
``run --config`` reads to reproduce a run. Rerunning with the same output folder resumes from the pair
artefacts already written.
"""
from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU, keep
from mast3r_sfm_dpp.core.checks import (
    check_finite,
    check_min_matches,
    check_tau,
    check_timeout_s,
)
from mast3r_sfm_dpp.core.config import config_from_dict, config_to_dict
from mast3r_sfm_dpp.core.errors import NothingToDo, UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.distributed import DEFAULT_TIMEOUT_S
from mast3r_sfm_dpp.sfm.align.component import align_scene
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.export.writer import (
    DEFAULT_CONF_THRESHOLD,
    export_reconstruction,
)
from mast3r_sfm_dpp.sfm.filter import (
    DEFAULT_MIN_MATCHES,
    FilteredGraph,
    filter_graph,
    pairwise_edges,
    write_scene_graph,
)
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key
from mast3r_sfm_dpp.sfm.pairwise.job import (
    PairwiseJob,
    PairwiseOutput,
    run_pairwise_job,
)
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig

log = logging.getLogger(__name__)

MANIFEST_VERSION = 1

Aligner = Callable[..., Reconstruction]
"""The back end that turns the kept pairs into cameras: called as ``aligner(artefacts, graph, images,
config=align_config)`` like :func:`~mast3r_sfm_dpp.sfm.align.component.align_scene` (the default); e.g. the
COLMAP back end of :mod:`mast3r_sfm_dpp.integrations.colmap.backend`."""


@dataclass
class RunConfig:
    """Everything ``run`` needs; saved in ``OUT/config.json`` next to the outputs (see :class:`RunManifest`)."""

    weights: str = "dgpp"
    """Weights file or known name (dgpp, dgpp-dg, mast3r); known names are downloaded into the cache on first use."""
    graph: str | None = None
    """Scene graph: complete, swin-N[-noncyclic], logwin-N[-noncyclic], oneref-K, retrieval-Na-k; None = complete
    up to 30 images, retrieval-20-10 beyond."""
    pairs_file: str | None = None
    """Explicit pair list ('name1 name2' per line) instead of a graph."""
    seed: int = 0
    """Seed of the retrieval graph's first key image."""
    tau: float = DEFAULT_TAU
    """Keep a pair iff its doppelganger score >= tau (higher = stricter)."""
    filter_enabled: bool = True
    """The doppelganger filter; off keeps every pair with matches whatever its score (plain MASt3R-SfM)."""
    min_matches: int = DEFAULT_MIN_MATCHES
    """Kept pairs with fewer matches are dropped before the alignment."""
    on_bad_image: Literal["skip", "fail"] = "skip"
    """Unreadable or corrupt images: skip them (listed in the report) or stop at the first."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Image front-end and network size."""
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    """Pairwise stage (its ``tau`` is kept equal to :attr:`tau`)."""
    timeout_s: float = DEFAULT_TIMEOUT_S
    """torchrun only: how long ranks wait for each other, in seconds."""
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
    and less confident there; method notes §5.2) before writing points.ply; off exports them all."""
    tsdf_voxel: float | None = None
    """Also fuse each component's depth maps into a mesh (mesh.ply, mesh.glb) on a TSDF grid of this voxel
    size, in the component's world units; none = no mesh."""
    depth_maps: bool = True
    """Write per-image depth and confidence maps (depth/NAME.npz and a PNG preview) in each component folder."""

    def __post_init__(self) -> None:
        check_tau(self.tau)
        check_min_matches(self.min_matches)
        check_timeout_s(self.timeout_s)
        check_finite("conf_threshold", "dense points kept iff their confidence > this", self.conf_threshold)
        # one tau for the whole run; without the filter every pair needs its geometry
        self.pairwise = replace(self.pairwise, tau=self.tau,
                                geometry="all" if not self.filter_enabled and self.pairwise.geometry == "kept"
                                else self.pairwise.geometry)

    def to_dict(self) -> dict:
        return config_to_dict(self)


@dataclass
class RunManifest:
    """``OUT/config.json``: how an output folder was made, enough to redo every stage after the pairwise one."""

    config: RunConfig
    images: str | None = None
    """The input folder (absolute path)."""
    inputs: list[tuple[str, str]] = field(default_factory=list)
    """``(name, sha256)`` of every valid input image, in index order."""
    pairs: list[tuple[int, int]] = field(default_factory=list)
    """The evaluated pairs (indices into :attr:`inputs`)."""
    producer_id: str = ""
    """Producer id of the pair artefacts (weights, preprocessing, precision, matching)."""
    skipped: dict[str, str] = field(default_factory=dict)
    """Input files not used, with the reason."""

    def write(self, path: Path) -> None:
        text = json.dumps({"version": MANIFEST_VERSION, **config_to_dict(self)}, indent=1, default=str)
        atomic_write_bytes(path, lambda f: f.write(text.encode()))

    @classmethod
    def read(cls, path: Path) -> RunManifest:
        """The manifest at ``path``; :class:`UserError` naming the file if it is missing or not one."""
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: no run manifest (run `pairwise` or `run` into this folder first)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise UserError(f"{path}: not a readable run manifest ({exc})") from None
        if not isinstance(data, dict) or data.pop("version", None) != MANIFEST_VERSION:
            raise UserError(f"{path}: not a run manifest of version {MANIFEST_VERSION}")
        manifest = config_from_dict(cls, data, source=str(path))
        n = len(manifest.inputs)
        if any(not (0 <= i < n and 0 <= j < n) or i == j for i, j in manifest.pairs):
            raise UserError(f"{path}: a pair refers to an image index outside 0..{n - 1}")
        return manifest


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


def reconstruct(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig | None = None,
                progress: bool = True, aligner: Aligner | None = None) -> RunResult | None:
    """Reconstruct the images of a folder into ``out`` (see :class:`RunConfig`).

    Under ``torchrun`` every rank computes its share of the pairs; rank 0 then filters, aligns and
    exports alone and returns the result, the other ranks return ``None``. ``aligner``: see :data:`Aligner`.
    """
    cfg = config or RunConfig()
    t0 = time.perf_counter()
    pw = run_pairwise(images, out, cfg, progress)
    if pw is None:  # a torchrun rank other than 0: its share of the pairs is on disk, rank 0 goes on
        return None
    timings = {"pairwise": time.perf_counter() - t0}
    return reconstruct_from_artefacts(pw.artefacts, image_metas(pw), out, cfg, names=[f.name for f in pw.images],
                                      skipped=pw.skipped, timings=timings, aligner=aligner)


def run_pairwise(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                 progress: bool = True) -> PairwiseOutput | None:
    """The pairwise stage of a run into ``out/artefacts``, its scene-graph record and the run manifest.

    Returns ``None`` on torchrun ranks other than 0.
    """
    layout = OutputLayout(Path(out))
    prepare_output(layout)
    remove_stale_results(layout)
    RunManifest(config, images=str(Path(images).resolve())).write(layout.config)
    job = PairwiseJob(images=images, out=layout.root, weights=config.weights, graph=config.graph,
                      pairs_file=config.pairs_file, preprocess=config.preprocess, pairwise=config.pairwise,
                      on_bad_image=config.on_bad_image, seed=config.seed, progress=progress,
                      timeout_s=config.timeout_s)
    pw = run_pairwise_job(job)
    if pw is None:
        return None
    RunManifest(config, images=str(Path(images).resolve()), inputs=[(f.name, f.sha256) for f in pw.images],
                pairs=[tuple(p) for p in pw.pairs],
                producer_id=config.pairwise.producer_id(pw.weights_id, config.preprocess),
                skipped=dict(pw.skipped)).write(layout.config)
    record_scene_graph(pw.artefacts, [f.name for f in pw.images], layout, config)
    return pw


def reconstruct_from_artefacts(artefacts: list[PairArtefact], images: dict[str, ImageMeta] | None,
                               out: str | os.PathLike, config: RunConfig | None = None,
                               names: list[str] | None = None, skipped: dict[str, str] | None = None,
                               timings: dict[str, float] | None = None, aligner: Aligner | None = None) -> RunResult:
    """Filtering, alignment and export from pair artefacts of any pairwise predictor.

    ``images``: per-image metadata (sizes, ``to_orig``, colours) by name, or None (derived from the
    artefacts); ``names``: every input image, so that images in no pair are reported; ``aligner``: the back end
    (:data:`Aligner`, default the MASt3R-SfM alignment).
    """
    cfg = config or RunConfig()
    layout = OutputLayout(Path(out))
    prepare_output(layout)
    # an earlier alignment's outputs go now; the scene-graph record is rewritten on every way out
    remove_stale_results(layout, keep=(layout.scene_graph_json, layout.scene_graph_csv, layout.pairs))
    timings = dict(timings or {})
    skipped = dict(skipped or {})
    graph = filter_graph(artefacts, cfg.tau, cfg.min_matches, cfg.filter_enabled, images=names)
    if not graph.components:
        _stop(layout, graph, _nothing_kept_message(graph, cfg))
    t0 = time.perf_counter()
    if aligner is None:
        recon = align_scene(artefacts, graph, images, config=cfg.align, cache=layout.align_cache)
    else:
        recon = aligner(artefacts, graph, images, config=cfg.align)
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
    return RunResult(recon, graph, list(artefacts), layout, report, skipped, images)


def align_output(out: str | os.PathLike, config: RunConfig | None = None) -> RunResult:
    """Filter, align and export again from the artefacts of an earlier ``pairwise``/``run`` folder (no network).

    ``config`` replaces the saved one (its filter, alignment and export fields are used; the pairwise
    fields must describe the saved artefacts). Image colours and original sizes are read from the input
    folder when it is still there, else derived from the artefacts.
    """
    layout = OutputLayout(Path(out))
    manifest = RunManifest.read(layout.config)
    if not manifest.producer_id:
        raise UserError(f"{layout.config}: the pairwise stage of this folder did not finish; rerun it first")
    cfg = config or manifest.config
    artefacts = load_run_artefacts(manifest, ArtefactStore(layout.artefacts))
    RunManifest(cfg, manifest.images, manifest.inputs, manifest.pairs, manifest.producer_id,
                manifest.skipped).write(layout.config)
    record_scene_graph(artefacts, [name for name, _ in manifest.inputs], layout, cfg)
    return reconstruct_from_artefacts(artefacts, _metas_from_folder(manifest, cfg.preprocess), layout.root, cfg,
                                      names=[name for name, _ in manifest.inputs], skipped=manifest.skipped)


def load_run_artefacts(manifest: RunManifest, store: ArtefactStore) -> list[PairArtefact]:
    """The artefacts of every pair of ``manifest``, named and oriented as the manifest says.

    Raises:
        UserError: an artefact is missing or unusable (naming the pair and what to rerun).
    """
    out = []
    for i, j in manifest.pairs:
        (name_i, hash_i), (name_j, hash_j) = manifest.inputs[i], manifest.inputs[j]
        art = store.load_valid(pair_key(hash_i, hash_j, manifest.producer_id), hash_i, hash_j, need_geometry=False)
        if art is None:
            raise UserError(f"{store.root}: the artefact of pair {name_i} {name_j} is missing or unusable; "
                            "rerun `pairwise` (or `run`) into this folder to recompute it")
        out.append(replace(art, image_i=name_i, image_j=name_j))
    return out


def record_scene_graph(artefacts: list[PairArtefact], names: list[str], layout: OutputLayout,
                       config: RunConfig) -> FilteredGraph:
    """Filter the pairwise stage's edges at ``config``'s settings and write the scene-graph record."""
    graph = filter_graph(pairwise_edges(artefacts), config.tau, config.min_matches, config.filter_enabled, images=names)
    write_scene_graph(graph.record, layout.root)
    return graph


def image_metas(pw: PairwiseOutput) -> dict[str, ImageMeta]:
    """Network size, original-resolution mapping and colours of every image (for the alignment)."""
    metas = {}
    for f, im in zip(pw.images, pw.prepared):
        h, w = im.shape
        metas[f.name] = ImageMeta(name=f.name, size=(w, h), orig_size=tuple(im.orig_size), to_orig=im.to_orig,
                                  colors=im.rgb)
    return metas


def _metas_from_folder(manifest: RunManifest, preprocess: PreprocessConfig) -> dict[str, ImageMeta] | None:
    """Image metadata re-read from the input folder, or None (derived from the artefacts) if it is gone."""
    folder = Path(manifest.images) if manifest.images else None
    if folder is None or not folder.is_dir():
        log.warning("input folder %s not found: colours and original sizes come from the artefacts", folder)
        return None
    metas = {}
    for name, _ in manifest.inputs:
        try:
            im = preprocess.load(folder / name)
        except (UserError, OSError) as exc:
            log.warning("%s: cannot re-read it (%s): colours and original sizes come from the artefacts", name, exc)
            return None
        h, w = im.shape
        metas[name] = ImageMeta(name=name, size=(w, h), orig_size=tuple(im.orig_size), to_orig=im.to_orig,
                                colors=im.rgb)
    return metas


def _stop(layout: OutputLayout, graph: FilteredGraph, message: str) -> None:
    """Keep the scene-graph record for inspection, then stop with :class:`NothingToDo`."""
    write_scene_graph(graph.record, layout.root)
    raise NothingToDo(message)


def prepare_output(layout: OutputLayout) -> None:
    """Create ``out``; :class:`UserError` if that is impossible or it is not writable."""
    try:
        layout.root.mkdir(parents=True, exist_ok=True)
        probe = layout.root / ".write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"{layout.root}: output folder is not writable ({exc.strerror or exc})") from None


def remove_stale_results(layout: OutputLayout, keep: tuple[Path, ...] = ()) -> None:
    """Remove an earlier run's results from ``layout`` (but ``keep``), so that a failing run leaves no
    result that looks like its own (see :meth:`~mast3r_sfm_dpp.sfm.layout.OutputLayout.remove_results`)."""
    removed = layout.remove_results(keep)
    if removed:
        log.info("removed the previous results in %s (%s); artefacts are kept", layout.root,
                 ", ".join(p.name for p in removed))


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
