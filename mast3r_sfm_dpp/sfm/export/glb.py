"""GLB scene of a component (trimesh): the coloured point cloud and one line pyramid per camera.

glTF is y-up: the scene is turned 180 degrees about the x axis (OpenCV world y-down, z-forward ->
y-up, z-backward), so a reconstruction whose root camera was upright opens upright. Nothing else
changes (same origin and scale as the PLY files).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.types import RegisteredImage
from mast3r_sfm_dpp.sfm.export.cameras import (
    FRUSTUM_EDGES,
    default_frustum_depth,
    frustum_vertices,
)
from mast3r_sfm_dpp.sfm.export.ply import PointCloud

OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0, 1.0])
"""(4, 4) world transform applied to the whole scene."""

FRUSTUM_RGBA = (255, 64, 0, 255)
"""Colour of the camera pyramids."""


def glb_bytes(cloud: PointCloud, images: list[RegisteredImage], frustum_depth: float | None = None) -> bytes:
    """The GLB file: node ``points`` and one node per camera named after its image.

    ``frustum_depth`` defaults to :func:`default_frustum_depth` of the camera centres and points.
    """
    import trimesh

    centres = np.array([im.center for im in images]).reshape(-1, 3)
    if frustum_depth is None:
        frustum_depth = default_frustum_depth(np.vstack([centres, cloud.xyz]))
    scene = trimesh.Scene()
    if len(cloud):
        rgba = np.hstack([cloud.rgb, np.full((len(cloud), 1), 255, np.uint8)])
        scene.add_geometry(trimesh.PointCloud(cloud.xyz, colors=rgba), geom_name="points")
    for image in images:
        vertices = frustum_vertices(image.cam2world, image.K, image.size, frustum_depth)
        path = trimesh.load_path(vertices[np.array(FRUSTUM_EDGES)])
        path.colors = np.tile(FRUSTUM_RGBA, (len(path.entities), 1))
        scene.add_geometry(path, geom_name=image.name)
    scene.apply_transform(OPENCV_TO_GLTF)
    return scene.export(file_type="glb")


def write_glb(path: Path, cloud: PointCloud, images: list[RegisteredImage],
              frustum_depth: float | None = None) -> Path:
    """Write the GLB scene atomically (see :func:`glb_bytes`)."""
    path = Path(path)
    data = glb_bytes(cloud, images, frustum_depth)
    atomic_write_bytes(path, lambda f: f.write(data))
    return path
