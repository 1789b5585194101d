"""COLMAP through pycolmap: SIFT database, Doppelgangers++ scores of the verified pairs, a filtered copy of
the database, and COLMAP's own mapping of that copy (the library behind ``colmap`` and ``filter-db``).

What the authors' ``colmap_usage.py`` does (method notes 6.2), without its flaws: the database is never
edited in place -- every write goes to a copy (``database_filtered.db``), and even reading and mapping run
on scratch copies, because pycolmap's mapper writes into the database it maps. A pair is kept iff its
score >= tau (:mod:`mast3r_sfm_dpp.scene`); a dropped pair loses its ``two_view_geometries`` row and its
``matches`` row, nothing else (keypoints, descriptors, cameras and images stay).

Output folder of :func:`run_colmap` (the ``run`` layout of :mod:`mast3r_sfm_dpp.export.layout`, plus)::

    OUT/database.db            SIFT features and matches (pycolmap); written once, reused by a rerun
    OUT/match_pairs.txt        the matched pairs, for --pairs / --scene-graph matching
    OUT/scores.csv             scores of every verified pair (columns of mast3r_sfm_dpp.scoring.CSV_COLUMNS)
    OUT/database_filtered.db   copy of database.db without the pairs scored < tau
    OUT/sparse/0, 1, ...       COLMAP models mapped from the filtered copy, largest first (exact COLMAP
                               cameras, with distortion)
    OUT/components/000/...     the same models in the ``run`` layout: sparse.ply (the PLY of each model),
                               cameras.json, sparse/ (PINHOLE: COLMAP's distortion is dropped there)
    OUT/report.json, .png, scene_graph.json/.csv, pairs.txt, viewer.html, config.json  as for ``run``
    OUT/summary.json           models, images per model, pairs kept/dropped and times (filtered and, with
                               ``also_unfiltered``, unfiltered)
    OUT/unfiltered/            with ``also_unfiltered``: the original database mapped, same layout

pycolmap is the optional extra ``colmap`` (``pip install '.[colmap]'``, tested with pycolmap 4.2).
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU, keep
from mast3r_sfm_dpp.errors import NothingToDo, UserError
from mast3r_sfm_dpp.export.layout import OutputLayout
from mast3r_sfm_dpp.export.writer import export_reconstruction
from mast3r_sfm_dpp.graph import Edge, FilteredGraph, filter_graph
from mast3r_sfm_dpp.images import discover_images, validate_images
from mast3r_sfm_dpp.pairwise.artefact import atomic_write_bytes
from mast3r_sfm_dpp.scene import AlignedComponent, Reconstruction, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.scene_graph import make_pairs, read_pairs_file, write_pairs_file
from mast3r_sfm_dpp.scoring import PairScore, read_scores_csv, score_pairs, write_scores_csv

log = logging.getLogger(__name__)

DATABASE = "database.db"
FILTERED_DATABASE = "database_filtered.db"
SCORES = "scores.csv"
MATCH_PAIRS = "match_pairs.txt"
SPARSE = "sparse"
SUMMARY = "summary.json"
UNFILTERED = "unfiltered"

MATCHERS = ("exhaustive", "sequential", "pairs", "scene-graph")
MAPPERS = ("incremental", "global")
CAMERA_MODES = ("auto", "single", "per_folder", "per_image")
INSTALL_HINT = "pip install '.[colmap]' (or: pip install pycolmap)"


def require_pycolmap():
    """The pycolmap module; :class:`UserError` with the install command when it is missing."""
    try:
        import pycolmap
    except ImportError:
        raise UserError(f"COLMAP integration needs pycolmap, which is not installed: {INSTALL_HINT}") from None
    return pycolmap


def set_colmap_verbosity(verbose: bool, quiet: bool = False) -> None:
    """COLMAP's own (glog) messages: everything with ``verbose``, errors only with ``quiet``, else warnings."""
    pycolmap = require_pycolmap()
    pycolmap.logging.minloglevel = 0 if verbose else 2 if quiet else 1


