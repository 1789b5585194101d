"""Known cameras as input: intrinsics and poses from COLMAP text files or JSON, focal priors from EXIF.

The files (``RunConfig.intrinsics``: a COLMAP ``cameras.txt`` or JSON; ``RunConfig.poses``: a COLMAP
``images.txt`` or JSON) are parsed by :mod:`mast3r_sfm_dpp.sfm.camera_files`. EXIF focal
(``RunConfig.exif_focal_prior``): ``FocalLengthIn35mmFilm`` (35 mm equivalent, on the diagonal:
``f_px = f35 * hypot(W, H) / 43.27``), else ``FocalLength`` with ``FocalPlaneXResolution``.

:func:`load_known_cameras` reads and checks everything against the input images (before any long work);
:func:`with_known_cameras` puts the result, converted to network resolution with each image's ``to_orig``
(``K_net = inv(to_orig) @ K_orig``), into the :class:`~mast3r_sfm_dpp.sfm.align.inputs.ImageMeta` dicts.
"""
from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from PIL import Image

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.camera_files import (
    ColmapImage,
    Intrinsics,
    parse_colmap_cameras,
    parse_colmap_images,
    parse_intrinsics_json,
    parse_poses_json,
)
from mast3r_sfm_dpp.sfm.images import ImageFile

log = logging.getLogger(__name__)

DIAGONAL_35MM = math.hypot(36.0, 24.0)
"""Diagonal (mm) of a 35 mm film frame: the reference of ``FocalLengthIn35mmFilm``."""
_EXIF_IFD, _F35, _FOCAL, _FP_XRES, _FP_UNIT, _PIXEL_X = 0x8769, 0xA405, 0x920A, 0xA20E, 0xA210, 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
"""FocalPlaneResolutionUnit -> millimetres (inch, cm, mm, micrometre)."""
_SHOWN = 8
"""Names listed in a message before '...'."""


@dataclass
class KnownCameras:
    """What the user knows about the input images, checked against them (original resolution)."""

    intrinsics: dict[str, Intrinsics] = field(default_factory=dict)
    """Image name -> intrinsics (every input image when an intrinsics file is given)."""
    poses: dict[str, np.ndarray] = field(default_factory=dict)
    """Image name -> (4, 4) cam-to-world in the user's world frame."""
    focal: dict[str, float] = field(default_factory=dict)
    """Image name -> EXIF focal length (px, original resolution); images without one are absent."""
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    """Image name -> ``(W, H)`` as the front-end sees it (after EXIF rotation when applied)."""
    files: dict[str, dict[str, str]] = field(default_factory=dict)
    """``'intrinsics'`` / ``'poses'`` -> ``{"path": absolute path, "sha256": hex}`` (for the manifest)."""

    def __bool__(self) -> bool:
        return bool(self.intrinsics or self.poses or self.focal)


# ---------------------------------------------------------------------------------------------- images
def image_header(path: Path, exif: bool, focal: bool) -> tuple[tuple[int, int], float | None]:
    """``(W, H)`` of an image as the front-end sees it (swapped by an EXIF rotation by 90 degrees when
    ``exif``) and, if ``focal``, its EXIF focal length in pixels at that resolution (None without one)."""
    with Image.open(path) as image:
        w, h = image.size
        tags = image.getexif()
        if exif and tags.get(0x0112, 1) in (5, 6, 7, 8):
            size = (h, w)
        else:
            size = (w, h)
        return size, exif_focal_px(tags, (w, h)) if focal else None


