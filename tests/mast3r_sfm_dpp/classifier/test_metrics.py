"""The paper's metrics against hand-computed values and scikit-learn (test-only dependency)."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.classifier import metrics as M

sklearn_metrics = pytest.importorskip("sklearn.metrics")


def test_hand_made_case():
    # thresholds .9 .8 .7 .1 -> (P, R) = (1, .5) (.5, .5) (2/3, 1) (.5, 1)
    y, s = [1, 0, 1, 0], [0.9, 0.8, 0.7, 0.1]
    assert M.average_precision(y, s) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert M.roc_auc(y, s) == pytest.approx(3 / 4)
    assert M.precision_at_recall(y, s, 0.85) == pytest.approx(2 / 3)
    assert M.recall_at_precision(y, s, 0.99) == pytest.approx(0.5)


def test_ties_are_one_operating_point_whatever_the_input_order():
    # the tie at 0.5 holds one positive and one negative: (P, R) = (.5, .5), then (2/3, 1)
    y, s = np.array([1, 0, 1]), np.array([0.5, 0.5, 0.2])
    expected_ap = 0.5 * 0.5 + 0.5 * 2 / 3
    expected_auc = (0.5 + 0.0) / 2  # the tied positive counts 1/2, the other positive loses
    for order in ([0, 1, 2], [1, 0, 2], [2, 1, 0]):
        assert M.average_precision(y[order], s[order]) == pytest.approx(expected_ap)
        assert M.roc_auc(y[order], s[order]) == pytest.approx(expected_auc)
    curve = M.operating_points(y, s)
    np.testing.assert_array_equal(curve.thresholds, [0.5, 0.2])
    np.testing.assert_array_equal(curve.tp, [1, 2])
    np.testing.assert_array_equal(curve.fp, [1, 1])


def test_all_tied_scores():
    y, s = [1, 0, 0, 1, 1], [0.3] * 5
    assert M.average_precision(y, s) == pytest.approx(3 / 5)  # a single point: P = 3/5 at R = 1
    assert M.roc_auc(y, s) == pytest.approx(0.5)
    assert M.precision_at_recall(y, s) == pytest.approx(3 / 5)
    assert M.recall_at_precision(y, s) == 0.0


def test_precision_at_recall_uses_the_interpolated_precision():
    # ranked labels: 16 positives, 3 negatives, 1 positive (R = .85, P = .85), 3 positives (R = 1, P = 20/23)
    labels = [1] * 16 + [0] * 3 + [1] + [1] * 3
    scores = np.linspace(1.0, 0.0, len(labels))
    assert M.precision_at_recall(labels, scores, 0.85) == pytest.approx(20 / 23)
    # at recall .8 the best precision is the 16/16 point
    assert M.precision_at_recall(labels, scores, 0.8) == pytest.approx(1.0)


def test_recall_at_precision_uses_the_interpolated_precision():
    # 100 positives, 1 negative (P = 100/101 >= .99), 50 positives (R = 1, P = 150/151)
    labels = [1] * 100 + [0] + [1] * 50
    scores = np.linspace(1.0, 0.0, len(labels))
    assert M.recall_at_precision(labels, scores, 0.99) == pytest.approx(1.0)
    # 100 positives, 5 negatives, 50 positives: P = 150/155 < .99 at the end -> R = 100/150
    labels = [1] * 100 + [0] * 5 + [1] * 50
    scores = np.linspace(1.0, 0.0, len(labels))
    assert M.recall_at_precision(labels, scores, 0.99) == pytest.approx(100 / 150)
    # a negative on top and never precision .99 -> 0
    assert M.recall_at_precision([0, 1, 1], [0.9, 0.5, 0.4], 0.99) == 0.0


def test_perfect_and_inverted_rankings():
    y = [1, 1, 1, 0, 0]
    s = [0.9, 0.8, 0.7, 0.2, 0.1]
    assert M.average_precision(y, s) == 1.0
    assert M.roc_auc(y, s) == 1.0
    assert M.precision_at_recall(y, s) == 1.0
    assert M.recall_at_precision(y, s) == 1.0
    inverted = [1 - v for v in s]
    assert M.roc_auc(y, inverted) == 0.0
    # positives ranked after both negatives: P = 1/3, 2/4, 3/5 at R = 1/3, 2/3, 1
    assert M.average_precision(y, inverted) == pytest.approx((1 / 3 + 2 / 4 + 3 / 5) / 3)


@pytest.mark.parametrize("seed", range(5))
def test_against_scikit_learn_with_ties(seed):
    rng = np.random.default_rng(seed)
    n = 300
    y = rng.integers(0, 2, n)
    s = np.round(rng.random(n) * 0.5 + 0.4 * y, 1)  # coarse rounding -> many ties
    assert M.average_precision(y, s) == pytest.approx(sklearn_metrics.average_precision_score(y, s), abs=1e-12)
    assert M.roc_auc(y, s) == pytest.approx(sklearn_metrics.roc_auc_score(y, s), abs=1e-12)
    # the interpolated P@R / R@P against scikit-learn's precision_recall_curve
    p, r, _ = sklearn_metrics.precision_recall_curve(y, s)
    assert M.precision_at_recall(y, s, 0.85) == pytest.approx(p[r >= 0.85].max())
    assert M.recall_at_precision(y, s, 0.99) == pytest.approx(r[p >= 0.99].max() if (p >= 0.99).any() else 0.0)


def test_all_positive_is_defined_except_roc_auc():
    y, s = [1, 1, 1], [0.2, 0.9, 0.5]
    assert M.average_precision(y, s) == 1.0
    assert sklearn_metrics.average_precision_score(y, s) == 1.0
    assert M.precision_at_recall(y, s) == 1.0
    assert M.recall_at_precision(y, s) == 1.0
    with pytest.raises(M.MetricError, match="labelled 0"):
        M.roc_auc(y, s)
    out = M.summary(y, s)
    assert out["ap"] == 1.0 and out["roc_auc"] is None and "roc_auc" in out["notes"]
    assert (out["num_pos"], out["num_neg"]) == (3, 0)


def test_all_negative_is_a_clear_error():
    y, s = [0, 0], [0.2, 0.9]
    for fn in (M.average_precision, M.roc_auc, M.precision_at_recall, M.recall_at_precision):
        with pytest.raises(M.MetricError, match="labelled 1"):
            fn(y, s)
    out = M.summary(y, s)
    assert all(out[name] is None for name in M.METRICS)


@pytest.mark.parametrize("labels, scores, message", [
    ([], [], "no pairs"),
    ([1, 0], [0.5], "equal length"),
    ([1, 2], [0.5, 0.4], "labels must be 0"),
    ([1, 0], [float("nan"), 0.4], "NaN"),
])
def test_bad_inputs(labels, scores, message):
    with pytest.raises(M.MetricError, match=message):
        M.average_precision(labels, scores)


def test_curve_pngs(tmp_path):
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 50)
    s = rng.random(50) * 0.5 + 0.5 * y
    paths = M.plot_curves({"a": (y, s), "all positive": (np.ones(5, int), rng.random(5))}, tmp_path)
    assert [p.name for p in paths] == ["pr_curve.png", "roc_curve.png"]
    for p in paths:
        with Image.open(p) as im:
            assert im.format == "PNG" and im.size == (500, 500)
    assert not list(tmp_path.glob(".*.tmp"))