# ---------------------------------------------------------------------------------------------- configs
@dataclass
class ColmapConfig:
    """How COLMAP (through pycolmap) extracts, matches and maps."""

    matcher: str = "exhaustive"
    """'exhaustive' (every pair, default), 'sequential' (each image with the next ``overlap`` in name
    order), 'pairs' (the pairs of ``pairs_file``) or 'scene-graph' (the pairs of ``scene_graph``)."""
    overlap: int = 10
    """Sequential matching: how many following images each image is matched with (default 10)."""
    pairs_file: str | None = None
    """'pairs' matching: a pairs file ('name1 name2' per line, names relative to the image folder)."""
    scene_graph: str | None = None
    """'scene-graph' matching: a graph string of :mod:`mast3r_sfm_dpp.scene_graph` without retrieval
    (complete, swin-N, logwin-N, oneref-K) over the images in name order."""
    max_image_size: int = 3200
    """SIFT extraction: images are downscaled to this longest side first (COLMAP's default 3200)."""
    max_num_features: int = 8192
    """SIFT extraction: at most this many features per image (COLMAP's default 8192)."""
    camera_mode: str = "auto"
    """'auto' (images of the same size and EXIF focal share a camera, COLMAP's default), 'single',
    'per_folder' or 'per_image'."""
    mapper: str = "incremental"
    """'incremental' (COLMAP's mapper, default) or 'global' (GLOMAP-style global mapping)."""
    min_model_size: int = 3
    """Models with fewer registered images are discarded (COLMAP's incremental default is 10; 3 keeps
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


@dataclass
class ScoringConfig:
    """How the verified pairs are scored with the Doppelgangers++ classifier."""

    tau: float = DEFAULT_TAU
    """Keep a pair iff its score >= tau (higher = stricter; default 0.8)."""
    vote: str = "four"
    """'four' (both orders x both heads, the paper's and the COLMAP script's rule) or 'two'."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Network front-end and image size (default: the loader at 512)."""
    batch_size: int = 4
    """Pairs per decoder call."""
    device: str | None = None
    """cuda, mps or cpu; None picks the best available."""
    autocast: str | None = None
    """'bf16'/'fp16' (CUDA only) or None."""


# ---------------------------------------------------------------------------------------------- database
@dataclass(frozen=True)
class VerifiedPair:
    """A pair of a COLMAP database with a verified two-view geometry (at least one inlier match)."""

    image1: str
    """The first name in sort order (image ids follow the names)."""
    image2: str
    image_id1: int
    image_id2: int
    num_inliers: int

    @property
    def key(self) -> frozenset:
        """Unordered pair of names (the key of :func:`mast3r_sfm_dpp.scoring.read_scores_csv`)."""
        return frozenset((self.image1, self.image2))


@dataclass
class DatabaseContents:
    """What :func:`read_database` reads: image names and verified pairs."""

    names: dict[int, str]
    """Image id -> name (relative to the image folder)."""
    pairs: list[VerifiedPair]
    """Verified pairs, sorted by names."""


SIDECARS = ("-wal", "-journal")
"""SQLite files beside a database that can hold committed or unfinished writes (COLMAP uses WAL mode)."""


