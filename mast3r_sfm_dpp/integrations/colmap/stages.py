"""COLMAP stages through pycolmap: SIFT extraction and matching into a database, mapping into models."""
from __future__ import annotations

import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from mast3r_sfm_dpp.core.checks import check_int
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.integrations.colmap.database import (
    _remove_database,
    require_pycolmap,
    scratch_copy,
)
from mast3r_sfm_dpp.sfm.scene_graph.graphs import parse_graph

log = logging.getLogger(__name__)


Matcher = Literal["exhaustive", "sequential", "pairs", "scene-graph"]
Mapper = Literal["incremental", "global"]
CameraMode = Literal["auto", "single", "per_folder", "per_image"]
MATCHERS, MAPPERS, CAMERA_MODES = get_args(Matcher), get_args(Mapper), get_args(CameraMode)


def set_colmap_verbosity(verbose: bool, quiet: bool = False) -> None:
    """COLMAP's own (glog) messages: everything with ``verbose``, errors only with ``quiet``, else warnings."""
    pycolmap = require_pycolmap()
    pycolmap.logging.minloglevel = 0 if verbose else 2 if quiet else 1


# ---------------------------------------------------------------------------------------------- configs
@dataclass(frozen=True)
class ColmapConfig:
    """How COLMAP (through pycolmap) extracts, matches and maps."""

    matcher: Matcher = "exhaustive"
    """'exhaustive' (every pair), 'sequential' (each image with the next ``overlap`` in name order), 'pairs'
    (the pairs of ``pairs_file``) or 'scene-graph' (the pairs of ``scene_graph``)."""
    overlap: int = 10
    """Sequential matching: how many following images each image is matched with."""
    pairs_file: str | None = None
    """'pairs' matching: a pairs file ('name1 name2' per line, names relative to the image folder)."""
    scene_graph: str | None = None
    """'scene-graph' matching: a graph string of :mod:`mast3r_sfm_dpp.sfm.scene_graph.graphs` (complete, swin-N,
    logwin-N, oneref-K over the images in name order, or retrieval-Na-k on the network's encoder features)."""
    max_image_size: int = 3200
    """SIFT extraction: images are downscaled to this longest side first (as in COLMAP)."""
    max_num_features: int = 8192
    """SIFT extraction: at most this many features per image (as in COLMAP)."""
    camera_mode: CameraMode = "auto"
    """Which images share a camera: 'auto' (those of the same size and EXIF focal, as in COLMAP),
    'single', 'per_folder' or 'per_image'."""
    mapper: Mapper = "incremental"
    """'incremental' (COLMAP's mapper) or 'global' (GLOMAP-style global mapping, where the installed pycolmap
    has it)."""
    min_model_size: int = 3
    """Models with fewer registered images are discarded (COLMAP's incremental mapper uses 10; 3 keeps
    the small models that a filtered graph falls apart into)."""
    seed: int = 0
    """Random seed of COLMAP's RANSAC and mapping (for repeatable runs)."""
    num_threads: int = -1
    """CPU threads of extraction, matching and mapping (-1: all cores)."""

    def __post_init__(self) -> None:
        for name, value, allowed in (("matcher", self.matcher, MATCHERS), ("mapper", self.mapper, MAPPERS),
                                     ("camera_mode", self.camera_mode, CAMERA_MODES)):
            if value not in allowed:
                raise UserError(f"{name} must be one of {', '.join(allowed)}, got {value!r}")
        if self.matcher == "pairs" and not self.pairs_file:
            raise UserError("matcher 'pairs' needs a pairs file")
        if self.matcher == "scene-graph" and not self.scene_graph:
            raise UserError("matcher 'scene-graph' needs a scene graph string")
        if self.min_model_size < 2:
            raise UserError(f"min_model_size must be at least 2, got {self.min_model_size}")
        check_int("overlap", "sequential matching window", self.overlap, 1, 100_000)
        check_int("max_image_size", "SIFT image long side", self.max_image_size, 16, 100_000)
        check_int("max_num_features", "SIFT features per image", self.max_num_features, 1, 10**7)
        if self.num_threads != -1:
            check_int("num_threads", "CPU threads, -1 for all", self.num_threads, 1, 10_000)
        if self.matcher == "pairs" and not Path(self.pairs_file).is_file():
            raise UserError(f"{self.pairs_file}: pairs file not found")
        if self.matcher == "scene-graph":
            parse_graph(self.scene_graph)


