"""COLMAP through pycolmap: SIFT database, Doppelgangers++ scores of the verified pairs, a filtered copy of
the database, and COLMAP's own mapping of that copy (the library behind ``colmap`` and ``filter-db``).

What the authors' ``colmap_usage.py`` does (docs/method.md §6.2), without its flaws: the database is never
edited in place -- every write goes to a copy (``database_filtered.db``), and even reading and mapping run
on scratch copies, because pycolmap's mapper writes into the database it maps. A pair is kept iff its
score >= tau (:mod:`mast3r_sfm_dpp.core.types`); a dropped pair loses its ``two_view_geometries`` row and its
``matches`` row, nothing else (keypoints, descriptors, cameras and images stay).

Output folder of :func:`run_colmap` (the ``run`` layout of :mod:`mast3r_sfm_dpp.sfm.layout`, plus)::

    OUT/database.db            SIFT features and matches (pycolmap); reused by a rerun whose extraction and
                               matching options and images are those recorded beside it, else rebuilt
    OUT/database.json          what database.db was built from (images with their SHA-256, matcher, pairs,
                               SIFT options): the key of its reuse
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

Like ``run``, a call holds the folder's lock and builds its results in a staging folder that replaces the
previous ones (of any command) only when it succeeds (:mod:`mast3r_sfm_dpp.core.staging`).

pycolmap is the optional extra ``colmap`` (``pip install '.[colmap]'``, tested with pycolmap 4.2).
"""
from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