def exif_focal_px(tags: Image.Exif, stored: tuple[int, int]) -> float | None:
    """Focal length (px) of EXIF ``tags`` for an image stored at ``stored`` = (W, H); None without one."""
    ifd = tags.get_ifd(_EXIF_IFD)

    def value(tag: int) -> float | None:
        v = ifd.get(tag, tags.get(tag))
        try:
            v = float(v)
        except (TypeError, ValueError, ZeroDivisionError):
            return None
        return v if math.isfinite(v) and v > 0 else None

    f35 = value(_F35)
    if f35 is not None:
        return f35 * math.hypot(*stored) / DIAGONAL_35MM
    f_mm, xres = value(_FOCAL), value(_FP_XRES)
    unit = _UNIT_MM.get(int(value(_FP_UNIT) or 2))  # EXIF default: inches
    if f_mm is None or xres is None or unit is None:
        return None
    px_per_mm = xres / unit  # at the resolution of PixelXDimension
    pixel_x = value(_PIXEL_X)
    return f_mm * px_per_mm * (stored[0] / pixel_x if pixel_x else 1.0)


# ---------------------------------------------------------------------------------------------- loading
def _listed(names: Sequence[str]) -> str:
    names = sorted(names)
    return ", ".join(names[:_SHOWN]) + (f", ... ({len(names)} in all)" if len(names) > _SHOWN else "")


def _file_record(path: Path) -> dict[str, str]:
    return {"path": str(path.resolve()), "sha256": file_sha256(path)}


def _colmap_cameras_file(path: Path) -> Path:
    return path / "cameras.txt" if path.is_dir() else path


def load_known_cameras(images: Sequence[ImageFile], intrinsics: str | os.PathLike | None = None,
                       poses: str | os.PathLike | None = None, exif: bool = False,
                       exif_focal: bool = False) -> KnownCameras:
    """Read and check the known cameras of ``images`` (see the module docstring); ``exif``: the front-end
    applies EXIF rotations (sizes are compared after them).

    Raises:
        UserError: a file is missing, too large or malformed (naming the file and line), an image has no
            intrinsics, or intrinsics are for another image size.
    """
    known = KnownCameras()
    if intrinsics is None and poses is None and not exif_focal:
        return known
    names = {im.name for im in images}
    for im in images:
        try:
            known.sizes[im.name], f = image_header(im.path, exif, exif_focal)
        except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
            continue  # an unreadable image is skipped (and reported) by the image checks
        if f is not None:
            known.focal[im.name] = f
    if exif_focal:
        without = sorted(set(known.sizes) - set(known.focal))
        log.info("EXIF focal prior: %d of %d image(s) have one%s", len(known.focal), len(known.sizes),
                 f" (none for {_listed(without)})" if without else "")
    colmap_images: dict[str, ColmapImage] | None = None
    if poses is not None:
        poses = Path(poses)
        if poses.suffix.lower() == ".json":
            known.poses = parse_poses_json(poses)
        else:
            colmap_images = parse_colmap_images(poses)
            known.poses = {name: im.cam2world for name, im in colmap_images.items()}
        known.files["poses"] = _file_record(poses)
        _report_names(poses, "poses", known.poses, names)
        known.poses = {n: T for n, T in known.poses.items() if n in names}
    if intrinsics is not None:
        known.intrinsics = _image_intrinsics(Path(intrinsics), known, colmap_images, names)
    for name, intr in known.intrinsics.items():
        found = known.sizes.get(name)
        if intr.size is not None and found is not None and tuple(intr.size) != found:
            hint = (" (the image is rotated by its EXIF orientation)" if tuple(intr.size) == found[::-1] and exif
                    else "; intrinsics are at the original image resolution")
            raise UserError(f"{intr.where}: intrinsics of image {name} are for {intr.size[0]}x{intr.size[1]} but "
                            f"the image is {found[0]}x{found[1]}{hint}")
        cx, cy = intr.K[:2, 2]
        if found is not None and not (-0.5 <= cx <= found[0] - 0.5 and -0.5 <= cy <= found[1] - 0.5):
            log.warning("%s: principal point of image %s (%.1f, %.1f) is outside its %dx%d pixels", intr.where,
                        name, intr.K[0, 2], intr.K[1, 2], *found)
    return known


