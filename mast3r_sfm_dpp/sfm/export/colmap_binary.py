"""COLMAP's binary model files (``cameras.bin``, ``images.bin``, ``points3D.bin``): read and write.

The reader and writer of each file sit side by side so that they stay exact inverses (the tests round-trip
every field). Layout (little-endian): ``cameras.bin`` = u64 count, then per camera u32 id, i32 model id,
u64 width, u64 height, f64 params; ``images.bin`` = u64 count, then per image u32 id, f64 qvec[4],
f64 tvec[3], u32 camera id, NUL-terminated name, u64 number of 2D points, per point f64 x, f64 y,
i64 point3D id; ``points3D.bin`` = u64 count, then per point u64 id, f64 xyz[3], u8 rgb[3], f64 error,
u64 track length, per element u32 image id, u32 point2D index.
"""
from __future__ import annotations

import io
import struct

import numpy as np

from mast3r_sfm_dpp.sfm.export.colmap_types import (
    CAMERA_MODELS,
    Camera,
    ColmapModel,
    Image,
    Point3D,
    check_params,
    model_name,
    num_params,
)

_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
_TRACK = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])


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


def _read_cameras_bin(data: bytes) -> dict[int, Camera]:
    r, cameras = _Reader(data), {}
    for _ in range(r.take("Q")[0]):
        cam_id, model_id, width, height = r.take("IiQQ")
        model = model_name(model_id)
        params = np.array(r.take("d" * num_params(model)))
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


def _cameras_bin(model: ColmapModel) -> bytes:
    out = io.BytesIO()
    out.write(struct.pack("<Q", len(model.cameras)))
    for cam in model.cameras.values():
        check_params(cam)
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


READERS = {"cameras": _read_cameras_bin, "images": _read_images_bin, "points3D": _read_points_bin}
"""File name -> reader of its bytes."""
WRITERS = {"cameras": _cameras_bin, "images": _images_bin, "points3D": _points_bin}
"""File name -> writer of its bytes."""
