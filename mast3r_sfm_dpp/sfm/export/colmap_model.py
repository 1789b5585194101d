"""COLMAP sparse models (``cameras``, ``images``, ``points3D``): read and write a folder, text or binary, and
the exporter of an aligned component.

Own implementation of the formats documented by COLMAP ("Output format" of its manual); pycolmap is not
needed. The records and the files' conventions are in :mod:`~mast3r_sfm_dpp.sfm.export.colmap_types`, the two
encodings in :mod:`~mast3r_sfm_dpp.sfm.export.colmap_binary` and :mod:`~mast3r_sfm_dpp.sfm.export.colmap_text`.
Extra files written by newer COLMAP versions (``rigs``, ``frames``) are ignored on reading.
"""
from __future__ import annotations

import logging
import struct
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core import geometry
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.geometry import pose_inverse, rotmat_to_qvec
from mast3r_sfm_dpp.core.types import AlignedComponent
from mast3r_sfm_dpp.sfm.export import colmap_binary, colmap_text
from mast3r_sfm_dpp.sfm.export.colmap_types import (
    FILES,
    Camera,
    ColmapModel,
    Image,
    Point3D,
    pinhole_matrix,
)

log = logging.getLogger(__name__)


def project(model: ColmapModel, image: Image, xyz: np.ndarray) -> np.ndarray:
    """(N, 2) corner-origin pixels of world points ``xyz`` (N, 3) in a pinhole ``image``."""
    _, u, v = geometry.project(image.cam2world, pinhole_matrix(model.cameras[image.camera_id]), xyz)
    return np.stack([u, v], 1)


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
    readers = {"bin": colmap_binary.READERS, "txt": colmap_text.READERS}[ext]
    parts = []
    for name in FILES:
        path = folder / f"{name}.{ext}"
        try:
            parts.append(readers[name](path.read_bytes()))
        except (struct.error, ValueError, IndexError, KeyError, UnicodeDecodeError) as exc:
            raise UserError(f"{path}: not a readable COLMAP {name} file ({type(exc).__name__}: {exc})") from None
    return ColmapModel(*parts)


def write_model(model: ColmapModel, folder: str | Path, binary: bool = True) -> None:
    """Write ``model`` into ``folder`` (created) as ``.bin`` or ``.txt`` files, each atomically."""
    folder = Path(folder)
    for im in model.images.values():
        if "\n" in im.name or "\r" in im.name or "\0" in im.name:
            raise UserError(f"{folder}: image name {im.name!r} cannot be stored in a COLMAP model")
        if not binary and any(c.isspace() for c in im.name):
            log.warning("%s: image name %r has white space; COLMAP's text reader cuts it there (ours does not, "
                        "and the binary model is unaffected)", folder, im.name)
    writers = colmap_binary.WRITERS if binary else colmap_text.WRITERS
    ext = "bin" if binary else "txt"
    for name in FILES:
        payload = writers[name](model)
        atomic_write_bytes(folder / f"{name}.{ext}", lambda f, b=payload: f.write(b))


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

