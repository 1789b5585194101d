"""COLMAP sparse models (``cameras``, ``images``, ``points3D``): read and write, text and binary.

One file format in one module (about 500 lines): the readers and writers of both encodings sit side by side so
that they stay exact inverses of each other (the tests round-trip every field).

Own implementation of the formats documented by COLMAP ("Output format" of its manual); pycolmap is not
needed. Conventions of the files (not ours, see :mod:`mast3r_sfm_dpp.core.types`):

* ``qvec`` is a unit quaternion ``(w, x, y, z)`` and ``(qvec, tvec)`` is the **world-to-camera** pose
  (``X_cam = R(qvec) @ X_world + tvec``), camera frame as OpenCV.
* Pixel coordinates have their origin at the **corner** of the first pixel: our pixel-centre coordinates
  are ``+0.5`` in COLMAP files (principal points and keypoints alike).
* A 2D point without 3D point has ``point3D_id == -1`` (text) / ``2**64 - 1`` (binary, the same bits).

Binary layout (little-endian): ``cameras.bin`` = u64 count, then per camera u32 id, i32 model id,
u64 width, u64 height, f64 params; ``images.bin`` = u64 count, then per image u32 id, f64 qvec[4],
f64 tvec[3], u32 camera id, NUL-terminated name, u64 number of 2D points, per point f64 x, f64 y,
i64 point3D id; ``points3D.bin`` = u64 count, then per point u64 id, f64 xyz[3], u8 rgb[3], f64 error,
u64 track length, per element u32 image id, u32 point2D index. Extra files written by newer COLMAP
versions (``rigs``, ``frames``) are ignored on reading.
"""
from __future__ import annotations

import io
import logging
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core import geometry
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.geometry import pose_inverse, qvec_to_rotmat, rotmat_to_qvec
from mast3r_sfm_dpp.core.types import AlignedComponent

log = logging.getLogger(__name__)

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
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])


# ---------------------------------------------------------------------------------------------- model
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


# ---------------------------------------------------------------------------------------------- geometry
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


def project(model: ColmapModel, image: Image, xyz: np.ndarray) -> np.ndarray:
    """(N, 2) corner-origin pixels of world points ``xyz`` (N, 3) in a pinhole ``image``."""
    _, u, v = geometry.project(image.cam2world, pinhole_matrix(model.cameras[image.camera_id]), xyz)
    return np.stack([u, v], 1)


# ---------------------------------------------------------------------------------------------- reading
def detect_format(folder: str | Path) -> str | None:
    """``'bin'`` or ``'txt'`` if ``folder`` holds a complete model (binary preferred, as COLMAP does)."""
    folder = Path(folder)
    for ext in ("bin", "txt"):
        if all((folder / f"{name}.{ext}").is_file() for name in FILES):
            return ext
    return None


def read_model(folder: str | Path) -> ColmapModel:
    """Read the COLMAP model in ``folder`` (binary if ``cameras.bin`` etc. exist, else text)."""
    folder = Path(folder)
    ext = detect_format(folder)
    if ext is None:
        raise UserError(f"{folder}: no COLMAP model here (need cameras, images and points3D as .bin or .txt)")
    readers = {"bin": (_read_cameras_bin, _read_images_bin, _read_points_bin),
               "txt": (_read_cameras_txt, _read_images_txt, _read_points_txt)}[ext]
    parts = []
    for name, reader in zip(FILES, readers):
        path = folder / f"{name}.{ext}"
        try:
            parts.append(reader(path.read_bytes()))
        except (struct.error, ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
            raise UserError(f"{path}: not a readable COLMAP {name} file ({type(exc).__name__}: {exc})") from None
    return ColmapModel(*parts)


class _Reader:
    """Sequential little-endian reader over bytes."""

    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def take(self, fmt: str) -> tuple:
        values = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += struct.calcsize("<" + fmt)
        return values

    def array(self, dtype: np.dtype, count: int) -> np.ndarray:
        out = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.pos)
        self.pos += dtype.itemsize * count
        return out

    def cstring(self) -> str:
        end = self.data.index(b"\0", self.pos)
        text = self.data[self.pos:end].decode("utf-8")
        self.pos = end + 1
        return text

    def check_end(self) -> None:
        if self.pos != len(self.data):
            raise ValueError(f"{len(self.data) - self.pos} trailing bytes")


