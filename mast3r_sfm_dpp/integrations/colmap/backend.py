"""``run --backend colmap``: COLMAP (pycolmap) maps our own matches instead of the MASt3R-SfM alignment.

The pipeline is the same up to the filter (pairwise stage, keep iff score >= tau, components); then the
kept pairs' reciprocal-NN matches go into a COLMAP database (:mod:`.match_database`), COLMAP's
incremental mapper with bundle adjustment (or the global mapper) maps it, and the models are exported
into the usual layout (:mod:`mast3r_sfm_dpp.sfm.layout`). What the authors' MASt3R repository offers
through GLOMAP, with the doppelganger filter in front of it.

Extra files of ``OUT`` (beside the ``run`` layout)::

    OUT/database.db        our keypoints, matches and two-view geometries (rebuilt by every run; a run of
                           another back end removes it, and sparse/, like every other result it does not write)
    OUT/sparse/0, 1, ...   the COLMAP models as mapped (exact COLMAP cameras, with distortion), largest first

In the component folders cameras are PINHOLE (COLMAP's distortion is dropped, as for ``colmap``); depth
maps for ``points.ply`` are each image's own MASt3R point map (``pts_ii`` of its kept pair with the most
matches) scaled to the COLMAP model by the median depth ratio at the image's triangulated keypoints.
``--backend both`` writes the default back end into ``OUT`` and this one into ``OUT/colmap`` from the same
pair artefacts; both ``report.json`` get a ``backends`` section comparing them (:mod:`.compare`).
"""
from __future__ import annotations

import logging
import os
import tempfile
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from mast3r_sfm_dpp.core.errors import NothingToDo
from mast3r_sfm_dpp.core.lock import folder_lock
from mast3r_sfm_dpp.core.types import AlignedComponent, Reconstruction, RegisteredImage
from mast3r_sfm_dpp.distributed import rank_info
from mast3r_sfm_dpp.integrations.colmap.compare import compare_backends, summary
from mast3r_sfm_dpp.integrations.colmap.convert import models_to_reconstruction
from mast3r_sfm_dpp.integrations.colmap.match_database import (
    MatchDatabaseConfig,
    network_pixels,
    write_match_database,
)
from mast3r_sfm_dpp.integrations.colmap.stages import (
    ColmapConfig,
    check_mapper,
    map_database,
)
from mast3r_sfm_dpp.integrations.colmap.undistort import ModelUndistorter
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta, metas_for
from mast3r_sfm_dpp.sfm.filter import FilteredGraph
from mast3r_sfm_dpp.sfm.layout import COLMAP_SUBFOLDER, DATABASE, SPARSE
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.pipeline import (
    RunConfig,
    RunResult,
    add_to_report,
    reconstruct,
    reconstruct_from_artefacts,
)

log = logging.getLogger(__name__)

COLMAP_BACKENDS = ("colmap", "both")
"""The back ends of :func:`run_with_backend`: COLMAP on our matches, or the default one and COLMAP."""
BACKENDS = ("mast3r", *COLMAP_BACKENDS)
"""``run --backend``: the MASt3R-SfM alignment (default: the pipeline alone, no COLMAP), or those above."""
BOTH_SUBFOLDER = COLMAP_SUBFOLDER
"""With ``--backend both``, the COLMAP back end's outputs go to ``OUT/colmap``."""
MIN_DEPTH_SAMPLES = 5
"""Fewest triangulated keypoints an image needs for its scaled depth map."""


@dataclass(frozen=True)
class ColmapBackendConfig:
    """The COLMAP back end of ``run`` (``--backend colmap``)."""

    mapper: Literal["incremental", "global"] = "incremental"
    """'incremental' (COLMAP's mapper with bundle adjustment, default) or 'global' (GLOMAP-style, where the
    installed pycolmap has it)."""
    database: MatchDatabaseConfig = field(default_factory=MatchDatabaseConfig)
    """Keypoints, cameras and two-view geometries of the database."""
    min_model_size: int = 2
    """Models with fewer registered images are discarded (default 2: a filtered graph may fall apart into
    small components)."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapping."""
    num_threads: int = -1
    """CPU threads of the mapper (-1: all cores)."""

    def mapping(self) -> ColmapConfig:
        return ColmapConfig(mapper=self.mapper, min_model_size=self.min_model_size, seed=self.seed,
                            num_threads=self.num_threads)


