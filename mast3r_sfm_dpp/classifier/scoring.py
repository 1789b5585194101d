"""Scoring pairs with the Doppelgangers++ classifier: the library call behind ``score`` (:func:`score_pairs`)
and its settings for the scoring commands (:class:`ScoringConfig`).

Each image is encoded once, pairs are batched, both orders of every pair are decoded in one call,
and only the classifier heads run (no 3D/descriptor heads). Threshold convention: a pair is kept iff
``score >= tau`` (higher tau = stricter).
"""
from __future__ import annotations

import csv
import io
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.vote import DEFAULT_TAU, VOTE_RULES, keep, softmax_probs, vote_probs, vote_rule
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.core.checks import (
    check_batch_size,
    check_index_pairs,
    check_sequence,
    check_tau,
    check_type,
)
from mast3r_sfm_dpp.core.config import check_field_types
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.pair_columns import PAIR_COLUMNS, current_names
from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.sfm.pairwise.precision import guarded_runner
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, autocast_dtype

log = logging.getLogger(__name__)

CSV_COLUMNS = (*PAIR_COLUMNS, "votes_pos", "votes_neg", "keep")
"""Columns of the scores CSV: :data:`~mast3r_sfm_dpp.core.pair_columns.PAIR_COLUMNS` (the two names, the four
positive-class probabilities, head3/head4 for the order image1->image2 then image2->image1, the voted score
and the vote branch), the vote counts and the decision at tau (1 = kept); ``scene_graph.csv`` shares them."""


@dataclass(frozen=True)
class PairScore:
    """Classifier result for one unordered pair."""

    image1: str
    image2: str
    probs: np.ndarray
    """(4,) positive-class probabilities ``[head3(1,2), head4(1,2), head3(2,1), head4(2,1)]``."""
    score: float
    branch: str
    votes_pos: int
    votes_neg: int
    keep: bool
    """``score >= tau``."""


@dataclass(frozen=True)
class ScoringConfig:
    """How pairs are scored (``score``, ``colmap``, ``filter-db``): the threshold, the front end and the pairwise
    stage's own scoring fields (``pairwise.vote``, ``batch_size``, ``device``, ``autocast``, ``fast_cpu``; its
    geometry, precision, matching and encoding fields play no part in scoring)."""

    tau: float = DEFAULT_TAU
    """Keep a pair iff its score >= tau (higher = stricter)."""
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    """Network front-end and image size."""
    pairwise: PairwiseConfig = field(default_factory=PairwiseConfig)
    """Vote rule, batch size, device, autocast and fast CPU mode, as in the pairwise stage."""

    def __post_init__(self) -> None:
        check_tau(self.tau)
        check_field_types(self)

    def score(self, images: Sequence[str | os.PathLike | PreprocessedImage], pairs: Sequence[tuple[int, int]],
              model: MASt3R, names: Sequence[str] | None = None, progress: bool = True,
              cache: ScoreCache | None = None) -> list[PairScore]:
        """:func:`score_pairs` with these settings."""
        p = self.pairwise
        return score_pairs(images, pairs, model, names=names, tau=self.tau, vote=p.vote, batch_size=p.batch_size,
                           device=p.device, autocast=p.autocast, preprocess=self.preprocess, progress=progress,
                           cache=cache, fast_cpu=p.fast_cpu)


