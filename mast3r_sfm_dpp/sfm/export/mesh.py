"""A fused surface mesh as files: binary PLY in the component frame and GLB turned y-up (``mesh.ply``, ``mesh.glb``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.sfm.dense.tsdf import Mesh
from mast3r_sfm_dpp.sfm.export.glb import OPENCV_TO_GLTF


def _trimesh(mesh: Mesh):
    import trimesh

    colours = None if mesh.colors is None else np.hstack([mesh.colors, np.full((len(mesh.colors), 1), 255, np.uint8)])
    return trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False)


def write_mesh(mesh: Mesh, ply_path: Path | None = None, glb_path: Path | None = None) -> None:
    """Write ``mesh`` as binary PLY (component frame) and/or GLB (turned y-up like ``scene.glb``), atomically."""
    if ply_path is not None:
        data = _trimesh(mesh).export(file_type="ply", encoding="binary")
        atomic_write_bytes(Path(ply_path), lambda f: f.write(data))
    if glb_path is not None:
        import trimesh

        scene = trimesh.Scene()
        scene.add_geometry(_trimesh(mesh), geom_name="mesh")
        scene.apply_transform(OPENCV_TO_GLTF)
        data = scene.export(file_type="glb")
        atomic_write_bytes(Path(glb_path), lambda f: f.write(data))
