"""Per-image masks (COLMAP's convention): pixels to ignore in the geometry, never in the doppelganger score.

A mask folder holds ``NAME.png`` for image ``NAME`` (its full file name, e.g. ``0001.jpg.png``; ``0001.png``,
the stem, is accepted too); black (0) = ignore, any other value = use; an image without a mask keeps every
pixel. A mask has the image's size (after EXIF rotation when the front-end applies it) or at least its aspect
ratio, and is brought to network resolution exactly as its image is (same crop and resize), nearest
neighbour: each network pixel takes the mask value at the original pixel its centre maps to (``to_orig``).

What a mask changes (applied when the alignment reads the pair artefacts, so the network outputs and their
artefacts stay as they are and a changed mask recomputes only the alignment and the exports):

* matches with a masked pixel in either image are dropped (alignment, sparse points, COLMAP back end);
* masked pixels get the lowest confidence, 1 (weight 0.001 in the canonical views and the pairwise
  Procrustes, against about 1 to 30 elsewhere), so they neither anchor nor steer the poses;
* after the alignment their dense confidence is 0: no point in ``points.ply``, not in the depth maps'
  kept mask, no TSDF input.

The doppelganger scores are computed on the unmasked images, as without masks.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.core.types import Reconstruction
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.images import ImageFile
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

log = logging.getLogger(__name__)

MASK_SUFFIX = ".png"
ASPECT_TOLERANCE = 0.01
"""Largest relative difference of the aspect ratios (W/H) of a mask and its image."""
MASKED_CONF = 1.0
"""Confidence given to masked pixels in the pair artefacts (the lowest valid one)."""


@dataclass(frozen=True)
class MaskFile:
    """The mask of one image."""

    name: str
    """The image's name."""
    path: Path
    sha256: str
    """Hex SHA-256 of the mask file's bytes (in ``config.json`` and, through the masked inputs, the keys of
    the alignment cache)."""


def mask_path(folder: Path, name: str) -> Path | None:
    """``folder/NAME.png``, else ``folder/STEM.png`` (``NAME`` without its extension), else ``None``."""
    for candidate in (folder / f"{name}{MASK_SUFFIX}", folder / f"{os.path.splitext(name)[0]}{MASK_SUFFIX}"):
        if candidate.is_file():
            return candidate
    return None


def _oriented_size(path: Path, exif: bool) -> tuple[int, int]:
    """``(W, H)`` of an image as the front-end sees it (swapped when an EXIF rotation by 90 degrees applies)."""
    with Image.open(path) as image:
        w, h = image.size
        if exif and image.getexif().get(0x0112, 1) in (5, 6, 7, 8):
            return h, w
    return w, h


def read_mask(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W) bool mask of a file (True = use the pixel); ``size``: the image's ``(W, H)`` to check the
    aspect ratio against. :class:`UserError` naming the file if it is unreadable or of another shape."""
    try:
        with Image.open(path) as image:
            values = np.asarray(ImageOps.grayscale(image) if image.mode not in ("1", "L", "I", "I;16") else image)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise UserError(f"{path}: cannot read mask ({exc})") from None
    mask = values != 0
    if size is not None:
        (w, h), (mh, mw) = size, mask.shape
        if abs((mw / mh) / (w / h) - 1) > ASPECT_TOLERANCE:
            raise UserError(f"{path}: mask of {mw}x{mh} does not fit its image of {w}x{h} (other aspect ratio); "
                            "masks have the image's size (black = ignore)")
    return mask


def check_masks(folder: str | os.PathLike, images: Sequence[ImageFile],
                preprocess: PreprocessConfig | None = None) -> dict[str, MaskFile]:
    """The masks of ``images`` in ``folder`` (every one read and checked against its image, before any work).

    Raises:
        UserError: the folder is missing, holds no mask of any image, or a mask is unreadable or does not
            fit its image (naming the file).
    """
    root = Path(folder)
    if not root.is_dir():
        raise UserError(f"{root}: mask folder not found")
    exif = (preprocess or PreprocessConfig()).use_exif
    found: dict[str, MaskFile] = {}
    for im in images:
        path = mask_path(root, im.name)
        if path is None:
            continue
        try:
            size = _oriented_size(im.path, exif)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
            continue  # an unreadable image is skipped (and reported) by the image checks
        read_mask(path, size)
        found[im.name] = MaskFile(im.name, path, file_sha256(path))
    if images and not found:
        raise UserError(f"{root}: no mask for any of the {len(images)} image(s) (expected NAME.png per image, "
                        f"e.g. {images[0].name}{MASK_SUFFIX})")
    log.info("masks: %d of %d image(s) have one (%s); the others keep every pixel", len(found), len(images), root)
    return found


def network_mask(path: Path, to_orig: np.ndarray, orig_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool mask at network resolution ``size`` = (W, H): the original mask sampled (nearest) at the
    original pixel of every network pixel centre (``to_orig``: network -> original pixel centres; ``orig_size``:
    the original (W, H)), i.e. the image's own crop and resize."""
    mask = read_mask(path, orig_size)
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w]
    orig = np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)]).T @ np.asarray(to_orig, np.float64).T
    (ow, oh), (mh, mw) = orig_size, mask.shape
    # original pixel centre -> mask pixel (the mask may be the image resized: same aspect ratio)
    mx = np.clip(np.floor((orig[:, 0] + 0.5) * mw / ow), 0, mw - 1).astype(np.int64)
    my = np.clip(np.floor((orig[:, 1] + 0.5) * mh / oh), 0, mh - 1).astype(np.int64)
    return mask[my, mx].reshape(h, w)