from backbone.inference import PairInference
from backbone.model import MASt3R
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.classifier.scoring import (
    PairScore,
    ScoringConfig,
    read_scores_csv,
    write_scores_csv,
)
from mast3r_sfm_dpp.core.errors import NothingFound, UserError
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.core.jsonsafe import JsonFileError, json_safe, read_json, write_json
from mast3r_sfm_dpp.core.staging import staged_output
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.core.types import (
    Reconstruction,
)
from mast3r_sfm_dpp.integrations.colmap.convert import models_to_reconstruction
from mast3r_sfm_dpp.integrations.colmap.database import (
    SIDECARS,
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
from mast3r_sfm_dpp.sfm.layout import (
    CONFIG,
    DATABASE,
    DATABASE_RECORD,
    FILTERED_DATABASE,
    MATCH_PAIRS,
    RESULTS,
    SCORES,
    SPARSE,
    SUMMARY,
    UNFILTERED,
    OutputLayout,
)
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseJob, PreparedImages, build_pairs
from mast3r_sfm_dpp.sfm.pairwise.stage import autocast_dtype
from mast3r_sfm_dpp.sfm.pipeline import RunConfig
from mast3r_sfm_dpp.sfm.scene_graph.graphs import (
    parse_graph,
    read_pairs_file,
    write_pairs_file,
)

log = logging.getLogger(__name__)

DATABASE_RECORD_VERSION = 1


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
    return scoring.score([root / n for n in names], [(index[p.image1], index[p.image2]) for p in pairs], model,
                         names=names, progress=progress, cache=cache)


def _edges(pairs: list[VerifiedPair], scores: list[PairScore]) -> list[Edge]:
    by_key = {frozenset((s.image1, s.image2)): s for s in scores}
    return [Edge(p.image1, p.image2, by_key[p.key].score, p.num_inliers, tuple(map(float, by_key[p.key].probs)),
                 by_key[p.key].branch) for p in pairs]


# ---------------------------------------------------------------------------------------------- whole runs
@dataclass(frozen=True)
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


def _matching_pairs(images: str | os.PathLike, files: list[ImageFile], config: ColmapConfig,
                    model: MASt3R | None, scoring: ScoringConfig, progress: bool, out: Path) -> list[tuple[int, int]]:
    """The pair list of the 'pairs' and 'scene-graph' matchers (indices into ``files``; empty for the others).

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
            runner = PairInference(model, device=scoring.pairwise.device, batch_size=scoring.pairwise.batch_size,
                                   autocast_dtype=autocast_dtype(scoring.pairwise.autocast), progress=False)
        run = RunConfig(graph=config.scene_graph, preprocess=scoring.preprocess, pairwise=scoring.pairwise)
        job = PairwiseJob(images, out, run)
        pairs, _ = build_pairs(files, job, runner, PreparedImages(files, scoring.preprocess), progress=progress)
    else:
        return []
    if not pairs:
        raise UserError(f"{config.pairs_file or config.scene_graph}: no pair to match")
    log.info("matching %d of the %d pairs of %d images", len(pairs), len(names) * (len(names) - 1) // 2, len(names))
    return pairs


def database_record(files: list[ImageFile], config: ColmapConfig, scoring: ScoringConfig,
                    weights_id: str) -> dict:
    """What ``database.db`` is built from (saved as ``database.json``): reused only when this is equal.

    The images (name, SHA-256), the extraction options, the matcher and what fixes its pairs (the pairs
    file's content, the scene graph -- with the network and image size for retrieval), and the seed of
    the geometric verification. Mapping options are not part of it (the mapper reads a copy).
    """
    pairs: object = None
    if config.matcher == "pairs":
        pairs = file_sha256(config.pairs_file)
    elif config.matcher == "scene-graph":
        pairs = {"graph": config.scene_graph}
        if parse_graph(config.scene_graph)[0] == "retrieval":
            pairs.update(weights_id=weights_id, preprocess=asdict(scoring.preprocess))
    return {"version": DATABASE_RECORD_VERSION, "images": [[f.name, f.sha256] for f in files],
            "matcher": config.matcher, "overlap": config.overlap if config.matcher == "sequential" else None,
            "pairs": pairs, "max_image_size": config.max_image_size, "max_num_features": config.max_num_features,
            "camera_mode": config.camera_mode, "seed": config.seed}


def _reusable_database(folder: Path, record: dict) -> bool:
    """Whether ``folder/database.db`` was built from ``record`` (its ``database.json`` says so)."""
    database = folder / DATABASE
    if not database.is_file():
        return False
    try:
        saved = read_json(folder / DATABASE_RECORD, "database record")
    except JsonFileError:
        saved = None
    if saved != json_safe(record):
        why = "records no options" if saved is None else "was built from other images or options"
        log.info("%s %s: extracting and matching again", database, why)
        return False
    log.info("reusing %s (same images and extraction/matching options)", database)
    return True


def _model_summary(recon: Reconstruction) -> list[dict]:
    return [{"folder": c.stats["colmap_model"], "num_images": len(c.images),
             "num_points3D": c.stats["num_points3D"], "images": c.names} for c in recon.components]


def run_colmap(images: str | os.PathLike, out: str | os.PathLike, model: MASt3R, config: ColmapRunConfig,
               progress: bool = True) -> ColmapRunResult:
    """SIFT database, scores of the verified pairs, filtered copy and COLMAP mapping (module docstring).

    A rerun in the same ``out`` reuses ``database.db`` when it was built from the same images and
    extraction/matching options (``database.json``), and, when ``config.weights_id`` is set, the scores
    cached in ``scores.csv.cache`` (an interrupted scoring resumes); to try another tau without the network,
    use :func:`filter_db` with ``scores.csv``. Everything else is rebuilt, replacing the folder's previous
    results (of any command) only when the run succeeds.
    """
    require_pycolmap()
    cfg = config
    layout = OutputLayout(Path(out))
    with staged_output(layout.root, "colmap", RESULTS, manifest=CONFIG) as stage:
        return _run_colmap(images, layout, stage, model, cfg, progress)


def _run_colmap(images: str | os.PathLike, layout: OutputLayout, stage, model: MASt3R, cfg: ColmapRunConfig,
                progress: bool) -> ColmapRunResult:
    timings: dict[str, float] = {}
    with stage_timer("images"):
        files, bad = validate_images(discover_images(images), on_error="skip", preprocess=cfg.scoring.preprocess,
                                     progress=progress)
    names = [f.name for f in files]
    if cfg.colmap.matcher == "pairs":
        read_pairs_file(cfg.colmap.pairs_file, names)  # before anything else
    splat = None
    if cfg.export_splat:
        splat = SplatSource(Path(images), undistort=ModelUndistorter(stage.root, images))
        check_splat_source(splat, names)
    record = database_record(files, cfg.colmap, cfg.scoring, cfg.weights_id)
    if _reusable_database(layout.root, record):
        database = layout.root / DATABASE
        for name in (DATABASE, *(DATABASE + suffix for suffix in (*SIDECARS, "-shm")), DATABASE_RECORD, MATCH_PAIRS):
            stage.keep(name)
    else:
        database = stage.path(DATABASE)
        with stage_timer("colmap_features_matching", timings):
            pairs = _matching_pairs(images, files, cfg.colmap, model, cfg.scoring, progress, layout.root)
            pairs_file = None
            if pairs:
                pairs_file = stage.path(MATCH_PAIRS)
                write_pairs_file(pairs_file, [(names[i], names[j]) for i, j in pairs])
            build_database(images, database, names, cfg.colmap, pairs_file)
            write_json(stage.path(DATABASE_RECORD), record)
    contents = read_database(database)
    if set(contents.names.values()) != set(names):
        raise UserError(f"{database} holds {len(contents.names)} images, not the {len(names)} of {images}: "
                        "delete it (or choose another --out) to extract and match again")
    if not contents.pairs:
        raise NothingFound(f"{database}: no verified image pair (the images do not overlap, or are too few)")

    with stage_timer("scoring", timings):
        cache = None if not cfg.weights_id else ScoreCache.beside(layout.root / SCORES, ScoreCache.producer_id(
            cfg.weights_id, cfg.scoring.preprocess, cfg.scoring.pairwise.autocast))
        scores = score_verified_pairs(images, contents.pairs, model, cfg.scoring, progress, cache)
        write_scores_csv(stage.path(SCORES), scores)
        write_json(stage.path(CONFIG), cfg.to_dict())

    with stage_timer("filter"):
        graph = filter_graph(_edges(contents.pairs, scores), cfg.scoring.tau, min_matches=0, images=names)
        drop = {frozenset((e.image_i, e.image_j)) for e, kept in zip(graph.edges, graph.kept) if not kept}
        filtered = filter_database(database, stage.path(FILTERED_DATABASE), drop)
    kept_edges = [(p.image1, p.image2) for p in filtered.kept]

    with stage_timer("mapping", timings):
        models = map_database(stage.path(FILTERED_DATABASE), images, stage.path(SPARSE), cfg.colmap)
    recon = models_to_reconstruction(models, names, kept_edges, graph.isolated)
    recon.unregistered.update(bad)
    summary = {"images": len(names), "verified_pairs": len(contents.pairs), "kept_pairs": len(filtered.kept),
               "dropped_pairs": len(filtered.dropped), "tau": cfg.scoring.tau,
               "filtered": _models_record(recon, timings["mapping"])}

    unfiltered = None
    if cfg.also_unfiltered:
        with stage_timer("mapping_unfiltered", timings):
            models_u = map_database(database, images, stage.path(UNFILTERED) / SPARSE, cfg.colmap)
        unfiltered = models_to_reconstruction(models_u, names, [(p.image1, p.image2) for p in contents.pairs],
                                              sparse_folder=SPARSE)
        export_reconstruction(unfiltered, stage.path(UNFILTERED), None, sparse_only=True, viewer=cfg.viewer,
                              timings={"mapping": timings["mapping_unfiltered"]}, progress=progress)
        summary["unfiltered"] = _models_record(unfiltered, timings["mapping_unfiltered"])

    export_reconstruction(recon, stage.root, graph.record, sparse_only=True, viewer=cfg.viewer, timings=timings,
                          splat=splat, progress=progress)
    summary["timings"] = timings
    write_json(stage.path(SUMMARY), summary)
    log.info("filtered: %d model(s) %s; %d of %d verified pairs dropped at tau=%g", len(recon.components),
             [len(c.images) for c in recon.components], len(filtered.dropped), len(contents.pairs), cfg.scoring.tau)
    return ColmapRunResult(contents, scores, graph, filtered, recon, unfiltered, summary)


def _models_record(recon: Reconstruction, seconds: float) -> dict:
    """The models of a mapping for ``summary.json``; ``num_registered`` counts images (one image may be in
    several overlapping models), not model memberships."""
    registered = {n for c in recon.components for n in c.names}
    return {"models": _model_summary(recon), "num_registered": len(registered), "mapping_seconds": seconds}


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
        with stage_timer("scoring"):
            computed = score_verified_pairs(images, contents.pairs, model, scoring, progress) if contents.pairs else []
        path = Path(out).with_name(Path(out).stem + ".scores.csv")
        if computed:
            write_scores_csv(path, computed)
        scores = {frozenset((s.image1, s.image2)): s.score for s in computed}
        source = str(path)
    with stage_timer("filter"):
        return filter_database(database, out, decide_pairs(contents.pairs, scores, scoring.tau, source))
