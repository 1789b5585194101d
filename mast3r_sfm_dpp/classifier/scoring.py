"""Scoring pairs with the Doppelgangers++ classifier: the library call behind ``score``.

Each image is encoded once, pairs are batched, both orders of every pair are decoded in one call,
and only the classifier heads run (no 3D/descriptor heads). Threshold convention: a pair is kept iff
``score >= tau`` (higher tau = stricter).
"""
from __future__ import annotations

import csv
import io
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from backbone.inference import PairInference
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.vote import DEFAULT_TAU, VOTE_RULES, keep, softmax_probs, vote_rule
from mast3r_sfm_dpp.classifier.score_cache import ScoreCache
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.sfm.pairwise.stage import autocast_dtype

log = logging.getLogger(__name__)

CSV_COLUMNS = ("image1", "image2", "p_head3_12", "p_head4_12", "p_head3_21", "p_head4_21",
               "score", "branch", "votes_pos", "votes_neg", "keep")
"""Columns of the scores CSV: the two names, the four positive-class probabilities (head3/head4 for
the order image1->image2, then image2->image1), the voted score, the vote branch and counts, and
the decision at tau (1 = kept)."""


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


def score_pairs(images: Sequence[str | os.PathLike | PreprocessedImage], pairs: Sequence[tuple[int, int]],
                model: MASt3R, names: Sequence[str] | None = None, tau: float = DEFAULT_TAU, vote: str = "four",
                batch_size: int = 4, device: str | None = None, autocast: str | None = None,
                preprocess: PreprocessConfig = PreprocessConfig(), progress: bool = True,
                cache: ScoreCache | None = None) -> list[PairScore]:
    """Doppelgangers++ scores of ``pairs`` (index pairs into ``images``), in the given order.

    ``images`` are file paths (prepared with ``preprocess``) or already prepared images. ``vote``:
    'four' (both orders, default) or 'two' (order image1->image2 only). ``device``: None picks cuda,
    then mps, then cpu. ``autocast`` ('bf16'/'fp16', CUDA only) runs encoder/decoder in reduced
    precision; the classifier heads always run in float32. ``cache``: pairs found there are not scored
    again and every newly scored pair is appended to it at once (``images`` must then be paths).
    """
    if vote not in VOTE_RULES:
        raise UserError(f"vote must be one of {VOTE_RULES}, got {vote!r}")
    if not pairs:
        raise UserError("the pair list is empty: nothing to score")
    if not model.has_dg_heads:
        raise UserError("these weights have no Doppelgangers++ classifier heads (plain MASt3R): use dgpp weights")
    names = list(names) if names is not None else [str(getattr(im, "name", im)) for im in images]
    runner = PairInference(model, device=device, batch_size=batch_size, autocast_dtype=autocast_dtype(autocast),
                           progress=False)
    logits = cache.load(images, pairs) if cache is not None else {}
    todo = [tuple(p) for p in pairs if tuple(p) not in logits]
    if logits:
        log.info("score: %d of %d pairs cached, computing %d", len(pairs) - len(todo), len(pairs), len(todo))
    needed = sorted({i for pair in todo for i in pair})
    runner.encode_images({i: _prepared(images[i], preprocess) for i in tqdm(
        needed, desc="encode", unit="img", disable=not progress, leave=False)})
    try:
        for res in tqdm(runner.iter_pairs(todo), total=len(todo), desc="score", unit="pair", disable=not progress):
            logits[(res.i, res.j)] = res.logits.numpy()
            if cache is not None:
                cache.save(res.i, res.j, logits[(res.i, res.j)])
    finally:
        if cache is not None:
            cache.close()
    stacked = np.stack([logits[tuple(p)] for p in pairs])  # (P, 2 orders, 2 heads, 2)
    softmax = softmax_probs(stacked).reshape(len(pairs), 4, 2)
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
    """Scores by unordered pair of names from a CSV with at least ``image1,image2,score`` columns."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise UserError(f"{path}: cannot read scores ({exc.strerror})") from None
    if rows and not {"image1", "image2", "score"} <= set(rows[0]):
        raise UserError(f"{path}: a scores CSV needs the columns image1, image2, score")
    out = {}
    for n, row in enumerate(rows, start=2):
        try:
            out[frozenset((row["image1"], row["image2"]))] = float(row["score"])
        except ValueError:
            raise UserError(f"{path}:{n}: score {row['score']!r} is not a number") from None
    return out
