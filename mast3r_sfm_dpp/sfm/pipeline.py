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

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU, keep
from mast3r_sfm_dpp.core.checks import (
    check_finite,
    check_int,
    check_min_matches,
    check_positive,
    check_sequence,
    check_tau,
    check_timeout_s,
    check_type,
)
from mast3r_sfm_dpp.core.config import check_field_types, config_from_dict, config_to_dict
from mast3r_sfm_dpp.core.errors import NothingToDo, UserError
from mast3r_sfm_dpp.core.jsonsafe import read_json, write_json
from mast3r_sfm_dpp.core.outputs import check_output_folder
from mast3r_sfm_dpp.core.staging import StagedOutput, staged_output
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.distributed import DEFAULT_TIMEOUT_S, rank_info
from mast3r_sfm_dpp.sfm.align.component import align_scene
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.export.splat import SplatSource, check_splat_source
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
from mast3r_sfm_dpp.sfm.images import ImageFile, scan_folder
from mast3r_sfm_dpp.sfm.known_cameras import KnownCameras, load_known_cameras, with_known_cameras
from mast3r_sfm_dpp.sfm.layout import CONFIG, RESULTS, OutputLayout
from mast3r_sfm_dpp.sfm.masks import (
    MaskFile,
    check_masks,
    mask_artefacts,
    mask_depth_confidence,
    with_masks,
)
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, PairArtefact, pair_key
from mast3r_sfm_dpp.sfm.pairwise.job import (
    PairwiseJob,
    PairwiseOutput,
    run_pairwise_job,
)
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig
from mast3r_sfm_dpp.sfm.scene_graph.graphs import parse_graph, sequential_graph
from mast3r_sfm_dpp.sfm.video import (
    VIDEO_EXTENSIONS,
    FrameSelection,
    VideoConfig,
    check_video,
    extract_frames,
    is_video,
)

log = logging.getLogger(__name__)

MANIFEST_VERSION = 1

Aligner = Callable[..., Reconstruction]
"""The back end that turns the kept pairs into cameras: called as ``aligner(artefacts, graph, images,
config=align_config)`` like :func:`~mast3r_sfm_dpp.sfm.align.component.align_scene` (the default); e.g. the
COLMAP back end of :mod:`mast3r_sfm_dpp.integrations.colmap.backend`. An aligner that writes files has a
method ``writing_into(folder)`` that returns one writing into ``folder`` (the run's staging folder)."""


