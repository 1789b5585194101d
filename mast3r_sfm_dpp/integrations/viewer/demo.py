"""A synthetic doppelganger scene exported with its viewer page (``view --demo``): try the viewer without photos."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from heads.vote import DEFAULT_TAU
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.core.types import (
    AlignedComponent,
    Reconstruction,
    RegisteredImage,
    SparsePoints,
)
from mast3r_sfm_dpp.sfm.export.viewer import write_viewer
from mast3r_sfm_dpp.sfm.filter import FilteredGraph, filter_graph

if TYPE_CHECKING:
    from mast3r_sfm_dpp.testing import SyntheticConfig, SyntheticScene


DEFAULT_MAX_POINTS = 200_000
"""Points drawn in total over all components (a size browsers render smoothly)."""


KEPT_COLOUR, DROPPED_COLOUR = "#2ca02c", "#d62728"


# ---------------------------------------------------------------------------------------------- demo
def demo_scene_config() -> SyntheticConfig:
    """The synthetic doppelganger scene of :func:`write_demo`: two 8-camera arcs (two components) in the
    box room, one isolated image and four doppelganger edges (score 0.1) among true edges (score 0.95)."""
    from mast3r_sfm_dpp.testing import SyntheticConfig

    return SyntheticConfig(n_images=8, width=160, height=120, components=2, doppelgangers=4, isolated_image=True,
                           graph="swin-2-noncyclic")


def truth_reconstruction(scene: SyntheticScene, graph: FilteredGraph, match_step: int = 4) -> Reconstruction:
    """The reconstruction a perfect aligner would return for ``graph``'s components of a synthetic scene.

    True poses, intrinsics and depths; depth confidence ``conf_ii`` of one of the image's kept pairs;
    sparse points = every ``match_step``-th match of each kept pair, lifted with the true depth of image i
    and observed in both images.
    """
    index = {n: k for k, n in enumerate(scene.names)}
    components = []
    for k, names in enumerate(graph.components):
        arts = [scene.artefacts[e] for e in graph.component_edges(k)]
        conf = {}
        for art in arts:
            conf.setdefault(art.image_i, art.geometry["conf_ii"])
            conf.setdefault(art.image_j, art.geometry["conf_jj"])
        images = []
        for name in names:
            i, meta = index[name], scene.images[name]
            K = scene.K[i]
            images.append(RegisteredImage(
                name=name, cam2world=scene.cam2world[i], K=K, size=tuple(meta.size),
                K_orig=None if meta.to_orig is None else meta.to_orig @ K, orig_size=meta.orig_size,
                depth=scene.depth[i].astype(np.float32), depth_conf=np.asarray(conf[name], np.float32),
                colors=meta.colors))
        local = {n: j for j, n in enumerate(names)}
        xyz, rgb, observations = [], [], []
        for art in arts:
            image = images[local[art.image_i]]
            xy_i, xy_j = art.geometry["xy_i"][::match_step], art.geometry["xy_j"][::match_step]
            points = image.dense_points()[xy_i[:, 1], xy_i[:, 0]]
            xyz.append(points)
            rgb.append(image.colors[xy_i[:, 1], xy_i[:, 0]])
            i, j = local[art.image_i], local[art.image_j]
            observations += [[(i, float(a[0]), float(a[1])), (j, float(b[0]), float(b[1]))] for a, b in zip(xy_i, xy_j)]
        sparse = SparsePoints(np.concatenate(xyz).astype(np.float32), np.concatenate(rgb), observations)
        components.append(AlignedComponent(images, sparse, edges=[(a.image_i, a.image_j) for a in arts],
                                           stats={"source": "synthetic ground truth"}))
    return Reconstruction(components, dict(graph.isolated))


def _hide_ceiling(recon: Reconstruction, scene: SyntheticScene, ceiling_y: float) -> None:
    """Zero the confidence of the pixels that truly see the ceiling (world ``y <= ceiling_y``; y points
    down), so that a view from above shows the cameras inside the room."""
    index = {n: k for k, n in enumerate(scene.names)}
    for image in (im for comp in recon.components for im in comp.images):
        k = index[image.name]
        truth = RegisteredImage(image.name, scene.cam2world[k], scene.K[k], image.size, depth=scene.depth[k])
        ceiling = truth.dense_points()[..., 1] <= ceiling_y
        image.depth_conf = np.where(ceiling, 0.0, image.depth_conf).astype(np.float32)


def write_demo(out: Path, config: SyntheticConfig | None = None, align: bool = False, tau: float = DEFAULT_TAU,
               max_points: int = DEFAULT_MAX_POINTS) -> Path:
    """Export a synthetic doppelganger scene (:func:`demo_scene_config`) into ``out`` and write its viewer.

    The scene graph is filtered at ``tau``; components are the ground truth (:func:`truth_reconstruction`)
    or, with ``align``, aligned from the pair artefacts by :func:`mast3r_sfm_dpp.sfm.align.component.align_scene`
    (minutes on a CPU). Returns the path of ``viewer.html``.
    """
    from mast3r_sfm_dpp.sfm.export.writer import export_reconstruction
    from mast3r_sfm_dpp.testing import make_scene

    config = config or demo_scene_config()
    scene = make_scene(config)
    graph = filter_graph(scene.artefacts, tau, images=scene.names)
    if align:
        from mast3r_sfm_dpp.sfm.align.component import align_scene

        recon = align_scene(scene.artefacts, graph, scene.images)
    else:
        recon = truth_reconstruction(scene, graph)
    _hide_ceiling(recon, scene, ceiling_y=-0.499 * config.room[1] * config.scale)
    with folder_lock(out, "view --demo"):
        export_reconstruction(recon, out, graph.record, viewer=False)
        return write_viewer(out, max_points=max_points)