def _model_name(model_id: int) -> str:
    if model_id not in _MODEL_BY_ID:
        raise ValueError(f"unknown camera model id {model_id}")
    return _MODEL_BY_ID[model_id]


def _num_params(model: str) -> int:
    if model not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model {model!r}")
    return CAMERA_MODELS[model][1]


def _read_cameras_bin(data: bytes) -> dict[int, Camera]:
    r, cameras = _Reader(data), {}
    for _ in range(r.take("Q")[0]):
        cam_id, model_id, width, height = r.take("IiQQ")
        model = _model_name(model_id)
        params = np.array(r.take("d" * _num_params(model)))
        cameras[cam_id] = Camera(cam_id, model, width, height, params)
    r.check_end()
    return cameras


def _read_images_bin(data: bytes) -> dict[int, Image]:
    r, images = _Reader(data), {}
    for _ in range(r.take("Q")[0]):
        image_id, *pose, camera_id = r.take("I7dI")
        name = r.cstring()
        pts = r.array(_POINT2D, r.take("Q")[0])
        images[image_id] = Image(image_id, np.array(pose[:4]), np.array(pose[4:]), camera_id, name,
                                 np.stack([pts["x"], pts["y"]], -1), pts["id"].astype(np.int64))
    r.check_end()
    return images


def _read_points_bin(data: bytes) -> dict[int, Point3D]:
    r, points = _Reader(data), {}
    for _ in range(r.take("Q")[0]):
        pid, x, y, z, cr, cg, cb, error, length = r.take("Q3d3BdQ")
        track = r.array(_TRACK, length)
        points[pid] = Point3D(pid, np.array([x, y, z]), np.array([cr, cg, cb], np.uint8), error,
                              track["image_id"].astype(np.int64), track["point2D_idx"].astype(np.int64))
    r.check_end()
    return points


def _data_lines(data: bytes) -> Iterable[str]:
    for line in data.decode("utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            yield line.strip()


def _read_cameras_txt(data: bytes) -> dict[int, Camera]:
    cameras = {}
    for line in _data_lines(data):
        cam_id, model, width, height, *params = line.split()
        if len(params) != _num_params(model):
            raise ValueError(f"camera {cam_id}: {model} takes {_num_params(model)} parameters, got {len(params)}")
        cameras[int(cam_id)] = Camera(int(cam_id), model, int(width), int(height), np.array(params, np.float64))
    return cameras


def _read_images_txt(data: bytes) -> dict[int, Image]:
    # Two lines per image; the points line may be empty, so blank lines are significant here.
    lines = [ln for ln in data.decode("utf-8").splitlines() if not ln.lstrip().startswith("#")]
    while lines and not lines[-1].strip():
        lines.pop()
    images = {}
    for head, pts in zip(lines[0::2], lines[1::2] + [""] * (len(lines) % 2)):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id, name = head.strip().split(maxsplit=9)
        values = pts.split()
        if len(values) % 3:
            raise ValueError(f"image {image_id}: POINTS2D must be triples (X, Y, POINT3D_ID)")
        triples = np.array(values, dtype=np.float64).reshape(-1, 3)
        images[int(image_id)] = Image(
            int(image_id), np.array([qw, qx, qy, qz], np.float64), np.array([tx, ty, tz], np.float64),
            int(camera_id), name, triples[:, :2].copy(), np.array(values[2::3], dtype=np.int64))
    return images


def _read_points_txt(data: bytes) -> dict[int, Point3D]:
    points = {}
    for line in _data_lines(data):
        v = line.split()
        pid, track = int(v[0]), np.array(v[8:], dtype=np.int64)
        if len(track) % 2:
            raise ValueError(f"point {pid}: TRACK must be pairs (IMAGE_ID, POINT2D_IDX)")
        points[pid] = Point3D(pid, np.array(v[1:4], np.float64), np.array(v[4:7], dtype=np.uint8), float(v[7]),
                              track[0::2].copy(), track[1::2].copy())
    return points


# ---------------------------------------------------------------------------------------------- writing
def write_model(model: ColmapModel, folder: str | Path, binary: bool = True) -> None:
    """Write ``model`` into ``folder`` (created) as ``.bin`` or ``.txt`` files, each atomically."""
    folder = Path(folder)
    for im in model.images.values():
        if "\n" in im.name or "\r" in im.name or "\0" in im.name:
            raise UserError(f"{folder}: image name {im.name!r} cannot be stored in a COLMAP model")
        if not binary and any(c.isspace() for c in im.name):
            log.warning("%s: image name %r has white space; COLMAP's text reader cuts it there (ours does not, "
                        "and the binary model is unaffected)", folder, im.name)
    if binary:
        writers = {"cameras": _cameras_bin, "images": _images_bin, "points3D": _points_bin}
    else:
        writers = {"cameras": _cameras_txt, "images": _images_txt, "points3D": _points_txt}
    ext = "bin" if binary else "txt"
    for name in FILES:
        payload = writers[name](model)
        atomic_write_bytes(folder / f"{name}.{ext}", lambda f, b=payload: f.write(b))


def _check_params(cam: Camera) -> None:
    if len(cam.params) != _num_params(cam.model):
        raise ValueError(f"camera {cam.camera_id}: {cam.model} takes {_num_params(cam.model)} parameters, "
                         f"got {len(cam.params)}")


def _cameras_bin(model: ColmapModel) -> bytes:
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(model.cameras)))
    for cam in model.cameras.values():
        _check_params(cam)
        out.write(struct.pack("<IiQQ", cam.camera_id, CAMERA_MODELS[cam.model][0], cam.width, cam.height))
        out.write(np.asarray(cam.params, "<f8").tobytes())
    return out.getvalue()


