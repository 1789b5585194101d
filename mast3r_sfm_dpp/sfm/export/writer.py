"""Write every output of a reconstruction into ``OUT`` (layout: :mod:`mast3r_sfm_dpp.sfm.layout`).

Everything but ``config.json`` and ``artefacts/`` (which ``run`` writes itself): the scene graph
record and ``pairs.txt``, per component ``points.ply`` (cleaned across views) and the depth maps
``depth/`` (unless ``sparse_only``), ``sparse.ply``, ``cameras.json``, the COLMAP model (binary in
``sparse/``, text in ``sparse/text/``) and optionally ``scene.glb``, the TSDF mesh and ``splat/``, then
``report.json`` / ``report.png`` and ``viewer.html`` (skipped with a warning when plotly is not
installed). Each file is written atomically; component folders and files that a
previous export left and this one does not rewrite are removed, so ``OUT`` always describes one
reconstruction.
"""
from __future__ import annotations

import importlib.util
import logging
import shutil
from dataclasses import replace
from pathlib import Path

from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction
from mast3r_sfm_dpp.sfm.dense.clean import clean_images
from mast3r_sfm_dpp.sfm.dense.depth_maps import kept_mask, write_depth_maps
from mast3r_sfm_dpp.sfm.dense.tsdf import fuse_tsdf
from mast3r_sfm_dpp.sfm.export.cameras import write_cameras
from mast3r_sfm_dpp.sfm.export.colmap_model import component_to_model, write_model
from mast3r_sfm_dpp.sfm.export.glb import write_glb
from mast3r_sfm_dpp.sfm.export.mesh import write_mesh
from mast3r_sfm_dpp.sfm.export.ply import (
    DEFAULT_CONF_THRESHOLD,
    dense_point_cloud,
    sparse_point_cloud,
    write_ply,
)
from mast3r_sfm_dpp.sfm.export.report import write_report
from mast3r_sfm_dpp.sfm.export.splat import SplatSource, write_splat
from mast3r_sfm_dpp.sfm.export.viewer import write_viewer
from mast3r_sfm_dpp.sfm.filter import SceneGraphRecord, write_scene_graph
from mast3r_sfm_dpp.sfm.layout import ComponentLayout, OutputLayout
from mast3r_sfm_dpp.sfm.scene_graph.graphs import write_pairs_file

log = logging.getLogger(__name__)


def export_component(component: AlignedComponent, folder: ComponentLayout, index: int,
                     conf_threshold: float = DEFAULT_CONF_THRESHOLD, sparse_only: bool = False,
                     glb: bool = False, dense_stride: int = 1, clean_depth: bool = True,
                     tsdf_voxel: float | None = None, depth_maps: bool = True,
                     splat: SplatSource | None = None) -> int | None:
    """Write one component folder; returns the number of dense points written (``None`` if sparse only).

    Dense outputs (not with ``sparse_only``): ``points.ply`` after the clean-up across views
    (:mod:`~mast3r_sfm_dpp.sfm.dense.clean`, unless ``clean_depth`` is False), the per-image depth
    maps (``depth_maps``) and, with ``tsdf_voxel``, the TSDF mesh. With ``splat``, also ``splat/``
    (:mod:`~mast3r_sfm_dpp.sfm.export.splat`).
    """
    comment = f"mast3r_sfm_dpp component {index:03d}"
    write_cameras(folder.cameras_json, component.images)
    sparse = sparse_point_cloud(component)
    write_ply(folder.sparse_ply, sparse, comment=f"{comment}: sparse points")
    dense = None
    mesh = False
    if not sparse_only:
        images, removed = clean_images(component.images) if clean_depth else (component.images, 0)
        if clean_depth:
            log.info("component %03d: clean-up set %d dense point(s) seen through by another view to confidence 0",
                     index, removed)
        dense = dense_point_cloud(replace(component, images=images), conf_threshold, dense_stride)
        cleaned = f", {removed} seen through by another view removed" if clean_depth else ", no clean-up"
        write_ply(folder.points_ply, dense,
                  comment=f"{comment}: dense points, confidence > {conf_threshold:g}{cleaned}")
        if depth_maps:
            kept = [None if im.depth is None else kept_mask(im, conf_threshold) for im in images]
            write_depth_maps(folder, component.images, kept, conf_threshold)
        if tsdf_voxel is not None:
            fused = fuse_tsdf(images, tsdf_voxel, conf_threshold)
            if len(fused.faces):
                write_mesh(fused, folder.mesh_ply, folder.mesh_glb)
                mesh = True
            else:
                log.warning("component %03d: the TSDF fusion (voxel %g) found no surface: no mesh written "
                            "(try a voxel nearer the spacing of the dense points)", index, fused.voxel)
    elif tsdf_voxel is not None:
        log.warning("component %03d: no TSDF mesh with sparse_only (it fuses the dense depth maps)", index)
    model = component_to_model(component)
    write_model(model, folder.sparse_model, binary=True)
    write_model(model, folder.sparse_text, binary=False)
    if glb:
        write_glb(folder.scene_glb, dense if dense is not None else sparse, component.images)
    if splat is not None:
        write_splat(component, model, folder.splat, splat)
    _remove_stale_files(folder, sparse_only, glb, mesh, depth_maps and not sparse_only, splat is not None)
    return None if dense is None else len(dense)


