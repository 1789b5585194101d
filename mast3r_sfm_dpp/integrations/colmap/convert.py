"""pycolmap reconstructions as the pipeline's result types (:mod:`mast3r_sfm_dpp.core.types`)."""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mast3r_sfm_dpp.core.types import (
    AlignedComponent,
    Reconstruction,
    RegisteredImage,
    SparsePoints,
)

SPARSE = "sparse"


def model_to_component(model, edges: list[tuple[str, str]] = (), folder: str = "") -> AlignedComponent:
    """A pycolmap reconstruction as an :class:`AlignedComponent` (images in name order).

    Poses become cam-to-world, K the camera's calibration matrix in the pixel-centre convention
    (COLMAP's distortion parameters are dropped), keypoint observations move by -0.5. ``edges``:
    kept pairs; those with both images in the model are recorded. ``folder`` names the COLMAP model.
    """
    ids = sorted(model.reg_image_ids(), key=lambda i: model.images[i].name)
    index = {image_id: k for k, image_id in enumerate(ids)}
    images = []
    for image_id in ids:
        im = model.images[image_id]
        cam = model.cameras[im.camera_id]
        w2c = np.eye(4)
        w2c[:3] = im.cam_from_world().matrix()
        K = np.array(cam.calibration_matrix(), np.float64)
        K[:2, 2] -= 0.5
        size = (int(cam.width), int(cam.height))
        images.append(RegisteredImage(im.name, np.linalg.inv(w2c), K, size, K_orig=K.copy(), orig_size=size))
    xyz, rgb, observations = [], [], []
    for point in model.points3D.values():
        xyz.append(point.xyz)
        rgb.append(point.color)
        obs = []
        for el in point.track.elements:
            x, y = model.images[el.image_id].points2D[el.point2D_idx].xy
            obs.append((index[el.image_id], float(x) - 0.5, float(y) - 0.5))
        observations.append(obs)
    sparse = SparsePoints(np.array(xyz, np.float32).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3),
                          observations)
    names = {im.name for im in images}
    stats = {"colmap_model": folder, "num_points3D": int(model.num_points3D()),
             "mean_reprojection_error": float(model.compute_mean_reprojection_error()),
             "mean_track_length": float(model.compute_mean_track_length()),
             "camera_models": sorted({str(cam.model.name) for cam in model.cameras.values()})}
    return AlignedComponent(images, sparse, [e for e in edges if e[0] in names and e[1] in names], stats)


def models_to_reconstruction(models: list, names: Iterable[str], edges: list[tuple[str, str]] = (),
                             isolated: dict[str, str] | None = None, sparse_folder: str = SPARSE) -> Reconstruction:
    """The mapped models as a :class:`Reconstruction`; images of ``names`` in no model are unregistered
    (with the reason of ``isolated`` when the filtered graph left them alone)."""
    components = [model_to_component(m, edges, f"{sparse_folder}/{k}") for k, m in enumerate(models)]
    registered = {n for c in components for n in c.names}
    isolated = isolated or {}
    unregistered = {n: isolated.get(n, "not registered by the COLMAP mapper") for n in names if n not in registered}
    return Reconstruction(components, unregistered)