@dataclass
class RunConfig:
    """Everything ``run`` needs; saved in ``OUT/config.json`` next to the outputs (see :class:`RunManifest`)."""

    weights: str = "dgpp"
    """Weights file or known name (dgpp, dgpp-dg, mast3r); known names are downloaded into the cache on first use."""
    weights_id: str | None = None
    """SHA-256 the weights file must have; every run records it (with ``weights`` as an absolute path) in the
    manifest, so that a replay (``run --config``) refuses a different file. None: any file (``--weights``
    given on the command line resets it)."""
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
    and less confident there; docs/method.md §5.2) before writing points.ply; off exports them all."""
    tsdf_voxel: float | None = None
    """Also fuse each component's depth maps into a mesh (mesh.ply, mesh.glb) on a TSDF grid of this voxel
    size, in the component's world units; none = no mesh."""
    depth_maps: bool = True
    """Write per-image depth and confidence maps (depth/NAME.npz and a PNG preview) in each component folder."""
    export_splat: bool = False
    """Also write components/NNN/splat/ for Gaussian splatting and NeRF trainers (3DGS, gsplat, nerfstudio):
    the photos (hard links, or undistorted copies), a PINHOLE COLMAP model in sparse/0 and nerfstudio's
    transforms.json; needs the input photos."""
    video: VideoConfig = field(default_factory=VideoConfig)
    """Video input (a video file, or a folder of frames with ``frames``): sampling and frame checks."""
    masks: str | None = None
    """Folder of per-image masks, COLMAP's convention: NAME.png for image NAME (e.g. 0001.jpg.png; 0001.png is
    accepted too), black = ignore. Masked pixels give no matches, no influence on the poses, no dense points
    and no mesh; the doppelganger scores are computed on the whole images. An image without a mask keeps every
    pixel; none = no masks."""
    intrinsics: str | None = None
    """Known intrinsics of every image at the ORIGINAL resolution, kept unchanged by the alignment (sets
    align.known_intrinsics): a COLMAP cameras.txt (each image's camera from the images.txt beside it or the
    --poses file; one camera applies to all images; SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV,
    distortion ignored) or a JSON {"NAME": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]} (pixel-centre convention);
    none = estimated."""
    poses: str | None = None
    """Known camera poses: a COLMAP images.txt (world-to-camera, as COLMAP writes it) or a JSON
    {"NAME": 4x4 cam-to-world} (OpenCV axes); images without one are free. What the alignment does with them:
    --known-poses (fixed when not given); none = no known poses."""
    exif_focal_prior: bool = False
    """Read each photo's focal length from its EXIF (FocalLengthIn35mmFilm, else FocalLength with the focal
    plane resolution) and use it as a prior of the alignment; photos without one get none."""

    def __post_init__(self) -> None:
        check_tau(self.tau)
        check_min_matches(self.min_matches)
        check_timeout_s(self.timeout_s)
        check_finite("conf_threshold", "dense points kept iff their confidence > this", self.conf_threshold)
        check_int("seed", "seed of the retrieval graph", self.seed, 0, 2**32 - 1)
        if self.tsdf_voxel is not None:
            check_positive("tsdf_voxel", "TSDF voxel size in world units (--tsdf)", self.tsdf_voxel)
        check_field_types(self)
        for name in ("masks", "intrinsics", "poses"):  # absolute: `align OUT` may run from another folder
            if getattr(self, name) is not None:
                setattr(self, name, str(Path(getattr(self, name)).resolve()))
        if self.intrinsics is not None and not self.align.known_intrinsics:
            self.align = replace(self.align, known_intrinsics=True)
        if self.graph is not None:
            parse_graph(self.graph)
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
    masks: dict[str, str] = field(default_factory=dict)
    """Image name -> SHA-256 of its mask file (:attr:`RunConfig.masks`); empty without masks."""
    video: dict = field(default_factory=dict)
    """Video input: the source and every sampled frame, used or skipped and why
    (:meth:`~mast3r_sfm_dpp.sfm.video.FrameSelection.to_dict`); empty for a folder of photos."""
    known_cameras: dict = field(default_factory=dict)
    """``'intrinsics'`` / ``'poses'`` -> ``{"path": absolute path, "sha256": hex}`` of the known-camera files
    used (:attr:`RunConfig.intrinsics`, :attr:`RunConfig.poses`); empty without."""

    def write(self, path: Path) -> None:
        write_json(path, {"version": MANIFEST_VERSION, **config_to_dict(self)})

    @classmethod
    def read(cls, path: Path) -> RunManifest:
        """The manifest at ``path``; :class:`UserError` naming the file if it is missing or not one."""
        if not Path(path).exists():
            raise UserError(f"{path}: no run manifest (run `pairwise` or `run` into this folder first)")
        data = read_json(path, "run manifest")
        if not isinstance(data, dict) or data.pop("version", None) != MANIFEST_VERSION:
            raise UserError(f"{path}: not a run manifest of version {MANIFEST_VERSION}")
        missing = [k for k in ("config",) if k not in data]
        if missing:
            raise UserError(f"{path}: not a complete run manifest (no {', '.join(missing)!s} entry)")
        manifest = config_from_dict(cls, data, source=str(path))
        n = len(manifest.inputs)
        if any(not (0 <= i < n and 0 <= j < n) or i == j for i, j in manifest.pairs):
            if n == 0:
                raise UserError(f"{path}: the manifest lists pairs but no input images")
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
    image_folder: Path | None = None
    """The input folder (None when the caller gave none)."""


