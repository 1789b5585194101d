"""Checks and preparations of a run's inputs before any work: weights, images, masks, known cameras, video
frames, the output folder."""
from __future__ import annotations

import logging
import os
from pathlib import Path

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.outputs import check_output_folder
from mast3r_sfm_dpp.core.staging import staged_output
from mast3r_sfm_dpp.distributed import rank_info
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.images import ImageFile, scan_folder
from mast3r_sfm_dpp.sfm.known_cameras import KnownCameras, load_known_cameras, with_known_cameras
from mast3r_sfm_dpp.sfm.layout import CONFIG, RESULTS, OutputLayout
from mast3r_sfm_dpp.sfm.masks import MaskFile, check_masks, with_masks
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseOutput
from mast3r_sfm_dpp.sfm.scene_graph.graphs import parse_graph
from mast3r_sfm_dpp.sfm.video import VIDEO_EXTENSIONS, FrameSelection, check_video, extract_frames, is_video

from .manifest import RunManifest
from .run_config import RunConfig

log = logging.getLogger(__name__)


def check_image_inputs(images: str | os.PathLike, config: RunConfig) -> KnownCameras | None:
    """Check the masks and known-camera files of a folder of photos (:class:`UserError` naming the file) before
    any work; returns the known cameras, or None when a video's frames are checked once extracted
    (:func:`run_pairwise`)."""
    if not (config.masks or wants_known_cameras(config)) or is_video(images) or config.video.frames:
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
    check_weights_id(path, weights_id(path), config.weights_id)
    return weights, config.weights_id


def check_weights_id(path: str | os.PathLike, found: str, recorded: str | None) -> None:
    if recorded and found != recorded:
        raise UserError(f"{path}: these weights (SHA-256 {found}) are not the ones the configuration records "
                        f"(SHA-256 {recorded}); pass --weights to use them anyway (a new run)")


def check_images_folder(images: str | os.PathLike) -> Path:
    """The input folder as an absolute path; :class:`UserError` unless it is a folder."""
    try:
        root = Path(images)
    except TypeError:
        raise TypeError(f"images must be a folder path, got {type(images).__name__}") from None
    if not root.is_dir():
        raise UserError(f"{root}: not a folder" if root.exists() else f"{root}: image folder does not exist")
    return root.resolve()


def is_main_rank() -> bool:
    return rank_info().rank == 0


def staged(layout: OutputLayout, command: str):
    """Lock and staging of an output folder of the pipeline (:func:`~mast3r_sfm_dpp.core.staging.staged_output`)."""
    return staged_output(layout.root, command, RESULTS, manifest=CONFIG)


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


def wants_known_cameras(config: RunConfig) -> bool:
    return config.intrinsics is not None or config.poses is not None or config.exif_focal_prior


def run_known_cameras(config: RunConfig, images: list[ImageFile], recorded: dict | None = None) -> KnownCameras:
    """The checked known cameras of ``images`` (:attr:`RunConfig.intrinsics`, :attr:`RunConfig.poses`,
    :attr:`RunConfig.exif_focal_prior`; empty without). ``recorded``: the files of an earlier run
    (:attr:`RunManifest.known_cameras`); a file whose content changed since is used, with a warning."""
    if not wants_known_cameras(config):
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
    if config.exif_focal_prior and config.align.fine_solver == "adam":
        log.warning("--exif-focal-prior is used by the bundle adjustment only (--fine-solver ba or auto): ignored "
                    "with the 'adam' fine stage")
    return known


def run_masks(config: RunConfig, images: list[ImageFile]) -> dict[str, MaskFile]:
    """The checked masks of ``images`` (:attr:`RunConfig.masks`; empty without)."""
    if config.masks is None:
        return {}
    return check_masks(config.masks, images, config.preprocess)


def mask_hashes(masks: dict[str, MaskFile], images: list[ImageFile]) -> dict[str, str]:
    """Name -> mask hash of the images used (for the manifest)."""
    return {f.name: masks[f.name].sha256 for f in images if f.name in masks}


def metas_from_folder(manifest: RunManifest, preprocess: PreprocessConfig) -> dict[str, ImageMeta] | None:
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


def prepare_output(layout: OutputLayout) -> None:
    """Create ``out``; :class:`UserError` if that is impossible or it is not writable."""
    try:
        layout.root.mkdir(parents=True, exist_ok=True)
        probe = layout.root / ".write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UserError(f"{layout.root}: output folder is not writable ({exc.strerror or exc})") from None
