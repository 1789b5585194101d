"""The paper's classification metrics for doppelganger pair scores, and their curve plots.

Positive class = label 1 ("true match / same surface"); ``scores`` are the positive-class pair
scores (higher = more likely a true match), as produced by the vote rules in :mod:`heads.vote`.

Exact rules implemented (scikit-learn conventions, which the authors' evaluation follows):

* **Operating points**: one per *distinct* score value ``t`` (ties are never split): predictions
  with ``score >= t`` are called positive. For each point ``precision = TP / (TP + FP)`` and
  ``recall = TP / P``.
* **AP** (step-wise, no interpolation): ``AP = sum_n (R_n - R_{n-1}) * P_n`` over the operating
  points in order of decreasing threshold, with ``R_0 = 0`` (``sklearn.metrics.average_precision_score``).
* **ROC AUC**: trapezoidal area under (FPR, TPR) through the operating points plus (0, 0); equal to
  the Mann-Whitney probability that a random positive outscores a random negative, ties counting 1/2.
* **Precision at recall r** uses the interpolated precision ``p_interp(r) = max_{r' >= r} p(r')``
  over the operating points, i.e. the best precision of any threshold reaching recall ``>= r``.
* **Recall at precision p**: the largest recall ``r`` with ``p_interp(r) >= p``, which equals the
  largest recall of an operating point whose precision is ``>= p``; 0.0 when no threshold reaches
  precision ``p``.

Degenerate inputs (documented, tested):

* empty input, NaN/inf scores, labels other than 0/1, length mismatch -> :class:`MetricError`;
* **no positive** (all labels 0): recall is 0/0, so AP, P@R and R@P raise :class:`MetricError`;
* **no negative** (all labels 1): precision is 1 at every threshold, so AP = P@R = R@P = 1.0;
* ROC AUC needs both classes; with one class missing it raises :class:`MetricError`.

:func:`summary` collects all four and reports an undefined metric as ``None`` plus a reason.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError

log = logging.getLogger(__name__)

PRECISION_AT_RECALL = 0.85
"""Recall level of the paper's "precision at recall" column."""
RECALL_AT_PRECISION = 0.99
"""Precision level of the paper's "recall at precision" column."""


class MetricError(UserError):
    """A metric that is undefined for the given labels/scores (e.g. no positive pair)."""


@dataclass(frozen=True)
class Curve:
    """Operating points at the distinct score values, thresholds decreasing.

    All arrays have shape ``(T,)`` with ``T`` the number of distinct scores.
    """

    thresholds: np.ndarray
    """Distinct score values, decreasing; a pair is called positive iff ``score >= threshold``."""
    tp: np.ndarray
    """True positives at each threshold (int64)."""
    fp: np.ndarray
    """False positives at each threshold (int64)."""
    num_pos: int
    """Number of pairs labelled 1."""
    num_neg: int
    """Number of pairs labelled 0."""

    @property
    def precision(self) -> np.ndarray:
        return self.tp / (self.tp + self.fp)

    @property
    def recall(self) -> np.ndarray:
        if self.num_pos == 0:
            raise MetricError("recall is undefined: no pair is labelled 1 (true match)")
        return self.tp / self.num_pos

    @property
    def fpr(self) -> np.ndarray:
        if self.num_neg == 0:
            raise MetricError("false-positive rate is undefined: no pair is labelled 0 (doppelganger)")
        return self.fp / self.num_neg


def _validate(labels, scores) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(labels)
    s = np.asarray(scores, dtype=np.float64)
    if y.ndim != 1 or s.ndim != 1 or len(y) != len(s):
        raise MetricError(f"labels and scores must be 1-D of equal length, got shapes {y.shape} and {s.shape}")
    if len(y) == 0:
        raise MetricError("no pairs to evaluate")
    if not np.all(np.isfinite(s)):
        raise MetricError(f"{int((~np.isfinite(s)).sum())} scores are NaN or infinite")
    if not np.all((y == 0) | (y == 1)):
        bad = sorted({v.item() for v in y[(y != 0) & (y != 1)]})[:5]
        raise MetricError(f"labels must be 0 (doppelganger) or 1 (true match); found {bad}")
    return y.astype(np.int64), s


def operating_points(labels, scores) -> Curve:
    """Counts at every distinct score threshold (ties grouped), thresholds decreasing.

    ``labels (P,)`` in {0, 1}, ``scores (P,)`` finite.
    """
    y, s = _validate(labels, scores)
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last_of_group = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]
    tp = np.cumsum(y)[last_of_group]
    fp = (last_of_group + 1) - tp
    return Curve(thresholds=s[last_of_group], tp=tp, fp=fp, num_pos=int(y.sum()), num_neg=int(len(y) - y.sum()))


