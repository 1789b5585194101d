"""Known cameras as input: intrinsics and poses from COLMAP text files or JSON, focal priors from EXIF.

Files (read whole, at most :data:`MAX_FILE_BYTES`; every error names the file and the line):

* intrinsics (``RunConfig.intrinsics``), at the ORIGINAL image resolution (after EXIF rotation when the
  front-end applies it):

  - a COLMAP ``cameras.txt`` (or the folder holding it): ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` with
    MODEL one of :data:`SUPPORTED_MODELS` (distortion is ignored, with a warning). Each image's camera is
    the ``CAMERA_ID`` of its line in the poses file (a COLMAP ``images.txt``) or in the ``images.txt``
    beside ``cameras.txt``; with one camera in the file, it applies to every image not listed there.
    COLMAP's pixel origin is the corner of the first pixel: our principal point is COLMAP's minus 0.5.
  - a JSON object ``{"NAME": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], ...}`` or ``{"NAME": {"K": ...,
    "width": W, "height": H}}`` (sizes optional, checked when given), in our pixel-centre convention.

* poses (``RunConfig.poses``): a COLMAP ``images.txt`` (``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``,
  world-to-camera with a Hamilton quaternion, each line followed by its POINTS2D line, which may be empty) or
  a JSON object ``{"NAME": 4x4 cam-to-world}`` (OpenCV camera axes).

* EXIF focal (``RunConfig.exif_focal_prior``): ``FocalLengthIn35mmFilm`` (35 mm equivalent, on the
  diagonal: ``f_px = f35 * hypot(W, H) / 43.27``), else ``FocalLength`` with ``FocalPlaneXResolution``.

:func:`load_known_cameras` reads and checks everything against the input images (before any long work);
:func:`with_known_cameras` puts the result, converted to network resolution with each image's ``to_orig``
(``K_net = inv(to_orig) @ K_orig``), into the :class:`~mast3r_sfm_dpp.sfm.align.inputs.ImageMeta` dicts.
"""
from __future__ import annotations

import json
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
from mast3r_sfm_dpp.core.geometry import pose_inverse, qvec_to_rotmat
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.export.colmap_types import CAMERA_MODELS
from mast3r_sfm_dpp.sfm.images import ImageFile

log = logging.getLogger(__name__)

MAX_FILE_BYTES = 64 * 2**20
"""Largest camera or pose file read (64 MiB)."""
SUPPORTED_MODELS: dict[str, int] = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}
"""COLMAP camera models read (name -> number of distortion parameters, ignored)."""
DIAGONAL_35MM = math.hypot(36.0, 24.0)
"""Diagonal (mm) of a 35 mm film frame: the reference of ``FocalLengthIn35mmFilm``."""
_EXIF_IFD, _F35, _FOCAL, _FP_XRES, _FP_UNIT, _PIXEL_X = 0x8769, 0xA405, 0x920A, 0xA20E, 0xA210, 0xA002
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
"""FocalPlaneResolutionUnit -> millimetres (inch, cm, mm, micrometre)."""
_SHOWN = 8
"""Names listed in a message before '...'."""


@dataclass(frozen=True)
class Intrinsics:
    """Known intrinsics of one image at original resolution (pixel-centre convention)."""

    K: np.ndarray
    """(3, 3) float64."""
    size: tuple[int, int] | None
    """``(W, H)`` the intrinsics are for; ``None``: not given (JSON without sizes)."""
    where: str
    """``FILE:LINE`` they come from (for messages)."""


@dataclass(frozen=True)
class ColmapImage:
    """One line of a COLMAP ``images.txt``."""

    name: str
    camera_id: int
    cam2world: np.ndarray
    """(4, 4) float64 camera-to-world (OpenCV axes)."""
    where: str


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


