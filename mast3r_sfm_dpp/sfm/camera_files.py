"""Known-camera files: intrinsics and poses from COLMAP text files or JSON, each error naming the file and line.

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
"""
from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.geometry import pose_inverse, qvec_to_rotmat
from mast3r_sfm_dpp.core.jsonsafe import parse_json
from mast3r_sfm_dpp.sfm.export.colmap_types import CAMERA_MODELS

log = logging.getLogger(__name__)

MAX_FILE_BYTES = 64 * 2**20
"""Largest camera or pose file read (64 MiB)."""
SUPPORTED_MODELS: dict[str, int] = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}
"""COLMAP camera models read (name -> number of distortion parameters, ignored)."""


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
    data = parse_json(text, path, what)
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
