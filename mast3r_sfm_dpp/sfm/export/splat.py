"""``components/NNN/splat/``: a component ready for Gaussian splatting and NeRF trainers (``--export-splat``).

Layout (what 3DGS ``train.py -s``, gsplat's ``simple_trainer.py --data_dir`` and nerfstudio's ``ns-train
splatfacto --data`` read)::

    splat/images/NAME          the original photos (hard links where possible, else copies); undistorted copies
                               when the back end's cameras have distortion (COLMAP's SIMPLE_RADIAL), images
                               turned upright when the run applied their EXIF orientation
    splat/sparse/0/            binary COLMAP model with PINHOLE cameras at the resolution of images/
    splat/transforms.json      nerfstudio's format: per frame file_path, transform_matrix (camera-to-world,
                               OpenGL camera axes: x right, y up, z backwards), fl_x, fl_y, cx, cy, w, h
    splat/sparse_pc.ply        the sparse points in the frame of transforms.json (nerfstudio's seed points)

``transforms.json`` is what nerfstudio's own ``colmap_to_json`` writes for this model: the camera axes of our
OpenCV cam-to-world are flipped (y and z), and the world is turned z-up by its ``applied_transform``
(:data:`APPLIED_TRANSFORM`, recorded in the file) so that nerfstudio relates the frames to the COLMAP model.
The folder is built beside its final place and renamed into it, so an interrupted export leaves no half folder.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image as PILImage
from PIL import ImageOps

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import write_json
from mast3r_sfm_dpp.core.types import AlignedComponent
from mast3r_sfm_dpp.sfm.export.colmap_model import ColmapModel, write_model
from mast3r_sfm_dpp.sfm.export.ply import PointCloud, write_ply

log = logging.getLogger(__name__)

IMAGES = "images"
SPARSE = "sparse/0"
TRANSFORMS = "transforms.json"
POINTS = "sparse_pc.ply"
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")
EXIF_ORIENTATION = 0x0112

APPLIED_TRANSFORM = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]])
"""World transform nerfstudio's ``colmap_to_json`` applies (and records as ``applied_transform``): COLMAP's
y-down world to z-up, ``(x, y, z) -> (x, z, -y)``."""
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied on a cam-to-world pose: OpenCV camera axes (y down, z forward) to OpenGL (y up, z back)."""

Undistorter = Callable[[AlignedComponent, Path], "ColmapModel | None"]
"""Back-end hook: write undistorted images of a component into ``folder/images`` and return their PINHOLE
model, or ``None`` when the component's cameras have no distortion (the photos are then linked)."""


@dataclass(frozen=True)
class SplatSource:
    """Where the photos of a run are, for :func:`write_splat`."""

    images: Path
    """The input folder of the run."""
    exif: bool = False
    """The run applied the EXIF orientation of the photos (their pixels are then written upright)."""
    undistort: Undistorter | None = None
    """The back end's undistortion (:data:`Undistorter`), or None (cameras without distortion)."""


def check_splat_source(source: SplatSource, names: Iterable[str]) -> None:
    """Before any long work: every photo of ``names`` must be in ``source.images``.

    Raises:
        UserError: naming the folder and a missing photo.
    """
    folder = Path(source.images)
    if not folder.is_dir():
        raise UserError(f"{folder}: the input photos are not there, and --export-splat needs them; "
                        "rerun with the photos back in place (or without --export-splat)")
    missing = [n for n in names if not (folder / n).is_file()]
    if missing:
        raise UserError(f"{folder / missing[0]}: photo missing ({len(missing)} of the run's photos are), "
                        "and --export-splat needs them")


def write_splat(component: AlignedComponent, model: ColmapModel, folder: Path, source: SplatSource) -> Path:
    """Write ``folder`` (the module docstring's layout) for ``component``, whose COLMAP export is ``model``
    (PINHOLE cameras at the photos' resolution, :func:`~mast3r_sfm_dpp.sfm.export.colmap_model.component_to_model`).
    """
    folder = Path(folder)
    scratch = folder.with_name(f".{folder.name}.partial")
    _remove(scratch)
    scratch.mkdir(parents=True)
    undistorted = source.undistort(component, scratch) if source.undistort is not None else None
    if undistorted is not None:
        model = undistorted
        how = "undistorted by pycolmap"
    else:
        linked = sum(_place_image(Path(source.images) / im.name, scratch / IMAGES / im.name,
                                  (cam := model.cameras[im.camera_id]).width, cam.height, source.exif)
                     for im in model.images.values())
        how = f"{linked} hard link(s), {len(model.images) - linked} copies"
    bad = sorted({c.model for c in model.cameras.values()} - set(PINHOLE_MODELS))
    if bad:
        raise ValueError(f"splat export needs pinhole cameras, got {bad}")
    write_model(model, scratch / SPARSE, binary=True)
    write_json(scratch / TRANSFORMS, transforms_dict(model))
    write_ply(scratch / POINTS, nerfstudio_points(model), comment="sparse points in the frame of transforms.json")
    _remove(folder)
    os.replace(scratch, folder)
    log.info("%s: %d images (%s), PINHOLE model and transforms.json for splatting", folder, len(model.images), how)
    return folder


