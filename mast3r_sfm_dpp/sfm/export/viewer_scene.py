"""What the viewer page shows, loaded from a run output folder or a COLMAP model (:class:`ViewerScene`)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.jsonsafe import read_json
from mast3r_sfm_dpp.core.types import (
    RegisteredImage,
)
from mast3r_sfm_dpp.sfm.export import colmap_model
from mast3r_sfm_dpp.sfm.export.cameras import (
    read_cameras,
)
from mast3r_sfm_dpp.sfm.export.models import find_models
from mast3r_sfm_dpp.sfm.export.ply import PointCloud, read_ply
from mast3r_sfm_dpp.sfm.filter import (
    EdgeRecord,
    SceneGraphRecord,
)
from mast3r_sfm_dpp.sfm.layout import OutputLayout

if TYPE_CHECKING:
    pass

log = logging.getLogger(__name__)


KEPT_COLOUR, DROPPED_COLOUR = "#2ca02c", "#d62728"


# ---------------------------------------------------------------------------------------------- scene
@dataclass
class ViewerComponent:
    """One component as drawn."""

    label: str
    """Legend title, e.g. 'component 000'."""
    images: list[RegisteredImage]
    points: PointCloud


@dataclass
class ViewerScene:
    """Everything the viewer shows."""

    title: str
    components: list[ViewerComponent]
    record: SceneGraphRecord | None = None
    """The scene graph (every evaluated edge, tau), when known."""
    unregistered: dict[str, str] = field(default_factory=dict)
    """Image name -> reason."""
    geo: dict | None = None
    """Content of ``geo_eval.json`` (schema of :meth:`mast3r_sfm_dpp.geo.evaluate.GeoEvaluation.to_json`)."""

    @property
    def edges(self) -> list[EdgeRecord]:
        return [] if self.record is None else self.record.edges

    @property
    def tau(self) -> float | None:
        return None if self.record is None else self.record.tau


def load_scene(source: Path) -> ViewerScene:
    """The viewer scene of a ``run`` output folder or of a COLMAP model folder."""
    source = Path(source)
    if not source.is_dir():
        raise UserError(f"{source}: folder not found (give a run output folder or a COLMAP sparse model folder)")
    if OutputLayout(source).is_output_folder():
        return load_output_folder(source)
    return load_colmap(source)


def load_output_folder(out: Path) -> ViewerScene:
    """Components (cameras.json + points.ply, else sparse.ply), scene graph, report and geo results of ``out``."""
    layout = OutputLayout(out)
    components = []
    for comp in layout.components():
        if comp.cameras_json.is_file():
            images = read_cameras(comp.cameras_json)
        elif colmap_model.detect_format(comp.sparse_model):
            images = colmap_images(colmap_model.read_model(comp.sparse_model))
        else:
            log.warning("%s: no cameras.json and no COLMAP model; component skipped", comp.root)
            continue
        ply = next((p for p in (comp.points_ply, comp.sparse_ply) if p.is_file()), None)
        points = read_ply(ply) if ply else PointCloud(np.zeros((0, 3)), np.zeros((0, 3)))
        components.append(ViewerComponent(f"component {comp.root.name}", images, points))
    report = read_json(layout.report_json) if layout.report_json.is_file() else {}
    record = SceneGraphRecord.read_json(layout.scene_graph_json) if layout.scene_graph_json.is_file() else None
    geo = read_json(layout.geo_eval) if layout.geo_eval.is_file() else None
    unregistered = report.get("unregistered", record.isolated if record else {})
    return ViewerScene(title=Path(out).resolve().name, components=components, record=record,
                       unregistered=dict(unregistered), geo=geo)


def load_colmap(folder: Path) -> ViewerScene:
    """One component per COLMAP model of ``folder`` (see :func:`mast3r_sfm_dpp.geo.evaluate.find_models`)."""
    components = []
    for label, path in find_models(folder):
        model = colmap_model.read_model(path)
        pts = sorted(model.points3D.values(), key=lambda p: p.point3D_id)
        cloud = PointCloud(np.array([p.xyz for p in pts]).reshape(-1, 3), np.array([p.rgb for p in pts]).reshape(-1, 3))
        components.append(ViewerComponent(f"model {label}", colmap_images(model), cloud))
    return ViewerScene(title=Path(folder).resolve().name, components=components)


def colmap_images(model: colmap_model.ColmapModel) -> list[RegisteredImage]:
    """Cameras of a COLMAP model as registered images (pinhole part of the camera model, distortion ignored).

    ``K`` is converted to the pixel-centre convention (principal point -0.5); ``size`` is the
    model's image size.
    """
    out = []
    for image in sorted(model.images.values(), key=lambda im: im.image_id):
        cam = model.cameras[image.camera_id]
        out.append(RegisteredImage(name=image.name, cam2world=image.cam2world, K=approximate_pinhole(cam),
                                   size=(int(cam.width), int(cam.height))))
    return out


# COLMAP models whose parameters start with one focal (f, cx, cy, ...) rather than two (fx, fy, cx, cy, ...).
_SINGLE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                 "SIMPLE_DIVISION", "SIMPLE_FISHEYE"}


def approximate_pinhole(camera: colmap_model.Camera) -> np.ndarray:
    """(3, 3) pixel-centre K of a COLMAP camera's focal and principal point (for drawing frusta).

    Camera models without a focal (e.g. EQUIRECTANGULAR) get ``f = width / 2`` at the image centre.
    """
    p = np.asarray(camera.params, np.float64)
    if camera.model in _SINGLE_FOCAL:
        fx = fy = p[0]
        cx, cy = p[1], p[2]
    elif len(p) >= 4 and camera.model != "EQUIRECTANGULAR":
        fx, fy, cx, cy = p[:4]
    else:
        fx = fy = camera.width / 2
        cx, cy = camera.width / 2, camera.height / 2
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