# ---------------------------------------------------------------------------------------------- COLMAP stages
def _camera_mode(pycolmap, mode: str):
    return pycolmap.CameraMode.__members__[mode.upper()]


def build_database(images: str | os.PathLike, database: str | os.PathLike, names: list[str],
                   config: ColmapConfig, pairs_file: str | os.PathLike | None = None) -> None:
    """SIFT extraction of ``names`` (relative to ``images``) and matching + geometric verification.

    Written to a partial file beside ``database`` and renamed at the end (an interrupted run leaves no
    half-built database). ``pairs_file`` is the pair list of the 'pairs' and 'scene-graph' matchers.
    """
    pycolmap = require_pycolmap()
    database = Path(database)
    partial = database.with_name(f".{database.name}.partial")
    _remove_database(partial)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.num_threads = config.num_threads
    extraction.sift.max_num_features = config.max_num_features
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    pycolmap.set_random_seed(config.seed)
    try:
        log.info("SIFT extraction of %d images into %s", len(names), database)
        with stage_timer("feature extraction"):
            pycolmap.extract_features(str(partial), str(images), image_names=names,
                                      camera_mode=_camera_mode(pycolmap, config.camera_mode),
                                      extraction_options=extraction, device=pycolmap.Device.cpu)
        log.info("%s matching", config.matcher)
        common = dict(matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu)
        with stage_timer("feature matching"):
            if config.matcher == "exhaustive":
                pycolmap.match_exhaustive(str(partial), **common)
            elif config.matcher == "sequential":
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = config.overlap
                pycolmap.match_sequential(str(partial), pairing_options=pairing, **common)
            else:
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = str(pairs_file)
                pycolmap.match_image_pairs(str(partial), pairing_options=pairing, **common)
        os.replace(partial, database)
    finally:
        _remove_database(partial)


def check_mapper(config: ColmapConfig):
    """The pycolmap module, once it is known to have ``config.mapper`` (:class:`UserError` if not)."""
    pycolmap = require_pycolmap()
    if config.mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise UserError(f"this pycolmap ({pycolmap.__version__}) has no global mapping: upgrade it "
                        "(pip install -U pycolmap) or use the incremental mapper")
    return pycolmap


def map_database(database: str | os.PathLike, images: str | os.PathLike, sparse: str | os.PathLike,
                 config: ColmapConfig, extract_colors: bool = True) -> list:
    """Map ``database`` with COLMAP (on a scratch copy) into ``sparse/0, 1, ...``, largest model first.

    Models with fewer than ``config.min_model_size`` registered images are discarded. The folder is
    replaced as a whole at the end. Returns the pycolmap reconstructions in folder order. ``extract_colors``:
    colour the points from the files in ``images`` (incremental mapper only).
    """
    pycolmap = check_mapper(config)
    sparse = Path(sparse)
    sparse.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(config.seed)
    with scratch_copy(database) as copy, tempfile.TemporaryDirectory(prefix=".mapping-", dir=sparse.parent) as raw:
        log.info("COLMAP %s mapping of %s", config.mapper, database)
        incremental = config.mapper == "incremental"
        options = pycolmap.IncrementalPipelineOptions() if incremental else pycolmap.GlobalPipelineOptions()
        options.min_model_size = config.min_model_size
        options.random_seed = config.seed
        options.num_threads = config.num_threads
        if incremental:
            options.extract_colors = extract_colors
        mapping = pycolmap.incremental_mapping if incremental else pycolmap.global_mapping
        found = mapping(str(copy), str(images), raw, options)
        models = [r for r in found.values() if r.num_reg_images() >= config.min_model_size]
        if len(models) < len(found):
            log.info("discarded %d model(s) with fewer than %d images", len(found) - len(models),
                     config.min_model_size)
        models.sort(key=lambda r: (-r.num_reg_images(), min(r.images[i].name for i in r.reg_image_ids())))
        staging = Path(raw) / "staging"
        for k, model in enumerate(models):
            (staging / str(k)).mkdir(parents=True)
            model.write(str(staging / str(k)))
        staging.mkdir(exist_ok=True)
        if sparse.exists():
            shutil.rmtree(sparse)
        os.replace(staging, sparse)
    log.info("%d model(s) in %s: %s images", len(models), sparse, [m.num_reg_images() for m in models])
    return models