def reconstruct(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig | None = None,
                progress: bool = True, aligner: Aligner | None = None) -> RunResult | None:
    """Reconstruct the images of a folder into ``out`` (see :class:`RunConfig`).

    Under ``torchrun`` every rank computes its share of the pairs; rank 0 then filters, aligns and
    exports alone and returns the result, the other ranks return ``None``. ``aligner``: see :data:`Aligner`.
    The previous results of ``out`` are replaced only when the run succeeds (module docstring).
    """
    check_type("images", images, (str, os.PathLike), "a folder (or video) path")
    cfg = _check_config(config or RunConfig())
    layout = OutputLayout(Path(out))
    if not _is_main_rank():
        return run_pairwise(images, out, cfg, progress)
    known = check_image_inputs(images, cfg)  # before the output folder is locked (created)
    with _staged(layout, "run"):
        timings: dict[str, float] = {}
        with stage_timer("pairwise", timings):
            pw = run_pairwise(images, out, cfg, progress, known=known)
        metas = image_metas(pw, run_masks(cfg, pw.images), pw.known_cameras)
        extra = {"changes": pw.changes, **({"video": pw.video} if pw.video else {})}
        return reconstruct_from_artefacts(pw.artefacts, metas, out, cfg, names=[f.name for f in pw.images],
                                          skipped=pw.skipped, timings=timings, aligner=aligner,
                                          image_folder=layout.frames if pw.video else images, report_extra=extra,
                                          progress=progress)


def run_pairwise(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig,
                 progress: bool = True, known: KnownCameras | None = None) -> PairwiseOutput | None:
    """The pairwise stage of a run into ``out/artefacts``, its scene-graph record and the run manifest.

    The inputs, the pairs file and the weights (against ``config.weights_id``) are checked before anything
    is written. ``known``: the known cameras already checked (:func:`check_image_inputs`), else read here.
    Returns ``None`` on torchrun ranks other than 0.
    """
    config = _check_config(config)
    layout = OutputLayout(Path(out))
    video = None
    if is_video(images) or config.video.frames:
        video = video_frames(images, layout, config, progress)
        images = layout.frames
    scanned = scan_folder(images).images if config.masks or (known is None and _wants_known_cameras(config)) else []
    masks = run_masks(config, scanned) if config.masks else {}  # before anything is written
    known = known if known is not None else run_known_cameras(config, scanned)
    images_root = _check_images_folder(images)
    weights, _ = check_weights(config)
    graph = config.graph
    if video is not None and graph is None and config.pairs_file is None:
        graph = sequential_graph(len(video.used))
        log.info("video: sequential scene graph %s", graph)
    job = PairwiseJob(images=images, out=layout.root, weights=weights, graph=graph,
                      pairs_file=config.pairs_file, preprocess=config.preprocess, pairwise=config.pairwise,
                      on_bad_image=config.on_bad_image, seed=config.seed, progress=progress,
                      timeout_s=config.timeout_s)
    if not _is_main_rank():  # rank 0 holds the folder and writes its results
        return run_pairwise_job(job)
    prepare_output(layout)
    previous = previous_manifest(layout.config)
    record = {} if video is None else video.to_dict()
    with _staged(layout, "pairwise") as stage:
        pw = run_pairwise_job(job)
        _check_weights_id(weights, pw.weights_id, config.weights_id)  # a known name downloaded just now
        saved = replace(config, weights=weights, weights_id=pw.weights_id,  # paths that do not depend on the cwd
                        pairs_file=str(Path(config.pairs_file).resolve()) if config.pairs_file else None)
        manifest = RunManifest(saved, images=str(images_root), inputs=[(f.name, f.sha256) for f in pw.images],
                               pairs=[tuple(p) for p in pw.pairs],
                               producer_id=config.pairwise.producer_id(pw.weights_id, config.preprocess),
                               skipped=dict(pw.skipped), masks=_mask_hashes(masks, pw.images), video=record,
                               known_cameras=known.files)
        manifest.write(stage.path(CONFIG))
        pw.changes = input_changes(previous, manifest)
        pw.video = record
        pw.known_cameras = known
        record_scene_graph(pw.artefacts, [f.name for f in pw.images], stage.root, saved)
    return pw