def with_masks(metas: Mapping[str, ImageMeta], masks: Mapping[str, MaskFile]) -> dict[str, ImageMeta]:
    """``metas`` with :attr:`ImageMeta.mask` set for every image that has a mask (their ``to_orig`` and
    ``orig_size`` place the mask)."""
    out = dict(metas)
    for name, mask in masks.items():
        meta = out.get(name)
        if meta is None:
            continue
        if meta.to_orig is None or meta.orig_size is None:
            raise UserError(f"{mask.path}: the original size of image {name} is unknown; cannot place its mask")
        out[name] = replace(meta, mask=network_mask(mask.path, meta.to_orig, meta.orig_size, meta.size))
    return out


def _masked_conf(conf: np.ndarray, keep: np.ndarray) -> np.ndarray:
    return np.where(keep, conf, np.asarray(MASKED_CONF, conf.dtype))


def _strided(keep: np.ndarray, stride: int, shape: tuple[int, ...]) -> np.ndarray:
    """The mask at the partner-map pixels ``s//2 + k s`` (the sampling of ``pts_ij`` / ``pts_ji``)."""
    return keep[stride // 2::stride, stride // 2::stride][:shape[0], :shape[1]]


def mask_artefact(art: PairArtefact, keep_i: np.ndarray | None, keep_j: np.ndarray | None) -> PairArtefact:
    """``art`` without the matches that touch a masked pixel and with masked pixels at confidence
    :data:`MASKED_CONF` (``keep_*``: (H, W) bool network-resolution masks, True = use; ``None``: no mask)."""
    if art.geometry is None or (keep_i is None and keep_j is None):
        return art
    g = dict(art.geometry)
    ok = np.ones(len(g["xy_i"]), bool)
    for keep, self_key, partner_key, xy_key in ((keep_i, "conf_ii", "conf_ij", "xy_i"),
                                                (keep_j, "conf_jj", "conf_ji", "xy_j")):
        if keep is None:
            continue
        g[self_key] = _masked_conf(g[self_key], keep)
        g[partner_key] = _masked_conf(g[partner_key], _strided(keep, art.partner_stride, g[partner_key].shape))
        xy = g[xy_key]
        ok &= keep[xy[:, 1], xy[:, 0]]
    for key in ("xy_i", "xy_j", "match_conf"):
        g[key] = g[key][ok]
    return replace(art, geometry=g)


def mask_artefacts(artefacts: Sequence[PairArtefact],
                   metas: Mapping[str, ImageMeta] | None) -> Sequence[PairArtefact]:
    """Every artefact through :func:`mask_artefact` with the masks of ``metas`` (a list); ``artefacts`` itself
    when no image has a mask."""
    masks = {name: m.mask for name, m in (metas or {}).items() if m.mask is not None}
    if not masks:
        return artefacts
    out, before, after = [], 0, 0
    for art in artefacts:
        masked = mask_artefact(art, masks.get(art.image_i), masks.get(art.image_j))
        before, after = before + art.num_matches, after + masked.num_matches
        out.append(masked)
    log.info("masks: %d of %d match(es) touch a masked pixel and are dropped", before - after, before)
    return out


def mask_depth_confidence(recon: Reconstruction, metas: Mapping[str, ImageMeta] | None) -> None:
    """Set the dense confidence of masked pixels to 0 in every registered image (in place): no dense point,
    no depth-map kept pixel, no TSDF input there."""
    for comp in recon.components:
        for im in comp.images:
            meta = (metas or {}).get(im.name)
            if meta is None or meta.mask is None or im.depth_conf is None:
                continue
            if meta.mask.shape != im.depth_conf.shape:
                raise ValueError(f"{im.name}: mask of shape {meta.mask.shape} for a depth map of {im.depth_conf.shape}")
            im.depth_conf = np.where(meta.mask, im.depth_conf, 0).astype(im.depth_conf.dtype)
