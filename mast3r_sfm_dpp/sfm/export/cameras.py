"""``cameras.json`` of a component (writer and reader) and camera-frustum geometry for drawings.

``cameras.json``::

    {"format": "mast3r_sfm_dpp/cameras", "version": 1, "conventions": "...",
     "images": [{"image_id": 0, "name": "a.jpg",
                 "size": [W, H], "K": 3x3,                 # network resolution
                 "orig_size": [W, H] | null, "K_orig": 3x3 | null,   # original resolution
                 "cam2world": 4x4}, ...]}

``image_id`` is the index of the image in its component (the ``image_id`` of the PLY vertices).
Conventions are those of :mod:`mast3r_sfm_dpp.core.types` (OpenCV frame, cam-to-world, pixel centres).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import read_json, write_json
from mast3r_sfm_dpp.core.types import RegisteredImage

FORMAT = "mast3r_sfm_dpp/cameras"
VERSION = 1
CONVENTIONS = ("OpenCV camera frame (x right, y down, z forward); cam2world maps camera to world points; "
               "K in the pixel-centre convention (pixel (u, v) is centred at (u, v)); sizes are (W, H)")

FRUSTUM_EDGES = ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1))
"""Index pairs into the (5, 3) output of :func:`frustum_vertices` that draw a camera pyramid."""


def _image_record(index: int, image: RegisteredImage) -> dict:
    def as_list(a):
        return None if a is None else np.asarray(a, dtype=float).tolist()

    return {
        "image_id": index, "name": image.name,
        "size": list(map(int, image.size)), "K": as_list(image.K),
        "orig_size": None if image.orig_size is None else list(map(int, image.orig_size)),
        "K_orig": as_list(image.K_orig),
        "cam2world": as_list(image.cam2world),
    }


def cameras_dict(images: list[RegisteredImage]) -> dict:
    """The ``cameras.json`` content of ``images`` (in component order)."""
    return {"format": FORMAT, "version": VERSION, "conventions": CONVENTIONS,
            "images": [_image_record(i, im) for i, im in enumerate(images)]}


def write_cameras(path: Path, images: list[RegisteredImage]) -> Path:
    """Write ``cameras.json`` atomically."""
    return write_json(path, cameras_dict(images))


def read_cameras(path: Path) -> list[RegisteredImage]:
    """Read ``cameras.json`` back as registered images (poses and intrinsics, no depth)."""
    path = Path(path)
    content = read_json(path, "cameras file")
    if not isinstance(content, dict) or content.get("format") != FORMAT:
        raise UserError(f"{path}: not a cameras file (format is not '{FORMAT}')")
    if content.get("version") != VERSION:
        raise UserError(f"{path}: cameras file version {content.get('version')} (expected {VERSION})")
    images = []
    try:
        for rec in content["images"]:
            images.append(RegisteredImage(
                name=rec["name"], cam2world=np.array(rec["cam2world"], dtype=np.float64).reshape(4, 4),
                K=np.array(rec["K"], dtype=np.float64).reshape(3, 3), size=tuple(rec["size"]),
                K_orig=None if rec.get("K_orig") is None else np.array(rec["K_orig"], np.float64).reshape(3, 3),
                orig_size=None if rec.get("orig_size") is None else tuple(rec["orig_size"])))
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"{path}: malformed camera record ({type(exc).__name__}: {exc})") from None
    return images


def frustum_vertices(cam2world: np.ndarray, K: np.ndarray, size: tuple[int, int], depth: float) -> np.ndarray:
    """(5, 3) world points of a camera pyramid: the centre, then the image corners at ``depth``.

    Corners go top-left, top-right, bottom-right, bottom-left (the outer pixel edges, i.e. pixel
    centres -0.5 and W-0.5 / H-0.5). ``cam2world`` (4, 4), ``K`` (3, 3), ``size`` (W, H).
    """
    W, H = size
    corners = np.array([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [W - 0.5, H - 0.5, 1], [-0.5, H - 0.5, 1]])
    rays = corners @ np.linalg.inv(np.asarray(K, np.float64)).T
    cam = np.vstack([np.zeros(3), rays / rays[:, 2:] * depth])
    pose = np.asarray(cam2world, np.float64)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def default_frustum_depth(points: np.ndarray, fraction: float = 0.04) -> float:
    """A pyramid depth that reads well: ``fraction`` of the diagonal of the robust bounding box.

    ``points`` (N, 3): camera centres and/or scene points; the box spans their 2nd to 98th
    percentiles. Falls back to 0.1 for an empty or degenerate set.
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(1)]
    if len(points) < 2:
        return 0.1
    lo, hi = np.percentile(points, [2, 98], axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    return fraction * diagonal if diagonal > 0 else 0.1