def check_image_inputs(images: str | os.PathLike, config: RunConfig) -> KnownCameras | None:
    """Check the masks and known-camera files of a folder of photos (:class:`UserError` naming the file) before
    any work; returns the known cameras, or None when a video's frames are checked once extracted
    (:func:`run_pairwise`)."""
    if not (config.masks or _wants_known_cameras(config)) or is_video(images) or config.video.frames:
        return None
    scanned = scan_folder(images).images
    run_masks(config, scanned)
    return run_known_cameras(config, scanned)


def check_weights(config: RunConfig) -> tuple[str, str | None]:
    """The weights of ``config`` for the pairwise job, checked against ``config.weights_id`` when it is set.

    Returns the weights as the manifest records them (a file as its absolute path, a known name as it is)
    and the SHA-256 checked (None when none was: no recorded id, or a known name not downloaded yet, which the
    job downloads and whose id is checked after).

    Raises:
        UserError: the file is missing, or its content is not the one ``config.weights_id`` records.
    """
    from backbone.weights import KNOWN_WEIGHTS, DownloadError, resolve_weights
    from mast3r_sfm_dpp.network import weights_id

    try:
        path = resolve_weights(config.weights, download=False)
    except DownloadError:  # a known name not in the cache yet: downloaded (and verified) by the job
        return config.weights, None
    except UserError as exc:
        if config.weights_id:
            raise UserError(f"{exc}; the configuration records weights of SHA-256 {config.weights_id}: pass "
                            "--weights with that file") from None
        raise
    weights = config.weights if config.weights in KNOWN_WEIGHTS else str(path.resolve())
    if not config.weights_id:
        return weights, None
    _check_weights_id(path, weights_id(path), config.weights_id)
    return weights, config.weights_id


def _check_weights_id(path: str | os.PathLike, found: str, recorded: str | None) -> None:
    if recorded and found != recorded:
        raise UserError(f"{path}: these weights (SHA-256 {found}) are not the ones the configuration records "
                        f"(SHA-256 {recorded}); pass --weights to use them anyway (a new run)")


def _check_config(config: RunConfig) -> RunConfig:
    if not isinstance(config, RunConfig):
        raise TypeError(f"config must be a RunConfig, got {type(config).__name__}")
    return config


def _check_images_folder(images: str | os.PathLike) -> Path:
    """The input folder as an absolute path; :class:`UserError` unless it is a folder."""
    try:
        root = Path(images)
    except TypeError:
        raise TypeError(f"images must be a folder path, got {type(images).__name__}") from None
    if not root.is_dir():
        raise UserError(f"{root}: not a folder" if root.exists() else f"{root}: image folder does not exist")
    return root.resolve()


def _is_main_rank() -> bool:
    return rank_info().rank == 0


def _staged(layout: OutputLayout, command: str):
    """Lock and staging of an output folder of the pipeline (:func:`~mast3r_sfm_dpp.core.staging.staged_output`)."""
    return staged_output(layout.root, command, RESULTS, manifest=CONFIG)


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
    cfg = _check_config(config or RunConfig())
    layout = OutputLayout(Path(out))
    prepare_output(layout)
    with _staged(layout, "align") as stage:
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


