"""A COLMAP database from our own matches: the kept pairs' reciprocal-NN matches of the pair artefacts.

Keypoints: every image's match pixels of all its kept pairs, merged into one set per image. The matches
are integer pixels at network resolution, so merging is exact (one keypoint per distinct network pixel)
and a pixel matched in several pairs is one keypoint: that is how tracks form. Keypoints are written at
the original resolution in COLMAP's corner convention: ``to_orig @ (x, y, 1)`` then ``+ 0.5``
(:mod:`mast3r_sfm_dpp.core.types`). Matches: per pair, index pairs into the two keypoint sets. Two-view
geometries: estimated by pycolmap (RANSAC on F / E / H; outlier matches are dropped, pairs with too few
inliers stay unverified) or, with ``two_view='assume'``, every match taken as an inlier. Cameras: one per
distinct original image size (``auto``), one for all (``single``) or one per image, each a COLMAP
camera model at the original resolution with COLMAP's default focal prior.
"""
from __future__ import annotations

import logging
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.geometry import apply_homography
from mast3r_sfm_dpp.integrations.colmap.database import (
    _remove_database,
    require_pycolmap,
)
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact

log = logging.getLogger(__name__)

FOCAL_PRIOR = 1.2
"""COLMAP's default focal length guess: this times the longest image side."""


@dataclass(frozen=True)
class MatchDatabaseConfig:
    """How our matches become a COLMAP database."""

    two_view: Literal["estimate", "assume"] = "estimate"
    """'estimate': pycolmap's two-view geometry (RANSAC) per pair, outliers dropped (default); 'assume':
    every match is an inlier."""
    camera_mode: Literal["auto", "single", "per_image"] = "auto"
    """'auto': images of the same original size share a camera (default); 'single'; 'per_image'."""
    camera_model: Literal["SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"] = "SIMPLE_RADIAL"
    """COLMAP camera model of the cameras (default SIMPLE_RADIAL, as COLMAP's feature extractor)."""


@dataclass
class MatchDatabaseStats:
    """What :func:`write_match_database` wrote."""

    images: int = 0
    keypoints: dict[str, int] = field(default_factory=dict)
    """Keypoints per image."""
    pairs: int = 0
    matches: int = 0
    verified_pairs: int = 0
    inlier_matches: int = 0


def original_pixels(meta: ImageMeta, xy: np.ndarray) -> np.ndarray:
    """(N, 2) network pixel-centre coordinates -> original-resolution pixel-centre coordinates."""
    return apply_homography(np.eye(3) if meta.to_orig is None else meta.to_orig, xy)


def network_pixels(meta: ImageMeta, xy: np.ndarray) -> np.ndarray:
    """Inverse of :func:`original_pixels`."""
    return apply_homography(np.eye(3) if meta.to_orig is None else np.linalg.inv(meta.to_orig), xy)


def original_size(meta: ImageMeta) -> tuple[int, int]:
    """Original (W, H) of an image (its network size when unknown)."""
    return tuple(int(v) for v in (meta.orig_size or meta.size))


def merge_keypoints(artefacts: list[PairArtefact]) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
    """Per image the distinct network match pixels ``(K, 2)`` of all ``artefacts``; per artefact the
    ``(M, 2)`` keypoint indices of its matches (duplicate index pairs removed)."""
    pixels: dict[str, list[np.ndarray]] = defaultdict(list)
    for art in artefacts:
        pixels[art.image_i].append(np.asarray(art.geometry["xy_i"], np.int64).reshape(-1, 2))
        pixels[art.image_j].append(np.asarray(art.geometry["xy_j"], np.int64).reshape(-1, 2))
    keypoints, inverse = {}, {}
    for name, parts in pixels.items():
        keypoints[name], inv = np.unique(np.concatenate(parts), axis=0, return_inverse=True)
        inverse[name] = np.split(inv.reshape(-1), np.cumsum([len(p) for p in parts])[:-1])
    taken: dict[str, int] = defaultdict(int)
    matches = []
    for art in artefacts:
        a, b = inverse[art.image_i][taken[art.image_i]], inverse[art.image_j][taken[art.image_j]]
        taken[art.image_i] += 1
        taken[art.image_j] += 1
        matches.append(np.unique(np.stack([a, b], 1), axis=0).astype(np.uint32))
    return keypoints, matches