class ColmapAligner:
    """The :data:`~mast3r_sfm_dpp.sfm.pipeline.Aligner` of the COLMAP back end, writing into ``out``."""

    def __init__(self, out: str | os.PathLike, config: ColmapBackendConfig | None = None):
        self.out = Path(out)
        self.images: Path | None = None
        """The photos (for :meth:`undistort`)."""
        self.config = config or ColmapBackendConfig()
        self.mapping = self.config.mapping()
        check_mapper(self.mapping)  # before any work

    def writing_into(self, folder: str | os.PathLike) -> ColmapAligner:
        """The same aligner writing its database and models into ``folder`` (a run's staging folder)."""
        aligner = ColmapAligner(folder, self.config)
        aligner.images = self.images
        return aligner

    def __call__(self, artefacts: list[PairArtefact], graph: FilteredGraph, images: dict[str, ImageMeta] | None,
                 config: AlignConfig | None = None) -> Reconstruction:
        metas = metas_for(artefacts, images)
        kept = [a for a, k in zip(artefacts, graph.kept) if k]
        db_config = self.config.database
        if config is not None and config.shared_intrinsics:
            db_config = replace(db_config, camera_mode="single")
        write_match_database(kept, metas, self.out / DATABASE, db_config, seed=self.config.seed)
        with tempfile.TemporaryDirectory(prefix=".no-images-", dir=self.out) as empty:  # colours: ours, below
            models = map_database(self.out / DATABASE, empty, self.out / SPARSE, self.mapping, extract_colors=False)
        names = sorted(set(metas) | set(graph.isolated))
        recon = models_to_reconstruction(models, names, [(a.image_i, a.image_j) for a in kept], graph.isolated)
        recon.components = [to_network(c, metas, kept) for c in recon.components]
        for c in recon.components:
            c.stats["backend"] = f"colmap-{self.config.mapper}"
        return recon

    def undistort(self, component: AlignedComponent, folder: Path):
        """``--export-splat``: undistorted photos of the component's COLMAP model (its photos are those of
        :attr:`images`, set by :func:`run_with_backend`)."""
        if self.images is None:
            return None
        return ModelUndistorter(self.out, self.images)(component, folder)


def to_network(component: AlignedComponent, metas: dict[str, ImageMeta],
               artefacts: list[PairArtefact]) -> AlignedComponent:
    """A component converted from COLMAP (original resolution) to the pipeline's network resolution.

    ``K`` at network resolution with ``K_orig`` the COLMAP one, observations at network pixels, point
    colours from the network images, and each image's scaled MASt3R depth (module docstring).
    """
    images = []
    for im in component.images:
        meta = metas[im.name]
        T = np.eye(3) if meta.to_orig is None else np.asarray(meta.to_orig, np.float64)
        images.append(RegisteredImage(im.name, im.cam2world, np.linalg.inv(T) @ im.K_orig, tuple(meta.size),
                                      K_orig=im.K_orig, orig_size=im.orig_size, colors=meta.colors))
    sparse = component.sparse
    flat = np.array([(p, k, x, y) for p, track in enumerate(sparse.observations) for k, x, y in track],
                    np.float64).reshape(-1, 4)
    point, view, xy = flat[:, 0].astype(np.int64), flat[:, 1].astype(np.int64), flat[:, 2:].copy()
    for k, im in enumerate(images):
        xy[view == k] = network_pixels(metas[im.name], flat[view == k, 2:])
    counts = np.bincount(point, minlength=len(sparse.xyz))
    starts = np.concatenate([[0], np.cumsum(counts)])
    sparse.observations = [[(int(view[n]), float(xy[n, 0]), float(xy[n, 1])) for n in range(starts[p], starts[p + 1])]
                           for p in range(len(sparse.xyz))]
    sparse.rgb = np.array(sparse.rgb, np.uint8).reshape(-1, 3)
    for k, im in enumerate(images):
        sel = view == k
        first = sel & (np.arange(len(point)) == starts[point])  # a point's colour: its first observation
        if im.colors is not None and first.any():
            h, w = im.colors.shape[:2]
            px = np.clip(np.rint(xy[first]).astype(np.int64), 0, [w - 1, h - 1])
            sparse.rgb[point[first]] = im.colors[px[:, 1], px[:, 0]]
        _attach_depth(im, xy[sel], np.asarray(sparse.xyz, np.float64)[point[sel]], artefacts)
    return AlignedComponent(images, sparse, component.edges, component.stats)