def _images_bin(model: ColmapModel) -> bytes:
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(model.images)))
    for im in model.images.values():
        out.write(struct.pack("<I7dI", im.image_id, *map(float, im.qvec), *map(float, im.tvec), im.camera_id))
        out.write(im.name.encode("utf-8") + b"\0")
        pts = np.empty(len(im.xys), _POINT2D)
        pts["x"], pts["y"], pts["id"] = im.xys[:, 0], im.xys[:, 1], im.point3D_ids
        out.write(struct.pack("<Q", len(pts)))
        out.write(pts.tobytes())
    return out.getvalue()


def _points_bin(model: ColmapModel) -> bytes:
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(model.points3D)))
    for p in model.points3D.values():
        out.write(struct.pack("<Q3d3BdQ", p.point3D_id, *map(float, p.xyz), *map(int, p.rgb), float(p.error),
                              len(p.image_ids)))
        track = np.empty(len(p.image_ids), _TRACK)
        track["image_id"], track["point2D_idx"] = p.image_ids, p.point2D_idxs
        out.write(track.tobytes())
    return out.getvalue()


def _fmt(values: Iterable[float]) -> str:
    # repr-precision floats: the text model round-trips the binary one exactly
    return " ".join(repr(float(v)) for v in values)


def _cameras_txt(model: ColmapModel) -> bytes:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(model.cameras)}"]
    for cam in model.cameras.values():
        _check_params(cam)
        lines.append(f"{cam.camera_id} {cam.model} {cam.width} {cam.height} {_fmt(cam.params)}")
    return ("\n".join(lines) + "\n").encode("utf-8")


def _images_txt(model: ColmapModel) -> bytes:
    n_obs = sum(int((im.point3D_ids >= 0).sum()) for im in model.images.values())
    mean_obs = n_obs / len(model.images) if model.images else 0.0
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(model.images)}, mean observations per image: {mean_obs}"]
    for im in model.images.values():
        lines.append(f"{im.image_id} {_fmt(im.qvec)} {_fmt(im.tvec)} {im.camera_id} {im.name}")
        lines.append(" ".join(f"{float(x)!r} {float(y)!r} {int(pid)}" for (x, y), pid in zip(im.xys, im.point3D_ids)))
    return ("\n".join(lines) + "\n").encode("utf-8")


def _points_txt(model: ColmapModel) -> bytes:
    lengths = [len(p.image_ids) for p in model.points3D.values()]
    mean_track = float(np.mean(lengths)) if lengths else 0.0
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(model.points3D)}, mean track length: {mean_track}"]
    for p in model.points3D.values():
        track = " ".join(f"{int(i)} {int(j)}" for i, j in zip(p.image_ids, p.point2D_idxs))
        r, g, b = (int(c) for c in p.rgb)
        lines.append(f"{p.point3D_id} {_fmt(p.xyz)} {r} {g} {b} {float(p.error)!r} {track}".rstrip())
    return ("\n".join(lines) + "\n").encode("utf-8")