def _remove_stale_files(folder: ComponentLayout, sparse_only: bool, glb: bool, mesh: bool = False,
                        depth_maps: bool = False, splat: bool = False) -> None:
    stale = (([folder.points_ply] if sparse_only else []) + ([] if glb else [folder.scene_glb])
             + ([] if mesh else [folder.mesh_ply, folder.mesh_glb]))
    for path in stale:
        if path.is_file():
            path.unlink()
            log.info("removed %s (left by an earlier export)", path)
    for keep, path in ((depth_maps, folder.depth_dir), (splat, folder.splat)):
        if not keep and path.is_dir():
            shutil.rmtree(path)
            log.info("removed %s (left by an earlier export)", path)


def _remove_stale_components(layout: OutputLayout, count: int) -> None:
    for folder in layout.components():
        if folder.index >= count:
            shutil.rmtree(folder.root)
            log.info("removed %s (component of an earlier export)", folder.root)


def export_reconstruction(recon: Reconstruction, out: Path, scene_graph_record: SceneGraphRecord | None = None,
                          conf_threshold: float = DEFAULT_CONF_THRESHOLD, sparse_only: bool = False,
                          glb: bool = False, viewer: bool = True, dense_stride: int = 1,
                          timings: dict[str, float] | None = None, clean_depth: bool = True,
                          tsdf_voxel: float | None = None, depth_maps: bool = True,
                          splat: SplatSource | None = None, report_extra: dict | None = None,
                          progress: bool = True) -> dict:
    """Write all outputs of ``recon`` into ``out`` (see the module docstring); returns the report.

    ``conf_threshold``: dense points are kept iff confidence > it (default 1.5, the MASt3R demo's);
    ``sparse_only``: no ``points.ply`` (nor depth maps, nor mesh); ``glb``: also ``scene.glb``;
    ``viewer``: also ``viewer.html``; ``dense_stride``: dense points from every k-th pixel row/column;
    ``timings``: stage -> seconds, copied into the report; ``clean_depth``: drop the dense points that
    another view sees through (:mod:`~mast3r_sfm_dpp.sfm.dense.clean`); ``tsdf_voxel``: also
    ``mesh.ply`` / ``mesh.glb`` fused at this voxel size (world units of each component);
    ``depth_maps``: also ``depth/NAME.npz`` and ``.png`` per image; ``splat``: where the photos are, to
    write ``splat/`` per component (:mod:`~mast3r_sfm_dpp.sfm.export.splat`); ``report_extra``: more keys for
    ``report.json``; ``progress``: a progress bar over the components.
    """
    layout = OutputLayout(out)
    with stage_timer("export"):
        layout.root.mkdir(parents=True, exist_ok=True)
        if scene_graph_record is not None:
            write_scene_graph(scene_graph_record, layout.root)
        else:
            write_pairs_file(layout.pairs, [edge for comp in recon.components for edge in comp.edges])
        _remove_stale_components(layout, len(recon.components))
        dense_counts = [export_component(comp, layout.component(k), k, conf_threshold, sparse_only, glb, dense_stride,
                                         clean_depth, tsdf_voxel, depth_maps, splat)
                        for k, comp in enumerate(progress_bar(recon.components, enabled=progress, desc="export",
                                                              unit="component", leave=False))]
    with stage_timer("report"):
        report = write_report(layout.root, recon, scene_graph_record, dense_counts, timings, report_extra)
        if viewer and importlib.util.find_spec("plotly") is None:
            log.warning("viewer.html not written: plotly is missing (pip install 'mast3r_sfm_dpp[viz]')")
            viewer = False
        if viewer:
            write_viewer(layout.root, lock=False)  # the caller holds the folder
        elif layout.viewer.is_file():
            layout.viewer.unlink()
            log.info("removed %s (left by an earlier export)", layout.viewer)
    log.info("exported %d component(s) to %s", len(recon.components), layout.root)
    return report
