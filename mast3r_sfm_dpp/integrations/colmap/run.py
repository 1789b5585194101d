"""COLMAP through pycolmap: SIFT database, Doppelgangers++ scores of the verified pairs, a filtered copy of
the database, and COLMAP's own mapping of that copy (the library behind ``colmap`` and ``filter-db``).

What the authors' ``colmap_usage.py`` does (method notes 6.2), without its flaws: the database is never
edited in place -- every write goes to a copy (``database_filtered.db``), and even reading and mapping run
on scratch copies, because pycolmap's mapper writes into the database it maps. A pair is kept iff its
score >= tau (:mod:`mast3r_sfm_dpp.core.types`); a dropped pair loses its ``two_view_geometries`` row and its
``matches`` row, nothing else (keypoints, descriptors, cameras and images stay).

Output folder of :func:`run_colmap` (the ``run`` layout of :mod:`mast3r_sfm_dpp.sfm.layout`, plus)::

    OUT/database.db            SIFT features and matches (pycolmap); written once, reused by a rerun
    OUT/match_pairs.txt        the matched pairs, for --pairs / --graph matching (retrieval-Na-k: our retrieval
                               on the encoder features picks them; no O(N^2) matcher, no vocabulary tree)
    OUT/scores.csv             scores of every verified pair (columns of mast3r_sfm_dpp.classifier.scoring.CSV_COLUMNS)
    OUT/scores.csv.cache/      the resume cache of the scores (:mod:`mast3r_sfm_dpp.classifier.score_cache`)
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
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from backbone.inference import PairInference
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig
from heads.vote import DEFAULT_TAU
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.classifier.scoring import (
    PairScore,
    read_scores_csv,
    score_pairs,
    write_scores_csv,
)
from mast3r_sfm_dpp.core.checks import check_batch_size, check_tau
from mast3r_sfm_dpp.core.errors import NothingToDo, UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.types import (
    Reconstruction,
)
from mast3r_sfm_dpp.distributed import resolve_device
from mast3r_sfm_dpp.integrations.colmap.convert import models_to_reconstruction
from mast3r_sfm_dpp.integrations.colmap.database import (
    DatabaseContents,
    FilterResult,
    VerifiedPair,
    _check_output,
    decide_pairs,
    filter_database,
    read_database,
    require_pycolmap,
)
from mast3r_sfm_dpp.integrations.colmap.stages import (
    ColmapConfig,
    build_database,
    map_database,
)
from mast3r_sfm_dpp.integrations.colmap.undistort import ModelUndistorter
from mast3r_sfm_dpp.sfm.export.splat import SplatSource, check_splat_source
from mast3r_sfm_dpp.sfm.export.writer import export_reconstruction
from mast3r_sfm_dpp.sfm.filter import Edge, FilteredGraph, filter_graph
from mast3r_sfm_dpp.sfm.images import ImageFile, discover_images, validate_images
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseJob, PreparedImages, build_pairs
from mast3r_sfm_dpp.sfm.pairwise.stage import autocast_dtype
from mast3r_sfm_dpp.sfm.scene_graph.graphs import (
    parse_graph,
    read_pairs_file,
    write_pairs_file,
)

log = logging.getLogger(__name__)

DATABASE = "database.db"
FILTERED_DATABASE = "database_filtered.db"
SCORES = "scores.csv"
MATCH_PAIRS = "match_pairs.txt"
SPARSE = "sparse"
SUMMARY = "summary.json"
UNFILTERED = "unfiltered"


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

    def __post_init__(self) -> None:
        check_tau(self.tau)
        check_batch_size(self.batch_size)
        resolve_device(self.device)


# ---------------------------------------------------------------------------------------------- scoring
def score_verified_pairs(images: str | os.PathLike, pairs: list[VerifiedPair], model: MASt3R,
                         scoring: ScoringConfig, progress: bool = True, cache: ScoreCache | None = None
                         ) -> list[PairScore]:
    """Doppelgangers++ scores of ``pairs``, the images read from the folder ``images`` by database name
    (``cache``: the resume cache of :func:`~mast3r_sfm_dpp.classifier.scoring.score_pairs`).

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
                       progress=progress, cache=cache)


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
    export_splat: bool = False
    """Also write components/NNN/splat/ (photos undistorted by pycolmap, PINHOLE model, transforms.json)."""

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