# ---------------------------------------------------------------------------------------------- exporter
def network_to_original(image_K: np.ndarray, image_K_orig: np.ndarray | None) -> np.ndarray:
    """(3, 3) map of network pixel-centre coordinates to original pixel-centre coordinates.

    ``K_orig @ inv(K)``: with the resize-and-crop preprocessing this is exactly
    ``u1 = (u + ox + 0.5) / sx - 0.5`` per axis (identity when ``K_orig`` is unknown).
    """
    if image_K_orig is None:
        return np.eye(3)
    return np.asarray(image_K_orig, np.float64) @ np.linalg.inv(np.asarray(image_K, np.float64))


def component_to_model(component: AlignedComponent) -> ColmapModel:
    """COLMAP model of an aligned component: one PINHOLE camera per image at original resolution.

    Image ``i`` of the component gets image and camera id ``i + 1``; sparse point ``p`` gets point id
    ``p + 1`` (points without observations are left out). Keypoints are the points' observations mapped
    from network to original resolution (:func:`network_to_original`) plus 0.5 (corner origin); a point's
    ``error`` is its mean reprojection error in original pixels. Images without ``K_orig`` are written at
    network resolution.
    """
    model = ColmapModel()
    to_orig = []  # per image, (3, 3) network -> original pixel-centre map
    for i, im in enumerate(component.images):
        K = np.asarray(im.K if im.K_orig is None else im.K_orig, np.float64)
        width, height = im.size if im.K_orig is None or im.orig_size is None else im.orig_size
        model.cameras[i + 1] = Camera(i + 1, "PINHOLE", int(width), int(height),
                                      np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5]))
        w2c = pose_inverse(np.asarray(im.cam2world, np.float64))
        model.images[i + 1] = Image(i + 1, rotmat_to_qvec(w2c[:3, :3]), w2c[:3, 3].copy(), i + 1, im.name)
        to_orig.append(network_to_original(im.K, im.K_orig))

    sparse = component.sparse
    # flat observation table: point index, image index, network (x, y); in point order
    flat = [(p, i, x, y) for p, obs in enumerate(sparse.observations) for i, x, y in obs]
    obs = np.array(flat, np.float64).reshape(-1, 4)
    point_idx, image_idx = obs[:, 0].astype(np.int64), obs[:, 1].astype(np.int64)
    if len(obs) and (image_idx.min() < 0 or image_idx.max() >= len(component.images)):
        raise ValueError(f"observations refer to image {image_idx.max()} of a {len(component.images)}-image component")
    uv = np.zeros((len(obs), 2))
    kp_index = np.zeros(len(obs), np.int64)
    residual = np.zeros(len(obs))
    xyz = np.asarray(sparse.xyz, np.float64).reshape(-1, 3)
    for i, image in enumerate(model.images.values()):
        sel = np.flatnonzero(image_idx == i)
        uv[sel] = geometry.apply_homography(to_orig[i], obs[sel, 2:]) + 0.5
        kp_index[sel] = np.arange(len(sel))
        image.xys = uv[sel].copy()
        image.point3D_ids = point_idx[sel] + 1
        residual[sel] = np.linalg.norm(project(model, image, xyz[point_idx[sel]]) - uv[sel], axis=1)
    counts = np.bincount(point_idx, minlength=len(xyz))
    error = np.bincount(point_idx, weights=residual, minlength=len(xyz)) / np.maximum(counts, 1)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for p in np.flatnonzero(counts):
        track = slice(starts[p], starts[p + 1])
        model.points3D[p + 1] = Point3D(int(p) + 1, xyz[p].copy(), np.asarray(sparse.rgb[p], np.uint8),
                                        float(error[p]), image_idx[track] + 1, kp_index[track])
    if (counts == 0).any():
        log.debug("%d sparse points without observations left out of the COLMAP model", int((counts == 0).sum()))
    return model


def write_reconstruction(component: AlignedComponent, folder: str | Path, binary: bool = True) -> ColmapModel:
    """Export ``component`` as a COLMAP model into ``folder`` (see :func:`component_to_model`)."""
    model = component_to_model(component)
    write_model(model, folder, binary=binary)
    log.info("COLMAP model (%s): %d images, %d points -> %s", "binary" if binary else "text",
             len(model.images), len(model.points3D), folder)
    return model

