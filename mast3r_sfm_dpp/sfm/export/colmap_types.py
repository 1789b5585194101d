"""COLMAP sparse models in memory: cameras, registered images, 3D points and the camera model table.

Conventions of COLMAP's files (not ours, see :mod:`mast3r_sfm_dpp.core.types`):

* ``qvec`` is a unit quaternion ``(w, x, y, z)`` and ``(qvec, tvec)`` is the **world-to-camera** pose
  (``X_cam = R(qvec) @ X_world + tvec``), camera frame as OpenCV.
* Pixel coordinates have their origin at the **corner** of the first pixel: our pixel-centre coordinates
  are ``+0.5`` in COLMAP files (principal points and keypoints alike).
* A 2D point without 3D point has ``point3D_id == -1`` (text) / ``2**64 - 1`` (binary, the same bits).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mast3r_sfm_dpp.core.geometry import pose_inverse, qvec_to_rotmat

# model name -> (COLMAP model id, number of parameters), as in COLMAP's src/colmap/sensor/models.h
CAMERA_MODELS: dict[str, tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5),
    "OPENCV": (4, 8), "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5),
    "SIMPLE_RADIAL_FISHEYE": (8, 4), "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12),
    "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16), "SIMPLE_DIVISION": (12, 4), "DIVISION": (13, 5),
    "SIMPLE_FISHEYE": (14, 3), "FISHEYE": (15, 4), "EUCM": (16, 6), "EQUIRECTANGULAR": (17, 2),
}
_MODEL_BY_ID = {mid: name for name, (mid, _) in CAMERA_MODELS.items()}
FILES = ("cameras", "images", "points3D")


@dataclass
class Camera:
    """One COLMAP camera."""

    camera_id: int
    model: str
    """COLMAP model name, a key of :data:`CAMERA_MODELS` (e.g. ``'PINHOLE'``: fx, fy, cx, cy)."""
    width: int
    height: int
    params: np.ndarray
    """(P,) float64 model parameters, corner-origin pixel convention."""


@dataclass
class Image:
    """One registered COLMAP image."""

    image_id: int
    qvec: np.ndarray
    """(4,) float64 unit quaternion (w, x, y, z) of the world-to-camera rotation."""
    tvec: np.ndarray
    """(3,) float64 world-to-camera translation."""
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(N, 2) float64 keypoints, corner-origin pixels."""
    point3D_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(N,) int64 id of each keypoint's 3D point, -1 for none."""

    @property
    def world2cam(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix."""
        T = np.eye(4)
        T[:3, :3] = qvec_to_rotmat(self.qvec)
        T[:3, 3] = self.tvec
        return T

    @property
    def cam2world(self) -> np.ndarray:
        """(4, 4) camera-to-world matrix (our convention)."""
        return pose_inverse(self.world2cam)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.cam2world[:3, 3]


@dataclass
class Point3D:
    """One COLMAP 3D point and its track."""

    point3D_id: int
    xyz: np.ndarray
    """(3,) float64 world coordinates."""
    rgb: np.ndarray
    """(3,) uint8 colour."""
    error: float
    """Mean reprojection error in pixels."""
    image_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(L,) int64 image id of each track element."""
    point2D_idxs: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """(L,) int64 index of the keypoint in that image's ``xys``."""


@dataclass
class ColmapModel:
    """A COLMAP sparse model, keyed by id."""

    cameras: dict[int, Camera] = field(default_factory=dict)
    images: dict[int, Image] = field(default_factory=dict)
    points3D: dict[int, Point3D] = field(default_factory=dict)

    def image_by_name(self) -> dict[str, Image]:
        return {im.name: im for im in self.images.values()}


def pinhole_matrix(camera: Camera) -> np.ndarray:
    """(3, 3) K of a SIMPLE_PINHOLE/PINHOLE camera in COLMAP's corner-origin convention."""
    p = camera.params
    if camera.model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif camera.model == "PINHOLE":
        fx, fy, cx, cy = p
    else:
        raise ValueError(f"camera {camera.camera_id}: model {camera.model} is not a pinhole model")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def model_name(model_id: int) -> str:
    """The COLMAP model name of a model id (ValueError if unknown)."""
    if model_id not in _MODEL_BY_ID:
        raise ValueError(f"unknown camera model id {model_id}")
    return _MODEL_BY_ID[model_id]


def num_params(model: str) -> int:
    """Number of parameters of a COLMAP model name (ValueError if unknown)."""
    if model not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model {model!r}")
    return CAMERA_MODELS[model][1]


def check_params(cam: Camera) -> None:
    """ValueError unless ``cam`` has as many parameters as its model takes."""
    if len(cam.params) != num_params(cam.model):
        raise ValueError(f"camera {cam.camera_id}: {cam.model} takes {num_params(cam.model)} parameters, "
                         f"got {len(cam.params)}")