def _matching_pairs_file(layout_root: Path, images: str | os.PathLike, files: list[ImageFile], config: ColmapConfig,
                         model: MASt3R | None, scoring: ScoringConfig, progress: bool) -> Path | None:
    """The pair list of the 'pairs' and 'scene-graph' matchers as ``OUT/match_pairs.txt`` (None otherwise).

    A ``retrieval-Na-k`` graph compares our global descriptors of the network's encoder features
    (:func:`mast3r_sfm_dpp.sfm.pairwise.job.build_pairs`), so only those pairs are matched by SIFT.
    """
    names = [f.name for f in files]
    if config.matcher == "pairs":
        pairs = read_pairs_file(config.pairs_file, names)
    elif config.matcher == "scene-graph":
        runner = None
        if parse_graph(config.scene_graph)[0] == "retrieval":
            if model is None:
                raise UserError(f"scene graph {config.scene_graph}: retrieval needs the network")
            runner = PairInference(model, device=scoring.device, batch_size=scoring.batch_size,
                                   autocast_dtype=autocast_dtype(scoring.autocast), progress=False)
        job = PairwiseJob(images=images, out=layout_root, graph=config.scene_graph, preprocess=scoring.preprocess)
        pairs, _ = build_pairs(files, job, runner, PreparedImages(files, scoring.preprocess), progress=progress)
    else:
        return None
    if not pairs:
        raise UserError(f"{config.pairs_file or config.scene_graph}: no pair to match")
    path = layout_root / MATCH_PAIRS
    write_pairs_file(path, [(names[i], names[j]) for i, j in pairs])
    log.info("matching %d of the %d pairs of %d images", len(pairs), len(names) * (len(names) - 1) // 2, len(names))
    return path


def _model_summary(recon: Reconstruction) -> list[dict]:
    return [{"folder": c.stats["colmap_model"], "num_images": len(c.images),
             "num_points3D": c.stats["num_points3D"], "images": c.names} for c in recon.components]


def run_colmap(images: str | os.PathLike, out: str | os.PathLike, model: MASt3R, config: ColmapRunConfig,
               progress: bool = True) -> ColmapRunResult:
    """SIFT database, scores of the verified pairs, filtered copy and COLMAP mapping (module docstring).

    A rerun in the same ``out`` reuses ``database.db`` (delete it to extract and match again) and, when
    ``config.weights_id`` is set, the scores cached in ``scores.csv.cache`` (an interrupted scoring resumes);
    to try another tau without the network, use :func:`filter_db` with ``scores.csv``.
    """
    require_pycolmap()
    cfg = config
    layout = OutputLayout(Path(out))
    layout.root.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    files, bad = validate_images(discover_images(images), on_error="skip", preprocess=cfg.scoring.preprocess)
    names = [f.name for f in files]
    database = layout.root / DATABASE
    splat = None
    if cfg.export_splat:
        splat = SplatSource(Path(images), undistort=ModelUndistorter(layout.root, images))
        check_splat_source(splat, names)

    if database.is_file():
        log.info("reusing %s (delete it to extract and match again)", database)
    else:
        t0 = time.perf_counter()
        pairs_file = _matching_pairs_file(layout.root, images, files, cfg.colmap, model, cfg.scoring, progress)
        build_database(images, database, names, cfg.colmap, pairs_file)
        timings["colmap_features_matching"] = time.perf_counter() - t0
    contents = read_database(database)
    if set(contents.names.values()) != set(names):
        raise UserError(f"{database} holds {len(contents.names)} images, not the {len(names)} of {images}: "
                        "delete it (or choose another --out) to extract and match again")
    if not contents.pairs:
        raise NothingToDo(f"{database}: no verified image pair (the images do not overlap, or are too few)")

    t0 = time.perf_counter()
    cache = None if not cfg.weights_id else ScoreCache.beside(layout.root / SCORES, ScoreCache.producer_id(
        cfg.weights_id, cfg.scoring.preprocess, cfg.scoring.autocast))
    scores = score_verified_pairs(images, contents.pairs, model, cfg.scoring, progress, cache)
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

    export_reconstruction(recon, layout.root, graph.record, sparse_only=True, viewer=cfg.viewer, timings=timings,
                          splat=splat)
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