def average_precision(labels, scores) -> float:
    """Step-wise AP ``sum_n (R_n - R_{n-1}) P_n`` (scikit-learn's rule, no interpolation)."""
    c = operating_points(labels, scores)
    recall = c.recall
    return float(np.sum(np.diff(np.r_[0.0, recall]) * c.precision))


def roc_auc(labels, scores) -> float:
    """Area under the ROC curve (trapezoids; ties count 1/2). Needs both classes."""
    c = operating_points(labels, scores)
    if c.num_pos == 0 or c.num_neg == 0:
        missing = "1 (true match)" if c.num_pos == 0 else "0 (doppelganger)"
        raise MetricError(f"ROC AUC is undefined: no pair is labelled {missing}")
    tpr, fpr = np.r_[0.0, c.recall], np.r_[0.0, c.fpr]
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))


def precision_at_recall(labels, scores, recall: float = PRECISION_AT_RECALL) -> float:
    """Interpolated precision ``max_{r' >= recall} p(r')`` over the operating points."""
    c = operating_points(labels, scores)
    reached = c.recall >= recall - 1e-12
    # the lowest threshold always reaches recall 1, so ``reached`` is never empty for recall <= 1
    return float(c.precision[reached].max())


def recall_at_precision(labels, scores, precision: float = RECALL_AT_PRECISION) -> float:
    """Largest recall whose interpolated precision is ``>= precision`` (0.0 if none)."""
    c = operating_points(labels, scores)
    recall = c.recall
    ok = c.precision >= precision - 1e-12
    return float(recall[ok].max()) if ok.any() else 0.0


METRICS = {
    "ap": average_precision,
    "roc_auc": roc_auc,
    f"precision_at_recall_{PRECISION_AT_RECALL:g}": precision_at_recall,
    f"recall_at_precision_{RECALL_AT_PRECISION:g}": recall_at_precision,
}
"""Report name -> metric function ``(labels, scores) -> float``."""


def summary(labels, scores) -> dict:
    """All metrics of :data:`METRICS` plus counts; undefined ones are ``None`` with a reason in ``notes``."""
    y, _ = _validate(labels, scores)
    out: dict = {"num_pairs": int(len(y)), "num_pos": int(y.sum()), "num_neg": int(len(y) - y.sum())}
    notes = {}
    for name, fn in METRICS.items():
        try:
            out[name] = fn(labels, scores)
        except MetricError as exc:
            out[name] = None
            notes[name] = str(exc)
    if notes:
        out["notes"] = notes
    return out


def plot_curves(curves: dict[str, tuple[np.ndarray, np.ndarray]], out_dir: Path) -> list[Path]:
    """Write ``pr_curve.png`` and ``roc_curve.png`` for ``{name: (labels, scores)}`` into ``out_dir``.

    Subsets whose curve is undefined (a missing class) are left out of that plot, with a log line.
    """
    from matplotlib.figure import Figure  # no pyplot: no global backend or figure state

    from mast3r_sfm_dpp.core.files import atomic_write_bytes

    out_dir = Path(out_dir)
    written = []
    for kind in ("pr", "roc"):
        fig = Figure(figsize=(5, 5), dpi=100)
        ax = fig.subplots()
        for name, (labels, scores) in curves.items():
            c = operating_points(labels, scores)
            try:
                if kind == "pr":
                    # precision P_n holds on (R_{n-1}, R_n]: the area under the steps is the AP
                    ax.step(np.r_[0.0, c.recall], np.r_[c.precision[:1], c.precision], where="pre",
                            label=f"{name} (AP {average_precision(labels, scores):.3f})")
                else:
                    ax.plot(np.r_[0.0, c.fpr], np.r_[0.0, c.recall],
                            label=f"{name} (AUC {roc_auc(labels, scores):.3f})")
            except MetricError as exc:
                log.warning("%s curve of %s left out: %s", kind.upper(), name, exc)
        if kind == "pr":
            ax.set(xlabel="recall", ylabel="precision", title="Precision-recall (positive = true match)")
        else:
            ax.plot([0, 1], [0, 1], color="0.7", linestyle=":", linewidth=1)
            ax.set(xlabel="false-positive rate", ylabel="true-positive rate", title="ROC")
        ax.set(xlim=(0, 1), ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower left" if kind == "pr" else "lower right", fontsize=8)
        path = out_dir / f"{kind}_curve.png"
        atomic_write_bytes(path, lambda f, fig=fig: fig.savefig(f, format="png"))
        written.append(path)
    return written
