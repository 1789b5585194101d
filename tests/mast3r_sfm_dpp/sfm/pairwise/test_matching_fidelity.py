"""Reciprocal-NN matching against the official matches of every case of the reference manifest.

For each case whose ``.npz`` holds ``nn_frnn_xy1``/``nn_frnn_xy2`` (official ``fast_reciprocal_NNs``) and
``nn_corres_*`` (official ``extract_correspondences_nonsym``), the matching is recomputed from the ``pq``
descriptors (view 1 = p, view 2 = q):

* stored at full resolution (``pq_view1_desc`` with the image's H x W): used directly;
* stored subsampled only (``*_s2`` keys): the tiny checkpoint is run on ``img_p``/``img_q`` and its own
  descriptors are used, after checking them against the stored subsampled ones.

Match sets are compared as ``(x1, y1, x2, y2)`` tuples: ``|common| / max(|ours|, |ref|)`` must reach
``manifest['tolerance']['match_overlap_min']``; confidences on common pairs within
``dense_rel_to_max`` of the maximum; the count with conf >= 1.001 (the SfM export's threshold) as in
``results.json`` when it lists it.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from mast3r_sfm_dpp.sfm.pairwise.matching import (
    extract_correspondences,
    fast_reciprocal_nn,
)

EXPORT_CONF_THR = 1.001


@dataclass
class CaseResult:
    """Our matches of one case next to the reference, or why the case could not run."""

    name: str
    size: int
    ref: dict[str, np.ndarray] | None = None
    frnn: tuple[np.ndarray, np.ndarray] | None = None
    corres: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    skipped: str = ""


def _network_descriptors(reference, manifest, z) -> tuple[torch.Tensor, ...]:
    """pq descriptors (H,W,d) x2 and desc_conf (H,W) x2 of the tiny checkpoint, checked against the ``_s2`` keys."""
    try:
        from backbone.checkpoint import load_model
    except ImportError as exc:
        pytest.skip(f"needs the network (backbone.checkpoint.load_model) for subsampled cases: {exc}")
    model = load_model(reference / manifest["checkpoint"])
    img_p, img_q = torch.from_numpy(z["img_p"]), torch.from_numpy(z["img_q"])
    shape_p, shape_q = torch.from_numpy(z["true_shape_p"]), torch.from_numpy(z["true_shape_q"])
    with torch.inference_mode():
        tokens_p, pos_p = model.encode(img_p, shape_p)
        tokens_q, pos_q = model.encode(img_q, shape_q)
        list1, list2 = model.decode(tokens_p, pos_p, tokens_q, pos_q)
        view1 = model.head_3d(1, list1, tuple(img_p.shape[-2:]))
        view2 = model.head_3d(2, list2, tuple(img_q.shape[-2:]))
    out = (view1["desc"][0], view2["desc"][0], view1["desc_conf"][0], view2["desc_conf"][0])
    names = ("pq_view1_desc", "pq_view2_desc", "pq_view1_desc_conf", "pq_view2_desc_conf")
    tol = manifest["tolerance"]["dense_rel_to_max"]
    for ours, name in zip(out, names):
        step, key = next(((s, f"{name}_s{s}") for s in range(2, 9) if f"{name}_s{s}" in z.files), (None, None))
        if key is not None:
            ref = z[key][0]
            err = np.abs(ours[::step, ::step].numpy() - ref).max()
            assert err <= tol * np.abs(ref).max(), (
                f"network {name} differs from the reference by {err:.3g} (backbone fidelity problem, "
                "see tests/backbone/test_network_fidelity.py); matches would not be comparable")
    return out


def _descriptors(reference, manifest, z) -> tuple[torch.Tensor, ...]:
    height, width = z["img_p"].shape[-2:]
    full = ("pq_view1_desc", "pq_view2_desc", "pq_view1_desc_conf", "pq_view2_desc_conf")
    if all(k in z.files for k in full) and z["pq_view1_desc"].shape[1:3] == (height, width):
        return tuple(torch.from_numpy(z[k][0]) for k in full)
    return _network_descriptors(reference, manifest, z)


@pytest.fixture(scope="module")
def results(reference, manifest) -> list[CaseResult]:
    out = []
    for case in manifest["cases"]:
        res = CaseResult(case["name"], case["size"])
        out.append(res)
        with np.load(reference / case["npz"]) as z:
            if "nn_frnn_xy1" not in z.files:
                res.skipped = "no nn_frnn_* keys"
                continue
            res.ref = {k: z[k] for k in z.files if k.startswith("nn_")}
            try:
                d1, d2, c1, c2 = _descriptors(reference, manifest, z)
            except pytest.skip.Exception as exc:
                res.skipped = str(exc)
                continue
        res.frnn = tuple(a.numpy() for a in fast_reciprocal_nn(d1, d2, subsample=8, max_iter=10, block_size=8192))
        res.corres = tuple(a.numpy() for a in extract_correspondences(d1, d2, c1, c2, subsample=8, pixel_tol=5))
    return out


def _ran(results: list[CaseResult]) -> list[CaseResult]:
    ran = [r for r in results if r.frnn is not None]
    if not ran:
        pytest.skip("no case could be matched: " + "; ".join(f"{r.name}: {r.skipped}" for r in results))
    return ran


def _tuples(xy1: np.ndarray, xy2: np.ndarray) -> dict[tuple[int, ...], int]:
    """(x1, y1, x2, y2) -> row."""
    return {tuple(row): i for i, row in enumerate(np.concatenate([xy1, xy2], axis=1).astype(np.int64).tolist())}


def _overlap(ours: dict, ref: dict) -> float:
    return len(ours.keys() & ref.keys()) / max(len(ours), len(ref), 1)


@pytest.mark.slow
def test_fast_reciprocal_nn_matches_reference(results, manifest):
    need = manifest["tolerance"]["match_overlap_min"]
    for r in _ran(results):
        ours, ref = _tuples(*r.frnn), _tuples(r.ref["nn_frnn_xy1"], r.ref["nn_frnn_xy2"])
        assert _overlap(ours, ref) >= need, f"{r.name}: overlap {_overlap(ours, ref):.4f} ({len(ours)} vs {len(ref)})"
        assert r.frnn[0].dtype == np.int64 and r.frnn[1].dtype == np.int64
        index1 = r.frnn[0][:, 1] * 10**6 + r.frnn[0][:, 0]
        assert np.all(np.diff(index1) > 0), f"{r.name}: not sorted by pixel index in image 1"


def test_correspondences_match_reference(results, manifest):
    need = manifest["tolerance"]["match_overlap_min"]
    tol = manifest["tolerance"]["dense_rel_to_max"]
    for r in _ran(results):
        ours = _tuples(r.corres[0], r.corres[1])
        ref = _tuples(r.ref["nn_corres_xy1"], r.ref["nn_corres_xy2"])
        assert _overlap(ours, ref) >= need, f"{r.name}: overlap {_overlap(ours, ref):.4f} ({len(ours)} vs {len(ref)})"
        common = sorted(ours.keys() & ref.keys())
        ours_conf = r.corres[2][[ours[k] for k in common]]
        ref_conf = r.ref["nn_corres_conf"][[ref[k] for k in common]]
        err = np.abs(ours_conf - ref_conf).max()
        assert err <= tol * np.abs(ref_conf).max(), f"{r.name}: confidence differs by {err:.3g}"


def test_export_threshold_count_matches_results_json(results, reference, manifest):
    counts = json.loads((reference / "results.json").read_text()).get("match_counts", {})
    key = f"corres_conf_ge_{EXPORT_CONF_THR}"
    checked = 0
    for r in _ran(results):
        # keyed by case name, else by size (results.json of the default set), as the score keys in tests/heads
        expected = counts.get(r.name, counts.get(str(r.size), {})).get(key)
        if expected is None:
            continue
        assert int((r.ref["nn_corres_conf"] >= EXPORT_CONF_THR).sum()) == expected, \
            f"{r.name}: results.json inconsistent"
        slack = math.ceil((1 - manifest["tolerance"]["match_overlap_min"]) * expected)
        ours = int((r.corres[2] >= EXPORT_CONF_THR).sum())
        assert abs(ours - expected) <= slack, \
            f"{r.name}: {ours} matches with conf >= {EXPORT_CONF_THR}, expected {expected}"
        checked += 1
    if not checked:
        pytest.skip(f"results.json lists no '{key}' count for the cases that ran")


def test_every_case_with_matches_ran(results):
    """Every case that holds official matches was matched (a case that could not run is a failure, not a skip)."""
    if not any(r.ref is not None for r in results):
        pytest.skip("no case of this reference set holds nn_* matches")
    missing = [f"{r.name}: {r.skipped}" for r in results if r.ref is not None and r.frnn is None]
    assert not missing, "cases with official matches not checked: " + "; ".join(missing)