def _report_names(path: Path, what: str, given: Mapping, names: set[str]) -> None:
    unknown = sorted(set(given) - names)
    if unknown:
        log.warning("%s: %d %s name(s) not among the input images, ignored: %s", path, len(unknown), what,
                    _listed(unknown))
    missing = sorted(names - set(given))
    if what == "poses":
        log.info("%s: known poses of %d of %d image(s)%s", path, len(names) - len(missing), len(names),
                 f"; without one (free): {_listed(missing)}" if missing else "")


def _image_intrinsics(path: Path, known: KnownCameras, colmap_images: dict[str, ColmapImage] | None,
                      names: set[str]) -> dict[str, Intrinsics]:
    """Image name -> intrinsics of every input image (:class:`UserError` naming those without)."""
    if path.suffix.lower() == ".json":
        given = parse_intrinsics_json(path)
        known.files["intrinsics"] = _file_record(path)
        _report_names(path, "intrinsics", given, names)
        out = {n: given[n] for n in names if n in given}
    else:
        path = _colmap_cameras_file(path)
        cameras = parse_colmap_cameras(path)
        known.files["intrinsics"] = _file_record(path)
        if colmap_images is None and (path.parent / "images.txt").is_file():
            colmap_images = parse_colmap_images(path.parent / "images.txt")
        listed = colmap_images or {}
        only = next(iter(cameras)) if len(cameras) == 1 else None
        out = {}
        for name in names:
            entry = listed.get(name)
            if entry is None:
                if only is not None:
                    out[name] = cameras[only]
                continue
            if entry.camera_id not in cameras:
                raise UserError(f"{entry.where}: image {name} has CAMERA_ID {entry.camera_id}, not in {path}")
            out[name] = cameras[entry.camera_id]
    missing = sorted(names - set(out))
    if missing:
        how = ("" if path.suffix.lower() == ".json" else
               f" ({len(cameras)} cameras and no images.txt beside it nor a COLMAP --poses file giving each image's "
               "camera)" if colmap_images is None else " (not in the images file that gives each image's camera)")
        raise UserError(f"{path}: no intrinsics for {len(missing)} of {len(names)} input image(s){how}: "
                        f"{_listed(missing)}; every image needs them")
    return out


# ---------------------------------------------------------------------------------------------- metadata
def network_intrinsics(K_orig: np.ndarray, to_orig: np.ndarray) -> np.ndarray:
    """(3, 3) intrinsics at network resolution of ``K_orig`` (``to_orig``: network -> original pixels)."""
    K = np.linalg.inv(np.asarray(to_orig, np.float64)) @ np.asarray(K_orig, np.float64)
    K[2] = (0.0, 0.0, 1.0)  # exact, not 1 - 1e-17
    return K


def with_known_cameras(metas: Mapping[str, ImageMeta], known: KnownCameras) -> dict[str, ImageMeta]:
    """``metas`` with ``K`` (network resolution), ``cam2world`` and ``focal_prior`` set from ``known``.

    Raises:
        UserError: an image with known intrinsics or an EXIF focal has no ``to_orig``, or its original size is
            not the one checked by :func:`load_known_cameras`.
    """
    out = dict(metas)
    if not known:
        return out
    for name, meta in metas.items():
        changes: dict = {}
        if name in known.poses:
            changes["cam2world"] = np.array(known.poses[name], np.float64)
        if name in known.intrinsics or name in known.focal:
            if meta.to_orig is None:
                raise UserError(f"image {name}: its original resolution is unknown, so known intrinsics cannot be "
                                "brought to network resolution")
            if meta.orig_size is not None and name in known.sizes and tuple(meta.orig_size) != known.sizes[name]:
                raise UserError(f"image {name}: original size {meta.orig_size} differs from the size "
                                f"{known.sizes[name]} its known camera was checked against")
            if name in known.intrinsics:
                changes["K"] = network_intrinsics(known.intrinsics[name].K, meta.to_orig)
            if name in known.focal:
                scale = math.sqrt(abs(np.linalg.det(np.asarray(meta.to_orig, np.float64)[:2, :2])))
                changes["focal_prior"] = known.focal[name] / scale
        if changes:
            out[name] = replace(meta, **changes)
    return out