def _attach_depth(image: RegisteredImage, pixels: np.ndarray, xyz: np.ndarray, artefacts: list[PairArtefact]) -> None:
    """Set ``image.depth`` / ``depth_conf``: its own point map's z scaled to the model by the median ratio at
    its triangulated keypoints ``pixels`` (network) of world points ``xyz``; unset with too few of them."""
    own = [a if a.image_i == image.name else a.swapped() for a in artefacts
           if image.name in (a.image_i, a.image_j) and a.has_geometry]
    if not own or len(pixels) < MIN_DEPTH_SAMPLES:
        return
    best = max(own, key=lambda a: a.num_matches)
    z = np.asarray(best.geometry["pts_ii"][..., 2], np.float32)
    h, w = z.shape
    px = np.clip(np.rint(pixels).astype(np.int64), 0, [w - 1, h - 1])
    z_model = image.project(xyz)[0]
    z_pred = z[px[:, 1], px[:, 0]]
    ok = (z_model > 0) & (z_pred > 0) & np.isfinite(z_pred)
    if ok.sum() < MIN_DEPTH_SAMPLES:
        return
    scale = float(np.median(z_model[ok] / z_pred[ok]))
    image.depth = (z * scale).astype(np.float32)
    image.depth_conf = np.asarray(best.geometry["conf_ii"], np.float32)


# ---------------------------------------------------------------------------------------------- whole runs
def run_with_backend(images: str | os.PathLike, out: str | os.PathLike, config: RunConfig, backend: str,
                     colmap: ColmapBackendConfig | None = None, progress: bool = True) -> RunResult | None:
    """``run`` with a COLMAP back end (:data:`COLMAP_BACKENDS`), around the pipeline's
    :func:`~mast3r_sfm_dpp.sfm.pipeline.reconstruct` (which alone is ``run --backend mast3r``); with 'both',
    the COLMAP result is the one returned (the default one when COLMAP registered nothing).

    Returns ``None`` on torchrun ranks other than 0.
    """
    if backend not in COLMAP_BACKENDS:
        raise ValueError(f"backend must be one of {COLMAP_BACKENDS} (the default back end is "
                         f"mast3r_sfm_dpp.reconstruct), got {backend!r}")
    colmap = colmap or ColmapBackendConfig()
    if backend == "colmap":
        aligner = ColmapAligner(out, colmap)
        aligner.images = Path(images)
        with _lock_on_rank_zero(out):  # the report's addition is part of the run
            result = reconstruct(images, out, config, progress, aligner=aligner)
            if result is not None:
                add_to_report(result, {"backend": _backend_record(colmap)})
        return result
    ColmapAligner(Path(out) / BOTH_SUBFOLDER, colmap)  # pycolmap and the options checked before the network
    with _lock_on_rank_zero(out):
        first = reconstruct(images, out, config, progress)
        if first is None:
            return None
        return compare_with_colmap(first, Path(out) / BOTH_SUBFOLDER, config, colmap)


def _lock_on_rank_zero(out: str | os.PathLike):
    """The output folder's lock on torchrun's rank 0 (the one that writes it), nothing on the others."""
    return folder_lock(out, "run") if rank_info().rank == 0 else nullcontext()


def compare_with_colmap(first: RunResult, out: str | os.PathLike, config: RunConfig,
                        colmap: ColmapBackendConfig) -> RunResult:
    """The COLMAP back end on the artefacts of a finished default run, into ``out``; both reports compared.

    Returns the COLMAP result, or ``first`` when COLMAP registered nothing (its report says so).
    """
    names = sorted(set(first.images or {}) | set(first.graph.isolated))
    aligner = ColmapAligner(out, colmap)
    aligner.images = first.image_folder
    try:
        second = reconstruct_from_artefacts(first.artefacts, first.images, out, config, names=names,
                                            skipped=first.skipped_images, aligner=aligner,
                                            image_folder=first.image_folder)
    except NothingToDo as exc:  # the default back end's outputs stand; the report says why COLMAP has none
        log.warning("COLMAP back end: %s", exc)
        add_to_report(first, {"backends": {"mast3r": summary(first.reconstruction),
                                           "colmap": {"registered": 0, "error": str(exc)}}})
        return first
    comparison = compare_backends({"mast3r": first.reconstruction, "colmap": second.reconstruction})
    comparison["folders"] = {"mast3r": ".", "colmap": os.path.relpath(out, first.out.root)}
    add_to_report(first, {"backends": comparison})
    add_to_report(second, {"backend": _backend_record(colmap), "backends": comparison})
    return second


def _backend_record(colmap: ColmapBackendConfig) -> dict:
    return {"name": "colmap", "database": DATABASE, "models": SPARSE, **asdict(colmap)}
