"""Evaluation of Doppelgangers++ weights on labelled pair sets: the paper's metrics, as files.

Every pair is scored with :func:`mast3r_sfm_dpp.classifier.scoring.score_pairs` (the 4-score vote by default,
the 2-score vote as an option), then :mod:`mast3r_sfm_dpp.classifier.metrics` gives AP, ROC AUC, precision at
recall 0.85 and recall at precision 0.99 (rules in that module's docstring) per pair set, plus over
all pairs when several sets are given. Outputs in ``out_dir``:

* ``report.json`` -- the configuration, the weights, and the metrics per subset (and ``all``);
* ``scores.csv`` -- one row per pair: subset, names, label, the four probabilities, score, vote branch;
* ``pr_curve.png``, ``roc_curve.png`` -- one curve per subset (and ``all``).
"""
from __future__ import annotations

import csv
import io
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.classifier import metrics
from mast3r_sfm_dpp.classifier.datasets import PairSet, load_pair_sets
from mast3r_sfm_dpp.classifier.scoring import PairScore, score_pairs
from mast3r_sfm_dpp.core.checks import check_batch_size, check_int
from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import write_json
from mast3r_sfm_dpp.core.timing import stage_timer
from mast3r_sfm_dpp.network import DEFAULT_WEIGHTS, load_network

log = logging.getLogger(__name__)

REPORT_NAME = "report.json"
SCORES_NAME = "scores.csv"
ALL = "all"
"""Name of the pooled entry when several pair sets are evaluated."""


@dataclass(frozen=True)
class EvalConfig:
    """What an evaluation run depends on (stored in ``report.json``)."""

    data: list[str]
    """Pair files (``.npy`` / ``.csv``, see :mod:`mast3r_sfm_dpp.classifier.datasets`); each is one subset."""
    out_dir: str
    """Output folder."""
    image_roots: list[str] = field(default_factory=list)
    """Image folders: none (each pair file's folder), one for all, or one per pair file."""
    weights: str = DEFAULT_WEIGHTS
    """Weights name (``dgpp``, ``dgpp-dg``) or checkpoint path. Default ``dgpp``."""
    vote: str = "four"
    """``'four'`` (both orders x both heads, the paper) or ``'two'`` (order image1->image2 only). Default four."""
    frontend: str = "loader"
    """Image front-end, see :class:`backbone.preprocess.PreprocessConfig`. Default ``'loader'``."""
    size: int = 512
    """Network image size (long side). Default 512."""
    batch_size: int = 4
    """Pairs per decoder call. Default 4."""
    device: str | None = None
    """Compute device; ``None`` (default) = CUDA, then MPS, then CPU."""
    autocast: str | None = None
    """``'bf16'`` / ``'fp16'``: reduced-precision encoder/decoder on CUDA (heads stay float32). Default None."""
    chunk_pairs: int = 512
    """Pairs scored per call: bounds the number of encodings held in memory (an image shared by two chunks
    is encoded twice)."""

    def __post_init__(self) -> None:
        check_batch_size(self.batch_size)
        check_int("chunk_pairs", "pairs scored per call", self.chunk_pairs, 1, 10**7)
        resolve_device(self.device)
        _ = self.preprocess  # validates front-end and size

    @property
    def preprocess(self) -> PreprocessConfig:
        return PreprocessConfig(frontend=self.frontend, size=self.size)


def evaluate(config: EvalConfig, progress: bool = True) -> dict:
    """Score every pair of ``config.data`` and write the report, scores and curves; returns the report.
    ``progress``: the progress bars (weights download, encoding, scoring)."""
    pair_sets = load_pair_sets(config.data, config.image_roots)
    with stage_timer("network"):
        model, weights_id = load_network(config.weights, require_dg_heads=True, progress=progress)
    with stage_timer("scoring"):
        scores = _score_all(pair_sets, model, config, progress)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)

    curves, report_sets = {}, {}
    for s in pair_sets:
        labels = np.array([p.label for p in s.pairs])
        values = np.array([scores[(p.image1, p.image2)].score for p in s.pairs])
        curves[s.name] = (labels, values)
        report_sets[s.name] = metrics.summary(labels, values)
    if len(pair_sets) > 1:
        curves[ALL] = tuple(np.concatenate(parts) for parts in zip(*curves.values()))
        report_sets[ALL] = metrics.summary(*curves[ALL])
    for name, summary in report_sets.items():
        log.info("%s: %s", name, ", ".join(f"{k} {v:.4f}" for k, v in summary.items()
                                            if k in metrics.METRICS and v is not None))

    _write_scores(out / SCORES_NAME, pair_sets, scores)
    plots = metrics.plot_curves(curves, out)
    report = {
        "config": asdict(config),
        "weights_sha256": weights_id,
        "preprocess": config.preprocess.id(),
        "metric_rules": "positive = label 1 (true match); AP step-wise (sklearn); ROC AUC trapezoidal with ties "
                        "1/2; P@R and R@P on the interpolated precision max_{r'>=r} p(r') over the distinct-score "
                        "operating points",
        "subsets": report_sets,
        "files": {"scores": SCORES_NAME, **{p.stem: p.name for p in plots}},
    }
    write_json(out / REPORT_NAME, report)
    return report


def _score_all(pair_sets: list[PairSet], model, config: EvalConfig,
               progress: bool) -> dict[tuple[Path, Path], PairScore]:
    """Score of every distinct ordered pair (image1, image2) of the sets, in chunks of ``chunk_pairs``."""
    ordered = list(dict.fromkeys((p.image1, p.image2) for s in pair_sets for p in s.pairs))
    scores = {}
    for start in range(0, len(ordered), config.chunk_pairs):
        chunk = ordered[start:start + config.chunk_pairs]
        images = list(dict.fromkeys(path for pair in chunk for path in pair))
        index = {path: k for k, path in enumerate(images)}
        results = score_pairs(images, [(index[a], index[b]) for a, b in chunk], model,
                              names=[str(p) for p in images], vote=config.vote, batch_size=config.batch_size,
                              device=config.device, autocast=config.autocast, preprocess=config.preprocess,
                              progress=progress)
        scores.update(zip(chunk, results))
        log.info("scored %d / %d pairs", min(start + config.chunk_pairs, len(ordered)), len(ordered))
    return scores


def _write_scores(path: Path, pair_sets: list[PairSet], scores: dict[tuple[Path, Path], PairScore]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["subset", "image1", "image2", "label", "p_head3_12", "p_head4_12", "p_head3_21",
                     "p_head4_21", "score", "branch"])
    for s in pair_sets:
        root = s.image_root.absolute()
        for p in s.pairs:
            r = scores[(p.image1, p.image2)]
            writer.writerow([s.name, os.path.relpath(p.image1, root), os.path.relpath(p.image2, root), p.label,
                             *(f"{v:.8g}" for v in r.probs), f"{r.score:.8g}", r.branch])
    atomic_write_bytes(path, lambda f: f.write(buf.getvalue().encode()))