# ---------------------------------------------------------------------------------------------- files
def read_text(path: str | os.PathLike, what: str) -> str:
    """The UTF-8 text of ``path`` (a ``what`` file); :class:`UserError` naming it if it is missing, larger
    than :data:`MAX_FILE_BYTES` or not UTF-8 text (with the line)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise UserError(f"{path}: {what} is not a file")
        if size > MAX_FILE_BYTES:
            raise UserError(f"{path}: {what} of {size / 2**20:.0f} MiB, more than the {MAX_FILE_BYTES // 2**20} MiB "
                            "read (not a camera file?)")
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise UserError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if len(data) > MAX_FILE_BYTES:  # grew while read
        raise UserError(f"{path}: {what} larger than the {MAX_FILE_BYTES // 2**20} MiB read")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise UserError(f"{path}:{line}: {what} is not UTF-8 text") from None


def _number(text: str, path: Path, line: int, what: str, integer: bool = False) -> float:
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        raise UserError(f"{path}:{line}: {what} must be {'an integer' if integer else 'a number'}, "
                        f"got {text!r}") from None
    if not math.isfinite(value):
        raise UserError(f"{path}:{line}: {what} must be finite, got {text!r}")
    return value


def parse_colmap_cameras(path: str | os.PathLike) -> dict[int, Intrinsics]:
    """Camera id -> intrinsics of a COLMAP ``cameras.txt`` (principal point moved to pixel centres)."""
    path = Path(path)
    cameras: dict[int, Intrinsics] = {}
    for k, raw in enumerate(read_text(path, "COLMAP cameras file").splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) < 4:
            raise UserError(f"{path}:{k}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line!r:.80}")
        cam_id = int(_number(tokens[0], path, k, "CAMERA_ID", integer=True))
        model = tokens[1]
        if model not in SUPPORTED_MODELS:
            known = "a COLMAP model not supported" if model in CAMERA_MODELS else "unknown camera model"
            raise UserError(f"{path}:{k}: camera {cam_id}: {known} {model!r} (supported: "
                            f"{', '.join(SUPPORTED_MODELS)})")
        width = int(_number(tokens[2], path, k, "WIDTH", integer=True))
        height = int(_number(tokens[3], path, k, "HEIGHT", integer=True))
        if width <= 0 or height <= 0:
            raise UserError(f"{path}:{k}: camera {cam_id}: size {width}x{height} must be positive")
        expected = CAMERA_MODELS[model][1]
        if len(tokens) - 4 != expected:
            raise UserError(f"{path}:{k}: camera {cam_id}: {model} takes {expected} parameters, got {len(tokens) - 4}")
        params = [_number(t, path, k, "a camera parameter") for t in tokens[4:]]
        if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
            fx = fy = params[0]
            cx, cy = params[1:3]
        else:
            fx, fy, cx, cy = params[:4]
        distortion = params[len(params) - SUPPORTED_MODELS[model]:] if SUPPORTED_MODELS[model] else []
        if fx <= 0 or fy <= 0:
            raise UserError(f"{path}:{k}: camera {cam_id}: focal lengths must be positive, got {fx:g}, {fy:g}")
        if any(d != 0 for d in distortion):
            log.warning("%s:%d: camera %d (%s): distortion %s ignored (the alignment models pinhole cameras)",
                        path, k, cam_id, model, " ".join(f"{d:g}" for d in distortion))
        if cam_id in cameras:
            raise UserError(f"{path}:{k}: camera {cam_id} defined twice (first at {cameras[cam_id].where})")
        K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
        cameras[cam_id] = Intrinsics(K, (width, height), f"{path}:{k}")
    if not cameras:
        raise UserError(f"{path}: no camera in this COLMAP cameras file")
    return cameras


def _is_points_line(tokens: list[str]) -> bool:
    """Whether ``tokens`` can be a POINTS2D line (X Y POINT3D_ID triples; a cheap check)."""
    return len(tokens) % 3 == 0 and (not tokens or tokens[-1].lstrip("-").isdigit())


def parse_colmap_images(path: str | os.PathLike) -> dict[str, ColmapImage]:
    """Image name -> pose and camera id of a COLMAP ``images.txt`` (two lines per image, as COLMAP reads it:
    the line after an image line is its POINTS2D line, which may be empty)."""
    path = Path(path)
    lines = read_text(path, "COLMAP images file").splitlines()
    images: dict[str, ColmapImage] = {}
    k = 0
    while k < len(lines):
        line = lines[k].strip()
        k += 1
        at = k  # the image line's number
        if not line or line.startswith("#"):
            continue
        parts = line.split(maxsplit=9)
        if len(parts) < 10:
            raise UserError(f"{path}:{k}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line!r:.80}")
        _number(parts[0], path, k, "IMAGE_ID", integer=True)
        q = np.array([_number(t, path, k, "a quaternion component (QW QX QY QZ)") for t in parts[1:5]])
        t = np.array([_number(t, path, k, "a translation component (TX TY TZ)") for t in parts[5:8]])
        camera_id = int(_number(parts[8], path, k, "CAMERA_ID", integer=True))
        name = parts[9].strip()
        norm = float(np.linalg.norm(q))
        if not 0.5 < norm < 2:
            raise UserError(f"{path}:{k}: image {name}: quaternion {q.tolist()} is not a rotation (norm {norm:g})")
        if k < len(lines):  # its POINTS2D line (missing at the end of the file: none)
            if not _is_points_line(lines[k].split()):
                raise UserError(f"{path}:{k + 1}: expected the POINTS2D line of image {name} (X Y POINT3D_ID "
                                f"triples, may be empty; COLMAP's images.txt has two lines per image), got "
                                f"{lines[k].strip()!r:.80}")
            k += 1
        if name in images:
            raise UserError(f"{path}:{at}: image {name} listed twice (first at {images[name].where})")
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = qvec_to_rotmat(q), t
        images[name] = ColmapImage(name, camera_id, pose_inverse(w2c), f"{path}:{at}")
    return images


def _json_object(path: Path, what: str) -> tuple[dict, str]:
    text = read_text(path, what)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}:{exc.lineno}: {what} is not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}:1: {what} must be a JSON object of image name -> entry")
    return data, text


def _json_where(path: Path, text: str, name: str) -> str:
    """``FILE:LINE`` of an entry's key (the first occurrence of the quoted name)."""
    pos = text.find(json.dumps(name))
    return f"{path}:{text.count(chr(10), 0, pos) + 1 if pos >= 0 else 1}"


