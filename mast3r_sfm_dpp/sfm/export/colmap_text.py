"""COLMAP's text model files (``cameras.txt``, ``images.txt``, ``points3D.txt``): read and write.

The reader and writer of each file sit side by side so that they stay exact inverses; floats are written
at repr precision, so the text model round-trips the binary one exactly.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mast3r_sfm_dpp.sfm.export.colmap_types import Camera, ColmapModel, Image, Point3D, check_params, num_params


def _data_lines(data: bytes) -> Iterable[str]:
    for line in data.decode("utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            yield line.strip()


def _read_cameras_txt(data: bytes) -> dict[int, Camera]:
    cameras = {}
    for line in _data_lines(data):
        cam_id, model, width, height, *params = line.split()
        if len(params) != num_params(model):
            raise ValueError(f"camera {cam_id}: {model} takes {num_params(model)} parameters, got {len(params)}")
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


def _fmt(values: Iterable[float]) -> str:
    # repr-precision floats: the text model round-trips the binary one exactly
    return " ".join(repr(float(v)) for v in values)


def _cameras_txt(model: ColmapModel) -> bytes:
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(model.cameras)}"]
    for cam in model.cameras.values():
        check_params(cam)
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


READERS = {"cameras": _read_cameras_txt, "images": _read_images_txt, "points3D": _read_points_txt}
"""File name -> reader of its bytes."""
WRITERS = {"cameras": _cameras_txt, "images": _images_txt, "points3D": _points_txt}
"""File name -> writer of its bytes."""