def _check_database(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: COLMAP database not found")
    return path


def _check_output(database: str | os.PathLike, out: str | os.PathLike) -> tuple[Path, Path]:
    database, out = _check_database(Path(database)), Path(out)
    if out.resolve() == database.resolve():
        raise UserError(f"{out}: the filtered database must not overwrite the original")
    return database, out


def copy_database(src: Path, dst: Path) -> None:
    """Byte copy of a database and of its ``-wal`` / ``-journal`` files (SQLite replays them in the copy)."""
    shutil.copyfile(src, dst)
    for suffix in SIDECARS:
        side = Path(f"{src}{suffix}")
        if side.is_file():
            log.warning("%s has a %s file (a program may still be writing it); copied along", src, suffix)
            shutil.copyfile(side, f"{dst}{suffix}")


def _remove_database(path: Path) -> None:
    for suffix in ("", *SIDECARS, "-shm"):
        Path(f"{path}{suffix}").unlink(missing_ok=True)


@contextmanager
def scratch_copy(database: str | os.PathLike) -> Iterator[Path]:
    """A temporary byte copy of ``database`` (removed afterwards): pycolmap opens only the copy."""
    database = _check_database(Path(database))
    with tempfile.TemporaryDirectory(prefix="mast3r_colmap_") as tmp:
        copy = Path(tmp) / database.name
        copy_database(database, copy)
        yield copy


@contextmanager
def _open(path: Path):
    pycolmap = require_pycolmap()
    try:
        db = pycolmap.Database.open(str(path))
    except Exception as exc:  # pycolmap raises plain RuntimeErrors for files that are not databases
        raise UserError(f"{path}: not a readable COLMAP database ({exc})") from None
    try:
        yield db
    finally:
        db.close()


def _read_open(db) -> DatabaseContents:
    pycolmap = require_pycolmap()
    names = {int(im.image_id): im.name for im in db.read_all_images()}
    unusable = {pycolmap.TwoViewGeometryConfiguration.UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE}
    pairs = []
    for pair_id, geometry in zip(*db.read_two_view_geometries()):
        id1, id2 = (int(i) for i in pycolmap.pair_id_to_image_pair(pair_id))
        if geometry.config in unusable or len(geometry.inlier_matches) == 0:
            continue
        if names[id1] > names[id2]:
            id1, id2 = id2, id1
        pairs.append(VerifiedPair(names[id1], names[id2], id1, id2, len(geometry.inlier_matches)))
    pairs.sort(key=lambda p: (p.image1, p.image2))
    return DatabaseContents(names, pairs)


def read_database(database: str | os.PathLike) -> DatabaseContents:
    """Image names and verified pairs of a COLMAP database (read from a scratch copy)."""
    with scratch_copy(database) as copy, _open(copy) as db:
        return _read_open(db)


@dataclass
class FilterResult:
    """What :func:`filter_database` did."""

    kept: list[VerifiedPair]
    dropped: list[VerifiedPair]
    """Removed from ``two_view_geometries`` and ``matches``."""


def filter_database(database: str | os.PathLike, out: str | os.PathLike, drop: Iterable[frozenset]) -> FilterResult:
    """Write a copy of ``database`` to ``out`` without the verified pairs in ``drop`` (unordered name pairs).

    The copy is made and edited next to ``out`` and renamed into place at the end; ``database`` itself
    is only read as bytes. Pairs of ``drop`` that are not verified pairs of the database are ignored
    (logged).
    """
    database, out = _check_output(database, out)
    pycolmap = require_pycolmap()
    drop = set(drop)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        copy_database(database, tmp)
        shutil.copymode(database, tmp)  # mkstemp made it private
        with _open(tmp) as db:
            contents = _read_open(db)
            dropped = [p for p in contents.pairs if p.key in drop]
            with pycolmap.DatabaseTransaction(db):
                for p in dropped:
                    db.delete_two_view_geometry(p.image_id1, p.image_id2)
                    db.delete_matches(p.image_id1, p.image_id2)
        _remove_database(out)
        os.replace(tmp, out)
    finally:
        _remove_database(tmp)
    unknown = len(drop) - len(dropped)
    if unknown:
        log.info("%d pair(s) to drop are not verified pairs of %s (nothing to remove)", unknown, database)
    log.info("wrote %s: %d verified pairs kept, %d dropped", out, len(contents.pairs) - len(dropped), len(dropped))
    dropped_keys = {p.key for p in dropped}
    return FilterResult([p for p in contents.pairs if p.key not in dropped_keys], dropped)


def decide_pairs(pairs: list[VerifiedPair], scores: dict[frozenset, float], tau: float,
                 source: str = "the scores") -> set[frozenset]:
    """The pairs to drop: scored pairs with ``score < tau``. Pairs without a score are **kept** (warned)."""
    missing = [p for p in pairs if p.key not in scores]
    if missing:
        log.warning("%d of %d verified pairs have no score in %s and are kept (e.g. %s %s)", len(missing),
                    len(pairs), source, missing[0].image1, missing[0].image2)
    return {p.key for p in pairs if p.key in scores and not keep(scores[p.key], tau)}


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
        t0 = time.perf_counter()
        log.info("SIFT extraction of %d images into %s", len(names), database)
        pycolmap.extract_features(str(partial), str(images), image_names=names,
                                  camera_mode=_camera_mode(pycolmap, config.camera_mode),
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
        log.info("extraction: %.1f s; %s matching", time.perf_counter() - t0, config.matcher)
        t0 = time.perf_counter()
        common = dict(matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu)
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
        log.info("matching: %.1f s", time.perf_counter() - t0)
        os.replace(partial, database)
    finally:
        _remove_database(partial)


def map_database(database: str | os.PathLike, images: str | os.PathLike, sparse: str | os.PathLike,
                 config: ColmapConfig) -> list:
    """Map ``database`` with COLMAP (on a scratch copy) into ``sparse/0, 1, ...``, largest model first.

    Models with fewer than ``config.min_model_size`` registered images are discarded. The folder is
    replaced as a whole at the end. Returns the pycolmap reconstructions in folder order.
    """
    pycolmap = require_pycolmap()
    sparse = Path(sparse)
    sparse.parent.mkdir(parents=True, exist_ok=True)
    if config.mapper == "global" and not hasattr(pycolmap, "global_mapping"):
        raise UserError(f"this pycolmap ({pycolmap.__version__}) has no global mapping: upgrade it "
                        "(pip install -U pycolmap) or use the incremental mapper")
    pycolmap.set_random_seed(config.seed)
    with scratch_copy(database) as copy, tempfile.TemporaryDirectory(prefix=".mapping-", dir=sparse.parent) as raw:
        log.info("COLMAP %s mapping of %s", config.mapper, database)
        incremental = config.mapper == "incremental"
        options = pycolmap.IncrementalPipelineOptions() if incremental else pycolmap.GlobalPipelineOptions()
        options.min_model_size = config.min_model_size
        options.random_seed = config.seed
        options.num_threads = config.num_threads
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


# ---------------------------------------------------------------------------------------------- scoring
def score_verified_pairs(images: str | os.PathLike, pairs: list[VerifiedPair], model: MASt3R,
                         scoring: ScoringConfig, progress: bool = True) -> list[PairScore]:
    """Doppelgangers++ scores of ``pairs``, the images read from the folder ``images`` by database name.

    Raises:
        UserError: an image of the database is not in the folder.
    """
    root = Path(images)
    names = sorted({n for p in pairs for n in (p.image1, p.image2)})
    missing = [n for n in names if not (root / n).is_file()]
    if missing:
        raise UserError(f"{root}: {len(missing)} image(s) of the database are not in this folder "
                        f"(e.g. {missing[0]}); pass the folder the database was built from")
    index = {n: i for i, n in enumerate(names)}
    return score_pairs([root / n for n in names], [(index[p.image1], index[p.image2]) for p in pairs], model,
                       names=names, tau=scoring.tau, vote=scoring.vote, batch_size=scoring.batch_size,
                       device=scoring.device, autocast=scoring.autocast, preprocess=scoring.preprocess,
                       progress=progress)


def _edges(pairs: list[VerifiedPair], scores: list[PairScore]) -> list[Edge]:
    by_key = {frozenset((s.image1, s.image2)): s for s in scores}
    return [Edge(p.image1, p.image2, by_key[p.key].score, p.num_inliers, tuple(map(float, by_key[p.key].probs)),
                 by_key[p.key].branch) for p in pairs]


# ---------------------------------------------------------------------------------------------- whole runs
@dataclass
class ColmapRunConfig:
    """Everything ``colmap`` needs; saved as ``OUT/config.json``."""

    colmap: ColmapConfig = field(default_factory=ColmapConfig)
    """Extraction, matching and mapping."""
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    """Classifier scoring and tau."""
    weights_id: str = ""
    """SHA-256 of the weights that scored the pairs (recorded, not used)."""
    also_unfiltered: bool = False
    """Also map the unfiltered database into ``OUT/unfiltered`` for comparison."""
    viewer: bool = True
    """Write viewer.html (needs plotly: pip install '.[viz]')."""

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ColmapRunResult:
    """What :func:`run_colmap` produced (also on disk in ``out``)."""

    contents: DatabaseContents
    scores: list[PairScore]
    graph: FilteredGraph
    """Every verified pair with its score and decision."""
    filtered: FilterResult
    reconstruction: Reconstruction
    """The models of the filtered database."""
    unfiltered: Reconstruction | None
    summary: dict


def _matching_pairs_file(layout_root: Path, names: list[str], config: ColmapConfig) -> Path | None:
    if config.matcher == "pairs":
        pairs = read_pairs_file(config.pairs_file, names)
    elif config.matcher == "scene-graph":
        pairs = make_pairs(len(names), config.scene_graph)
    else:
        return None
    if not pairs:
        raise UserError(f"{config.pairs_file or config.scene_graph}: no pair to match")
    path = layout_root / MATCH_PAIRS
    write_pairs_file(path, pairs, names)
    return path


def _model_summary(recon: Reconstruction) -> list[dict]:
    return [{"folder": c.stats["colmap_model"], "num_images": len(c.images),
             "num_points3D": c.stats["num_points3D"], "images": c.names} for c in recon.components]


def run_colmap(images: str | os.PathLike, out: str | os.PathLike, model: MASt3R, config: ColmapRunConfig,
               progress: bool = True) -> ColmapRunResult:
    """SIFT database, scores of the verified pairs, filtered copy and COLMAP mapping (module docstring).

    A rerun in the same ``out`` reuses ``database.db`` (delete it to extract and match again) and
    scores again; to try another tau without the network, use :func:`filter_db` with ``scores.csv``.
    """
    require_pycolmap()
    cfg = config
    layout = OutputLayout(Path(out))
    layout.root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    files, bad = validate_images(discover_images(images), on_error="skip")
    names = [f.name for f in files]
    database = layout.root / DATABASE

    if database.is_file():
        log.info("reusing %s (delete it to extract and match again)", database)
    else:
        t0 = time.perf_counter()
        build_database(images, database, names, cfg.colmap, _matching_pairs_file(layout.root, names, cfg.colmap))
        timings["colmap_features_matching"] = time.perf_counter() - t0
    contents = read_database(database)
    if set(contents.names.values()) != set(names):
        raise UserError(f"{database} holds {len(contents.names)} images, not the {len(names)} of {images}: "
                        "delete it (or choose another --out) to extract and match again")
    if not contents.pairs:
        raise NothingToDo(f"{database}: no verified image pair (the images do not overlap, or are too few)")

    t0 = time.perf_counter()
    scores = score_verified_pairs(images, contents.pairs, model, cfg.scoring, progress)
    write_scores_csv(layout.root / SCORES, scores)
    atomic_write_bytes(layout.config, lambda f: f.write(json.dumps(cfg.to_dict(), indent=2, default=str).encode()))
    timings["scoring"] = time.perf_counter() - t0

    graph = filter_graph(_edges(contents.pairs, scores), cfg.scoring.tau, min_matches=0, images=names)
    drop = {frozenset((e.image_i, e.image_j)) for e, kept in zip(graph.edges, graph.kept) if not kept}
    filtered = filter_database(database, layout.root / FILTERED_DATABASE, drop)
    kept_edges = [(p.image1, p.image2) for p in filtered.kept]

    t0 = time.perf_counter()
    models = map_database(layout.root / FILTERED_DATABASE, images, layout.root / SPARSE, cfg.colmap)
    timings["mapping"] = time.perf_counter() - t0
    recon = models_to_reconstruction(models, names, kept_edges, graph.isolated)
    recon.unregistered.update(bad)
    summary = {"images": len(names), "verified_pairs": len(contents.pairs), "kept_pairs": len(filtered.kept),
               "dropped_pairs": len(filtered.dropped), "tau": cfg.scoring.tau,
               "filtered": {"models": _model_summary(recon), "mapping_seconds": timings["mapping"]}}

    unfiltered = None
    if cfg.also_unfiltered:
        t0 = time.perf_counter()
        models_u = map_database(database, images, layout.root / UNFILTERED / SPARSE, cfg.colmap)
        timings["mapping_unfiltered"] = time.perf_counter() - t0
        unfiltered = models_to_reconstruction(models_u, names, [(p.image1, p.image2) for p in contents.pairs],
                                              sparse_folder=SPARSE)
        export_reconstruction(unfiltered, layout.root / UNFILTERED, None, sparse_only=True, viewer=cfg.viewer,
                              timings={"mapping": timings["mapping_unfiltered"]})
        summary["unfiltered"] = {"models": _model_summary(unfiltered), "mapping_seconds": timings["mapping_unfiltered"]}

    export_reconstruction(recon, layout.root, graph.record, sparse_only=True, viewer=cfg.viewer, timings=timings)
    summary["timings"] = timings
    text = json.dumps(summary, indent=1).encode()
    atomic_write_bytes(layout.root / SUMMARY, lambda f: f.write(text))
    log.info("filtered: %d model(s) %s; %d of %d verified pairs dropped at tau=%g", len(recon.components),
             [len(c.images) for c in recon.components], len(filtered.dropped), len(contents.pairs), cfg.scoring.tau)
    return ColmapRunResult(contents, scores, graph, filtered, recon, unfiltered, summary)


def filter_db(database: str | os.PathLike, out: str | os.PathLike, scoring: ScoringConfig,
              scores_csv: str | os.PathLike | None = None, images: str | os.PathLike | None = None,
              model: MASt3R | None = None, progress: bool = True) -> FilterResult:
    """Filtered copy of an existing database at ``scoring.tau``: scores from ``scores_csv``, else from
    ``model`` on the folder ``images``.

    Newly computed scores are written beside ``out`` (``<out stem>.scores.csv``). Pairs without a score
    are kept (warned, counted); the ``keep`` column of a scores CSV is ignored (tau decides).
    """
    _check_output(database, out)
    contents = read_database(database)
    if not contents.pairs:
        log.warning("%s has no verified pair: the copy is the same as the original", database)
    if scores_csv is not None:
        scores = read_scores_csv(scores_csv)
        source = str(scores_csv)
    else:
        if images is None or model is None:
            raise UserError("without a scores CSV, filtering needs the image folder and the network")
        computed = score_verified_pairs(images, contents.pairs, model, scoring, progress) if contents.pairs else []
        path = Path(out).with_name(Path(out).stem + ".scores.csv")
        if computed:
            write_scores_csv(path, computed)
        scores = {frozenset((s.image1, s.image2)): s.score for s in computed}
        source = str(path)
    return filter_database(database, out, decide_pairs(contents.pairs, scores, scoring.tau, source))