def score_pairs(images: Sequence[str | os.PathLike | PreprocessedImage], pairs: Sequence[tuple[int, int]],
                model: MASt3R, names: Sequence[str] | None = None, tau: float = DEFAULT_TAU, vote: str = "four",
                batch_size: int = 4, device: str | None = None, autocast: str | None = None,
                preprocess: PreprocessConfig | None = None, progress: bool = True,
                cache: ScoreCache | None = None, fast_cpu: bool = False) -> list[PairScore]:
    """Doppelgangers++ scores of ``pairs`` (index pairs into ``images``), in the given order.

    ``images`` are file paths (prepared with ``preprocess``; None: ``PreprocessConfig()``) or already
    prepared images. ``vote``:
    'four' (both orders, default) or 'two' (order image1->image2 only). ``device``: None picks cuda,
    then mps, then cpu. ``autocast`` ('bf16'/'fp16', CUDA only) runs encoder/decoder in reduced
    precision; the classifier heads always run in float32. ``cache``: pairs found there are not scored
    again and every newly scored pair is appended to it at once (``images`` must then be paths).
    ``fast_cpu``: the opt-in int8 CPU mode behind its accuracy guard (:mod:`mast3r_sfm_dpp.sfm.pairwise.precision`).
    """
    images = check_sequence("images", images, "image paths or prepared images", allow_empty=False)
    for k, image in enumerate(images):
        check_type(f"images[{k}]", image, (str, os.PathLike, PreprocessedImage), "a path or a PreprocessedImage")
    pairs = check_index_pairs("pairs", pairs, len(images))
    check_type("model", model, MASt3R, "a MASt3R network (from mast3r_sfm_dpp.load_network)")
    if names is not None:
        names = check_sequence("names", names, "image names")
        if len(names) != len(images) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"names must be {len(images)} strings (one per image), got {names!r:.80}")
    preprocess = PreprocessConfig() if preprocess is None else preprocess
    check_type("preprocess", preprocess, PreprocessConfig, "a PreprocessConfig or None")
    if vote not in VOTE_RULES:
        raise UserError(f"vote must be one of {VOTE_RULES}, got {vote!r}")
    check_tau(tau)
    check_batch_size(batch_size)
    if not pairs:
        raise UserError("the pair list is empty: nothing to score")
    if not model.has_dg_heads:
        raise UserError("these weights have no Doppelgangers++ classifier heads (plain MASt3R): use dgpp weights")
    names = list(names) if names is not None else [str(getattr(im, "name", im)) for im in images]
    logits = cache.load(images, pairs) if cache is not None else {}
    todo = [tuple(p) for p in pairs if tuple(p) not in logits]
    if logits:
        log.info("score: %d of %d pairs cached, computing %d", len(pairs) - len(todo), len(pairs), len(todo))

    def load(i: int) -> PreprocessedImage:
        return _prepared(images[i], preprocess)

    try:
        if todo:
            runner, _ = guarded_runner(model, load, todo, score=lambda p: vote_probs(p, vote)[0], tau=tau,
                                       device=device, batch_size=batch_size, autocast=autocast_dtype(autocast),
                                       fast_cpu=fast_cpu)
            needed = sorted({i for pair in todo for i in pair} - set(runner.encodings))
            runner.encode_images({i: load(i) for i in progress_bar(needed, enabled=progress, desc="encode", unit="img",
                                                                    leave=False)})
            for res in progress_bar(runner.iter_pairs(todo), enabled=progress, total=len(todo), desc="score",
                                    unit="pair"):
                logits[(res.i, res.j)] = res.logits.numpy()
                if cache is not None:
                    cache.save(res.i, res.j, logits[(res.i, res.j)])
    finally:
        if cache is not None:
            cache.close()
    stacked = np.stack([logits[tuple(p)] for p in pairs])  # (P, 2 orders, 2 heads, 2)
    softmax = softmax_probs(stacked).reshape(len(pairs), 4, 2)
    broken = np.flatnonzero(~np.isfinite(softmax).all(axis=(1, 2)))
    if len(broken):
        i, j = pairs[broken[0]]
        raise UserError(f"the classifier output is not finite for {len(broken)} of {len(pairs)} pairs (e.g. "
                        f"{names[i]} / {names[j]}): damaged weights" + (f" or {autocast} overflow (run without "
                        "autocast)" if autocast else "") + "; no scores written")
    score, branch, pos, neg = vote_rule(softmax, vote)
    return [PairScore(names[i], names[j], softmax[k, :, 1], float(score[k]), str(branch[k]), int(pos[k]),
                      int(neg[k]), bool(keep(score[k], tau))) for k, (i, j) in enumerate(pairs)]


def _prepared(image, preprocess: PreprocessConfig) -> PreprocessedImage:
    return image if isinstance(image, PreprocessedImage) else preprocess.load(image)


def write_scores_csv(path: str | os.PathLike, scores: Sequence[PairScore]) -> None:
    """Write scores (columns :data:`CSV_COLUMNS`) atomically: an interrupted run leaves no partial file."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for s in scores:
        writer.writerow([s.image1, s.image2, *(f"{p:.8g}" for p in s.probs), f"{s.score:.8g}", s.branch,
                         s.votes_pos, s.votes_neg, int(s.keep)])
    atomic_write_bytes(Path(path), lambda f: f.write(buf.getvalue().encode()))


def read_scores_csv(path: str | os.PathLike) -> dict[frozenset, float]:
    """Scores by unordered pair of names from a CSV with at least ``image1,image2,score`` columns (a scores CSV
    or a ``scene_graph.csv``, also with the column names of earlier releases: ``image_i,image_j``).

    Raises:
        UserError: naming the file and line of anything that is not a plain scores table: binary data,
        a missing column, a short row, a score that is not a number in [0, 1], or one pair listed twice
        with different scores.
    """
    out: dict[frozenset, float] = {}
    line_of: dict[frozenset, int] = {}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            if reader.fieldnames is not None:
                reader.fieldnames = current_names(reader.fieldnames)
            if reader.fieldnames is not None and not {"image1", "image2", "score"} <= set(reader.fieldnames):
                raise UserError(f"{path}:1: a scores CSV needs the columns image1, image2, score "
                                f"(found {', '.join(reader.fieldnames)})")
            for row in reader:
                line = reader.line_num
                key, score = _score_row(row, f"{path}:{line}")
                if key in out and out[key] != score:
                    raise UserError(f"{path}:{line}: pair {' / '.join(sorted(key))} has score {score:g} here but "
                                    f"{out[key]:g} on line {line_of[key]}")
                out[key], line_of[key] = score, line
    except OSError as exc:
        raise UserError(f"{path}: cannot read scores ({exc.strerror or exc})") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise UserError(f"{path}: not a text CSV file ({type(exc).__name__}: {exc})") from None
    return out


def _score_row(row: dict, where: str) -> tuple[frozenset, float]:
    """The unordered pair and score of one CSV row (``where`` = 'file:line' for the messages)."""
    values = [row.get(k) for k in ("image1", "image2", "score")]
    if any(v is None or not v.strip() for v in values):
        raise UserError(f"{where}: row too short or empty field (image1, image2 and score are needed)")
    try:
        score = float(values[2])
    except ValueError:
        raise UserError(f"{where}: score {values[2]!r} is not a number") from None
    if not math.isfinite(score) or not 0 <= score <= 1:
        raise UserError(f"{where}: score {values[2]!r} is not in [0, 1]")
    return frozenset(values[:2]), score