def transforms_dict(model: ColmapModel) -> dict:
    """nerfstudio's ``transforms.json`` of a PINHOLE ``model`` (frames in name order; intrinsics at the top when
    every camera has the same, else per frame)."""
    frames = []
    for im in sorted(model.images.values(), key=lambda i: i.name):
        cam = model.cameras[im.camera_id]
        frames.append({"file_path": f"{IMAGES}/{im.name}", **_intrinsics(cam),
                       "transform_matrix": nerfstudio_pose(im.cam2world).tolist(), "colmap_im_id": im.image_id})
    out: dict = {"camera_model": "PINHOLE"}
    shared = {json.dumps(_intrinsics(model.cameras[im.camera_id])) for im in model.images.values()}
    if len(shared) == 1:
        out.update(json.loads(shared.pop()))
        intrinsic_keys = set(out) - {"camera_model"}
        frames = [{k: v for k, v in f.items() if k not in intrinsic_keys} for f in frames]
    out["frames"] = frames
    out["applied_transform"] = APPLIED_TRANSFORM.tolist()
    out["ply_file_path"] = POINTS
    return out


def nerfstudio_pose(cam2world: np.ndarray) -> np.ndarray:
    """(4, 4) nerfstudio ``transform_matrix`` of an OpenCV cam-to-world pose: ``A @ cam2world @ diag(1,-1,-1,1)``
    with ``A`` = :data:`APPLIED_TRANSFORM` (as nerfstudio's ``colmap_to_json``)."""
    world = np.vstack([APPLIED_TRANSFORM, [0, 0, 0, 1]])
    return world @ np.asarray(cam2world, np.float64) @ OPENCV_TO_OPENGL


def nerfstudio_points(model: ColmapModel) -> PointCloud:
    """The model's 3D points in the world frame of :func:`nerfstudio_pose`."""
    points = list(model.points3D.values())
    xyz = np.array([p.xyz for p in points], np.float64).reshape(-1, 3)
    rgb = np.array([p.rgb for p in points], np.uint8).reshape(-1, 3)
    return PointCloud((xyz @ APPLIED_TRANSFORM[:, :3].T).astype(np.float32), rgb)


def _intrinsics(cam) -> dict:
    """nerfstudio's intrinsics keys of a PINHOLE / SIMPLE_PINHOLE COLMAP camera (COLMAP's corner-origin cx, cy)."""
    p = [float(v) for v in cam.params]
    fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if cam.model == "SIMPLE_PINHOLE" else p[:4]
    return {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": int(cam.width), "h": int(cam.height)}


def _place_image(src: Path, dst: Path, width: int, height: int, exif: bool) -> bool:
    """Put the photo ``src`` at ``dst``: a hard link (True) or a copy (False); an upright copy when ``exif`` and
    the photo has an EXIF rotation. Its pixel size must be ``width`` x ``height`` (the camera's).

    Raises:
        UserError: the photo cannot be read or its size is not the camera's (it changed since the run).
    """
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        with PILImage.open(src) as image:
            turned = exif and image.getexif().get(EXIF_ORIENTATION, 1) != 1
            if turned:
                upright = ImageOps.exif_transpose(image)
                size = upright.size
            else:
                size = image.size
            if size != (width, height):
                raise UserError(f"{src}: {size[0]}x{size[1]} pixels, but its camera is {width}x{height}; "
                                "the photo changed since the run (rerun it)")
            if turned:
                upright.save(dst, format=image.format)
                return False
    except OSError as exc:
        raise UserError(f"{src}: cannot read the photo ({exc})") from None
    try:
        os.link(src, dst)
        return True
    except OSError:
        shutil.copyfile(src, dst)
        return False


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()