def _camera_key(mode: str, meta: ImageMeta) -> tuple:
    return {"auto": original_size(meta), "single": (), "per_image": (meta.name,)}[mode]


def _cameras(pycolmap, metas: dict[str, ImageMeta], config: MatchDatabaseConfig) -> tuple[list, dict[str, int]]:
    """COLMAP cameras (ids from 1) and the camera id of every image."""
    sizes = {original_size(m) for m in metas.values()}
    if config.camera_mode == "single" and len(sizes) > 1:
        raise UserError(f"camera_mode 'single' needs images of one size; these have {len(sizes)}: "
                        f"{sorted(sizes)[:3]}")
    model = pycolmap.CameraModelId.__members__[config.camera_model]
    cameras, ids, by_key = [], {}, {}
    for name in sorted(metas):
        key = _camera_key(config.camera_mode, metas[name])
        if key not in by_key:
            w, h = original_size(metas[name])
            cam = pycolmap.Camera.create_from_model_id(len(cameras) + 1, model, FOCAL_PRIOR * max(w, h), w, h)
            cameras.append(cam)
            by_key[key] = cam.camera_id
        ids[name] = by_key[key]
    return cameras, ids


def write_match_database(artefacts: list[PairArtefact], metas: dict[str, ImageMeta], path: str | os.PathLike,
                         config: MatchDatabaseConfig | None = None, seed: int = 0) -> MatchDatabaseStats:
    """Write the matches of ``artefacts`` (pairs with geometry) into a new COLMAP database at ``path``.

    Built in a partial file beside ``path`` and renamed at the end; an existing ``path`` is replaced.
    Image ids follow the sorted names (from 1); ``seed``: of the two-view RANSAC.
    """
    cfg = config or MatchDatabaseConfig()
    pycolmap = require_pycolmap()
    artefacts = [a for a in artefacts if a.has_geometry and a.num_matches > 0]
    keypoints, matches = merge_keypoints(artefacts)
    names = sorted(keypoints)
    cameras, camera_of = _cameras(pycolmap, {n: metas[n] for n in names}, cfg)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.name}.partial")
    _remove_database(partial)
    stats = MatchDatabaseStats(images=len(names), keypoints={n: len(keypoints[n]) for n in names},
                               pairs=len(artefacts), matches=int(sum(len(m) for m in matches)))
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    try:
        db = pycolmap.Database.open(str(partial))
        try:
            with pycolmap.DatabaseTransaction(db):
                for cam in cameras:
                    db.write_camera(cam, use_camera_id=True)
                image_id, corner = {}, {}
                for k, name in enumerate(names, start=1):
                    db.write_image(pycolmap.Image(name=name, camera_id=camera_of[name], image_id=k), use_image_id=True)
                    image_id[name] = k
                    corner[name] = original_pixels(metas[name], keypoints[name]) + 0.5
                    db.write_keypoints(k, corner[name].astype(np.float32))
                cams = {c.camera_id: c for c in cameras}
                for art, m in zip(artefacts, matches):
                    i, j = art.image_i, art.image_j
                    db.write_matches(image_id[i], image_id[j], m)
                    if cfg.two_view == "assume":
                        geometry = pycolmap.TwoViewGeometry()
                        geometry.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
                        geometry.inlier_matches = m
                    else:
                        geometry = pycolmap.estimate_two_view_geometry(
                            cams[camera_of[i]], corner[i], cams[camera_of[j]], corner[j], m, options)
                    inliers = len(geometry.inlier_matches)
                    if inliers:
                        db.write_two_view_geometry(image_id[i], image_id[j], geometry)
                        stats.verified_pairs += 1
                        stats.inlier_matches += inliers
        finally:
            db.close()
        os.replace(partial, path)
    finally:
        _remove_database(partial)
    log.info("COLMAP database %s: %d images, %d pairs (%d verified), %d matches (%d inliers)", path, stats.images,
             stats.pairs, stats.verified_pairs, stats.matches, stats.inlier_matches)
    return stats