def _matrix(value, shape: tuple[int, int], where: str, what: str) -> np.ndarray:
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != shape or not np.isfinite(m).all():
        raise UserError(f"{where}: {what} must be a {shape[0]}x{shape[1]} array of finite numbers, got {value!r:.80}")
    return m


def parse_intrinsics_json(path: str | os.PathLike) -> dict[str, Intrinsics]:
    """Image name -> intrinsics of a JSON intrinsics file (pixel-centre convention, original resolution)."""
    path = Path(path)
    data, text = _json_object(path, "intrinsics file")
    out = {}
    for name, entry in data.items():
        where = _json_where(path, text, name)
        size = None
        if isinstance(entry, dict):
            unknown = set(entry) - {"K", "width", "height"}
            if "K" not in entry or unknown:
                raise UserError(f"{where}: entry {name!r} must hold 'K' (and optionally 'width', 'height'), "
                                f"got keys {sorted(entry)}")
            if ("width" in entry) != ("height" in entry):
                raise UserError(f"{where}: entry {name!r}: give both 'width' and 'height' or neither")
            if "width" in entry:
                w, h = entry["width"], entry["height"]
                if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
                    raise UserError(f"{where}: entry {name!r}: width and height must be positive integers")
                size = (w, h)
            entry = entry["K"]
        K = _matrix(entry, (3, 3), where, f"K of {name!r}")
        if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0, 0, 1]):
            raise UserError(f"{where}: K of {name!r} must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew)")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise UserError(f"{where}: K of {name!r}: focal lengths must be positive")
        out[name] = Intrinsics(K, size, where)
    return out


def parse_poses_json(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Image name -> (4, 4) cam-to-world of a JSON poses file (rotation part checked)."""
    path = Path(path)
    data, text = _json_object(path, "poses file")
    out = {}
    for name, entry in data.items():
        where = _json_where(path, text, name)
        T = _matrix(entry, (4, 4), where, f"cam2world of {name!r}")
        R = T[:3, :3]
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R.T @ R, np.eye(3), atol=1e-4) \
                or np.linalg.det(R) <= 0:
            raise UserError(f"{where}: cam2world of {name!r} is not a rigid pose (rotation, translation, last row "
                            "0 0 0 1)")
        out[name] = T
    return out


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