def align_output(out: str | os.PathLike, config: RunConfig | None = None) -> RunResult:
    """Filter, align and export again from the artefacts of an earlier ``pairwise``/``run`` folder (no network).

    ``config`` replaces the saved one (its filter, alignment and export fields are used; the pairwise
    fields must describe the saved artefacts). Image colours and original sizes are read from the input
    folder when it is still there, else derived from the artefacts. The folder's previous results are
    replaced only when this succeeds.
    """
    if config is not None:
        _check_config(config)
    layout = OutputLayout(Path(out))
    if not layout.config.is_file():
        RunManifest.read(layout.config)  # the clear error, before the folder is locked (or created)
    with _staged(layout, "align") as stage:
        manifest = RunManifest.read(layout.config)
        if not manifest.producer_id:
            raise UserError(f"{layout.config}: the pairwise stage of this folder did not finish; rerun it first")
        cfg = config or manifest.config
        folder = Path(manifest.images) if manifest.images else None
        if cfg.masks is not None and (folder is None or not folder.is_dir()):
            raise UserError(f"{layout.config}: masks need the input images (to bring them to network resolution), "
                            f"but the input folder {folder} is gone")
        inputs = [ImageFile(folder, name) for name, _ in manifest.inputs] if folder is not None else []
        if _wants_known_cameras(cfg) and (folder is None or not folder.is_dir()):
            raise UserError(f"{layout.config}: known cameras need the input images (to bring them to network "
                            f"resolution), but the input folder {folder} is gone")
        masks = run_masks(cfg, inputs)  # before anything is written
        known = run_known_cameras(cfg, inputs, manifest.known_cameras)
        artefacts = load_run_artefacts(manifest, ArtefactStore(layout.artefacts))
        metas = _metas_from_folder(manifest, cfg.preprocess)
        if (masks or known) and metas is None:
            raise UserError(f"{folder}: the input images cannot be re-read, so the masks or known cameras cannot "
                            "be applied")
        metas = with_known_cameras(with_masks(metas, masks), known) if metas is not None else None
        RunManifest(cfg, manifest.images, manifest.inputs, manifest.pairs, manifest.producer_id,
                    manifest.skipped, _mask_hashes(masks, inputs), manifest.video,
                    known.files).write(stage.path(CONFIG))
        record_scene_graph(artefacts, [name for name, _ in manifest.inputs], stage.root, cfg)
        return reconstruct_from_artefacts(artefacts, metas, layout.root, cfg,
                                          names=[name for name, _ in manifest.inputs], skipped=manifest.skipped,
                                          image_folder=manifest.images,
                                          report_extra={"video": manifest.video} if manifest.video else None)


def previous_manifest(path: Path) -> RunManifest | None:
    """The manifest an earlier run left at ``path``, or None (none there, unreadable, or unfinished)."""
    if not Path(path).is_file():
        return None
    try:
        manifest = RunManifest.read(path)
    except UserError as exc:
        log.info("previous run manifest not usable, all photos count as new: %s", exc)
        return None
    return manifest if manifest.producer_id else None


def input_changes(previous: RunManifest | None, current: RunManifest) -> dict:
    """What is new in ``current`` compared with ``previous`` (the last run into the same folder), logged.

    Photos are compared by name and content hash (a photo replaced under its name is new), pairs by the
    content of their two photos; ``new_pairs`` are the pairs whose artefacts the run had to compute unless an
    older run left them.
    """
    names = [name for name, _ in current.inputs]
    pairs = [(current.inputs[i], current.inputs[j]) for i, j in current.pairs]
    if previous is None:
        log.info("no previous run in this folder: %d photos, %d pairs", len(names), len(pairs))
        return {"previous_run": False, "new_images": names, "removed_images": [],
                "new_pairs": [[a[0], b[0]] for a, b in pairs]}
    before = set(previous.inputs)
    before_pairs = {frozenset((previous.inputs[i][1], previous.inputs[j][1])) for i, j in previous.pairs}
    new_images = [name for name, sha in current.inputs if (name, sha) not in before]
    now = set(current.inputs)
    removed = sorted(name for name, sha in previous.inputs if (name, sha) not in now)
    new_pairs = [[a[0], b[0]] for a, b in pairs if frozenset((a[1], b[1])) not in before_pairs]
    log.info("compared with the previous run: %d new photo(s)%s, %d removed, %d new pair(s) of %d", len(new_images),
             f" ({', '.join(new_images[:5])}{', ...' if len(new_images) > 5 else ''})" if new_images else "",
             len(removed), len(new_pairs), len(pairs))
    return {"previous_run": True, "new_images": new_images, "removed_images": removed, "new_pairs": new_pairs}


