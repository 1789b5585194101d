"""Undistorted photos of a COLMAP model for ``--export-splat`` (:mod:`mast3r_sfm_dpp.sfm.export.splat`).

COLMAP's cameras have distortion (SIMPLE_RADIAL by default) that splatting trainers do not model, and the
component folders drop it; here pycolmap's own image undistorter turns the mapped model (``OUT/sparse/K``)
into undistorted photos and a PINHOLE model, as ``colmap image_undistorter`` does.
"""
from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

from mast3r_sfm_dpp.core.types import AlignedComponent
from mast3r_sfm_dpp.integrations.colmap.database import require_pycolmap
from mast3r_sfm_dpp.sfm.export.colmap_model import ColmapModel, read_model
from mast3r_sfm_dpp.sfm.export.splat import IMAGES, PINHOLE_MODELS

log = logging.getLogger(__name__)


class ModelUndistorter:
    """The :data:`~mast3r_sfm_dpp.sfm.export.splat.Undistorter` of components mapped by COLMAP into
    ``root / component.stats['colmap_model']``, with the photos in ``images``."""

    def __init__(self, root: str | os.PathLike, images: str | os.PathLike):
        self.root, self.images = Path(root), Path(images)

    def __call__(self, component: AlignedComponent, folder: Path) -> ColmapModel | None:
        model_dir = self.root / component.stats.get("colmap_model", "")
        if not component.stats.get("colmap_model") or not model_dir.is_dir():
            log.warning("no COLMAP model recorded for this component: its photos are linked as they are")
            return None
        pycolmap = require_pycolmap()
        model = pycolmap.Reconstruction(str(model_dir))
        if all(cam.model.name in PINHOLE_MODELS for cam in model.cameras.values()):
            return None
        with tempfile.TemporaryDirectory(prefix=".undistort-", dir=folder) as scratch:
            pycolmap.undistort_images(scratch, str(model_dir), str(self.images),
                                      image_names=[component.images[k].name for k in range(len(component.images))])
            os.replace(Path(scratch) / IMAGES, folder / IMAGES)
            undistorted = read_model(Path(scratch) / "sparse")
        log.info("%s: %d photos undistorted by pycolmap (%s -> PINHOLE)", folder.parent.name, len(undistorted.images),
                 ", ".join(sorted({c.model.name for c in model.cameras.values()})))
        return undistorted
