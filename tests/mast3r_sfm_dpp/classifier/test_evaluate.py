"""Evaluation against the reference scores of the tiny checkpoint (manifest-driven), CLI included."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from mast3r_sfm_dpp.classifier.evaluate import (
    REPORT_NAME,
    SCORES_NAME,
    EvalConfig,
    evaluate,
)
from mast3r_sfm_dpp.cli import main as cli_main

TOL = 1e-5  # manifest['tolerance']['logits_scores_abs'] is read below; this is only its fallback

pytestmark = pytest.mark.usefixtures("one_thread")


def _pooled(pos: float, neg: float) -> tuple[float, float]:
    """(AP, ROC AUC) of one positive scored ``pos`` and one negative scored ``neg``, by hand."""
    if pos > neg:
        return 1.0, 1.0
    # tie: a single operating point (P = 1/2, R = 1); pos < neg: (P 0, R 0) then (P 1/2, R 1)
    return 0.5, 0.5 if pos == neg else 0.0


@pytest.fixture(autouse=True)
def _private_weights_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("TQDM_DISABLE", "1")


def _pair_files(tmp_path, case):
    """One file with (p, q) labelled 1 and one with (q, p) labelled 0."""
    pq, qp = tmp_path / "pq.csv", tmp_path / "qp.csv"
    pq.write_text(f"image1,image2,label\n{case['p']},{case['q']},1\n")
    qp.write_text(f"{case['q']},{case['p']},0\n")
    return pq, qp


def _rows(out_dir):
    with open(out_dir / SCORES_NAME, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture
def smallest(tmp_path, reference, manifest):
    """(case, tolerance, its npz, the two pair files) of the smallest reference case: the network's fidelity at
    every size is tested in tests/backbone and tests/heads; here it is the evaluation path around it."""
    case = min(manifest["cases"], key=lambda c: c["size"])
    return (case, manifest.get("tolerance", {}).get("logits_scores_abs", TOL), np.load(reference / case["npz"]),
            *_pair_files(tmp_path, case))


@pytest.mark.slow
def test_four_score_cli_matches_the_reference(tmp_path, reference, smallest, tiny_checkpoint):
    case, tol, ref, pq, qp = smallest
    out = tmp_path / "eval"
    assert cli_main(["evaluate", "--data", str(pq), str(qp), "--image-root", str(reference), "--weights",
                     str(tiny_checkpoint), "--out", str(out), "--size", str(case["size"]), "-q"]) == 0

    rows = _rows(out)
    assert [(r["subset"], r["label"]) for r in rows] == [("pq", "1"), ("qp", "0")]
    assert rows[0]["image1"] == case["p"] and rows[1]["image1"] == case["q"]
    expected = float(ref["score_four_score"])
    for r in rows:  # the 4-score vote does not depend on the order of the pair
        assert abs(float(r["score"]) - expected) <= tol
    softmax = [ref[f"{o}_dg_{h}_softmax"][0, 1] for o in ("pq", "qp") for h in ("head3", "head4")]
    np.testing.assert_allclose([float(rows[0][c]) for c in ("p_head3_12", "p_head4_12", "p_head3_21", "p_head4_21")],
                               softmax, atol=tol)

    report = json.loads((out / REPORT_NAME).read_text())
    subsets = report["subsets"]
    assert set(subsets) == {"pq", "qp", "all"}
    # one positive alone: precision 1 everywhere; one negative alone: recall undefined
    assert subsets["pq"]["ap"] == 1.0 and subsets["pq"]["roc_auc"] is None
    assert subsets["qp"]["ap"] is None and "labelled 1" in subsets["qp"]["notes"]["ap"]
    # pooled: nearly tied scores (the vote's float32 mean may differ in the last bit between the orders)
    ap, auc = _pooled(float(rows[0]["score"]), float(rows[1]["score"]))
    assert subsets["all"]["ap"] == pytest.approx(ap) and subsets["all"]["roc_auc"] == pytest.approx(auc)
    assert subsets["all"]["num_pos"] == 1 and subsets["all"]["num_neg"] == 1
    for name in ("pr_curve.png", "roc_curve.png"):
        with Image.open(out / name) as im:
            assert im.format == "PNG"


@pytest.mark.slow
def test_two_score_vote_matches_the_reference(tmp_path, reference, smallest, tiny_checkpoint):
    case, tol, ref, pq, qp = smallest
    report = evaluate(EvalConfig(data=[str(pq), str(qp)], out_dir=str(tmp_path / "two"), image_roots=[str(reference)],
                                 weights=str(tiny_checkpoint), vote="two", size=case["size"]))
    rows = _rows(tmp_path / "two")
    assert abs(float(rows[0]["score"]) - float(ref["score_two_score_pq"])) <= tol
    assert abs(float(rows[1]["score"]) - float(ref["score_two_score_qp"])) <= tol
    assert report["config"]["vote"] == "two"
    ap, auc = _pooled(float(rows[0]["score"]), float(rows[1]["score"]))
    assert report["subsets"]["all"]["ap"] == pytest.approx(ap)
    assert report["subsets"]["all"]["roc_auc"] == pytest.approx(auc)