def video_frames(source: str | os.PathLike, layout: OutputLayout, config: RunConfig,
                 progress: bool = True) -> FrameSelection:
    """The frames of a video (or of a folder of frames) chosen into ``layout.frames``; the source is checked
    before the output folder is touched."""
    source = Path(source)
    if is_video(source):
        check_video(source)
    elif not source.is_dir():
        raise UserError(f"{source}: not a folder of frames nor a video file ({', '.join(VIDEO_EXTENSIONS)})")
    check_output_folder(layout.frames, [source] if source.is_dir() else [])
    if config.graph is not None and config.pairs_file is None:
        parse_graph(config.graph)  # a bad string fails before the frames are decoded
    prepare_output(layout)
    return extract_frames(source, layout.frames, config.video, progress)


def add_to_report(result: RunResult, extra: dict) -> None:
    """Add keys to ``report.json`` (rewritten atomically) and to ``result.report``."""
    result.report.update(extra)
    write_json(result.out.report_json, result.report)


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


def record_scene_graph(artefacts: list[PairArtefact], names: list[str], folder: Path,
                       config: RunConfig) -> FilteredGraph:
    """Filter the pairwise stage's edges at ``config``'s settings and write the scene-graph record into ``folder``."""
    graph = filter_graph(pairwise_edges(artefacts), config.tau, config.min_matches, config.filter_enabled, images=names)
    write_scene_graph(graph.record, folder)
    return graph


def image_metas(pw: PairwiseOutput, masks: dict[str, MaskFile] | None = None,
                known: KnownCameras | None = None) -> dict[str, ImageMeta]:
    """Network size, original-resolution mapping, colours, masks and known cameras of every image (for the
    alignment)."""
    metas = {}
    for f, im in zip(pw.images, pw.prepared):
        h, w = im.shape
        metas[f.name] = ImageMeta(name=f.name, size=(w, h), orig_size=tuple(im.orig_size), to_orig=im.to_orig,
                                  colors=im.rgb)
    return with_known_cameras(with_masks(metas, masks or {}), known or KnownCameras())


def _wants_known_cameras(config: RunConfig) -> bool:
    return config.intrinsics is not None or config.poses is not None or config.exif_focal_prior


def run_known_cameras(config: RunConfig, images: list[ImageFile], recorded: dict | None = None) -> KnownCameras:
    """The checked known cameras of ``images`` (:attr:`RunConfig.intrinsics`, :attr:`RunConfig.poses`,
    :attr:`RunConfig.exif_focal_prior`; empty without). ``recorded``: the files of an earlier run
    (:attr:`RunManifest.known_cameras`); a file whose content changed since is used, with a warning."""
    if not _wants_known_cameras(config):
        return KnownCameras()
    known = load_known_cameras(images, config.intrinsics, config.poses, exif=config.preprocess.use_exif,
                               exif_focal=config.exif_focal_prior)
    for kind, now in known.files.items():
        before = (recorded or {}).get(kind)
        if before and before.get("path") == now["path"] and before.get("sha256") != now["sha256"]:
            log.warning("%s: %s file changed since the run recorded it (SHA-256 %s, now %s): using it as it is now",
                        now["path"], kind, str(before.get("sha256"))[:12], now["sha256"][:12])
    if config.poses is not None and config.align.known_poses == "none":
        log.warning("%s: known poses given but align.known_poses is 'none': they are ignored", config.poses)
    if config.exif_focal_prior and config.align.fine_solver != "ba":
        log.warning("--exif-focal-prior is used by the bundle adjustment only (--fine-solver ba): ignored with the "
                    "'%s' fine stage", config.align.fine_solver)
    return known


def run_masks(config: RunConfig, images: list[ImageFile]) -> dict[str, MaskFile]:
    """The checked masks of ``images`` (:attr:`RunConfig.masks`; empty without)."""
    if config.masks is None:
        return {}
    return check_masks(config.masks, images, config.preprocess)


def _mask_hashes(masks: dict[str, MaskFile], images: list[ImageFile]) -> dict[str, str]:
    """Name -> mask hash of the images used (for the manifest)."""
    return {f.name: masks[f.name].sha256 for f in images if f.name in masks}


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


def _stop(folder: Path, graph: FilteredGraph, message: str) -> None:
    """Keep the scene-graph record (in ``folder``) for inspection, then stop with :class:`NothingToDo`."""
    write_scene_graph(graph.record, folder)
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
