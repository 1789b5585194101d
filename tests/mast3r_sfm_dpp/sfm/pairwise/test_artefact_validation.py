"""Cached artefacts are validated in content: well-formed files with wrong contents are refused
(reported, then recomputed by the stage), and no file can make a load allocate more than a genuine one.

Generated artefacts only (no network): one genuine 48x64 pair with geometry, then one defect per case.
"""
from __future__ import annotations

import io
import json
import logging
import tracemalloc
import zipfile

import numpy as np
import pytest

from mast3r_sfm_dpp.sfm.pairwise.artefact import (
    ArtefactError,
    ArtefactStore,
    PairArtefact,
)

H, W, S, M = 48, 64, 8, 5
KEY = "ab" + "0" * 38


def genuine() -> PairArtefact:
    rng = np.random.default_rng(0)
    g = {"pts_ii": rng.normal(size=(H, W, 3)).astype(np.float16), "conf_ii": 1 + rng.random((H, W), np.float32),
         "pts_jj": rng.normal(size=(H, W, 3)).astype(np.float16), "conf_jj": 1 + rng.random((H, W), np.float32),
         "pts_ji": rng.normal(size=(H // S, W // S, 3)).astype(np.float16),
         "conf_ji": 1 + rng.random((H // S, W // S), np.float32),
         "pts_ij": rng.normal(size=(H // S, W // S, 3)).astype(np.float16),
         "conf_ij": 1 + rng.random((H // S, W // S), np.float32),
         "xy_i": rng.integers(0, [W, H], (M, 2)).astype(np.int32),
         "xy_j": rng.integers(0, [W, H], (M, 2)).astype(np.int32),
         "match_conf": rng.random(M, np.float32)}
    probs = np.array([0.9, 0.8, 0.7, 0.95], np.float32)
    return PairArtefact("a.png", "b.png", "a" * 64, "b" * 64, (H, W), (H, W), probs, 0.9, "max", g, S)


def write_arrays(store: ArtefactStore, arrays: dict[str, np.ndarray]) -> None:
    path = store.path(KEY)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)


def with_meta(arrays: dict, **changes) -> dict:
    meta = json.loads(str(arrays["meta"]))
    for key, value in changes.items():
        if value is None:
            meta.pop(key)
        else:
            meta[key] = value
    return {**arrays, "meta": np.array(json.dumps(meta))}


def test_genuine_round_trip(tmp_path):
    store = ArtefactStore(tmp_path)
    store.save(KEY, genuine())
    art = store.load(KEY)
    assert art.num_matches == M and art.shape_i == (H, W)
    np.testing.assert_array_equal(art.geometry["xy_j"], genuine().geometry["xy_j"])


def _defects() -> dict[str, dict]:
    a = genuine().to_arrays()
    g = genuine().geometry
    return {
        "meta missing": {k: v for k, v in a.items() if k != "meta"},
        "meta not JSON": {**a, "meta": np.array("{not json")},
        "meta not a string": {**a, "meta": np.zeros(3)},
        "meta lacks shape_j": with_meta(a, shape_j=None),
        "meta lacks has_geometry": with_meta(a, has_geometry=None),
        "shape is a string": with_meta(a, shape_i="48x64"),
        "shape has 3 values": with_meta(a, shape_i=[48, 64, 3]),
        "shape too large": with_meta(a, shape_i=[10**6, 64]),
        "has_geometry is a string": with_meta(a, has_geometry="yes"),
        "score is a string": with_meta(a, score="high"),
        "image name is a number": with_meta(a, image_i=7),
        "stride is zero": with_meta(a, partner_stride=0),
        "producer is a list": with_meta(a, producer=[1]),
        "other version": with_meta(a, format_version=99),
        "probs of 3": {**a, "probs": np.array([0.5, 0.5, 0.5], np.float32)},
        "probs are ints": {**a, "probs": np.array([1, 0, 1, 0])},
        "probs out of range": {**a, "probs": np.array([0.5, 1.5, 0.5, 0.5], np.float32)},
        "probs partly NaN": {**a, "probs": np.array([0.5, np.nan, 0.5, 0.5], np.float32)},
        "points wrong shape": {**a, "pts_ii": g["pts_ii"][:, :10]},
        "points are ints": {**a, "pts_jj": g["pts_jj"].astype(np.int32)},
        "points non-finite": {**a, "pts_ij": np.full_like(g["pts_ij"], np.inf)},
        "confidence NaN": {**a, "conf_ii": np.full_like(g["conf_ii"], np.nan)},
        "confidence below 1": {**a, "conf_jj": np.zeros_like(g["conf_jj"])},
        "matches inconsistent": {**a, "xy_j": g["xy_j"][:2]},
        "match confidence 0-d": {**a, "match_conf": np.float32(1.0)},
        "matches are floats": {**a, "xy_i": g["xy_i"].astype(np.float32)},
        "match outside image": {**a, "xy_i": np.full_like(g["xy_i"], W)},
        "match confidence NaN": {**a, "match_conf": np.full(M, np.nan, np.float32)},
        "geometry member missing": {k: v for k, v in a.items() if k != "conf_ji"},
        "object array": {**a, "probs": np.array([None, 1, 2, 3], dtype=object)},
    }


@pytest.mark.parametrize("defect", sorted(_defects()))
def test_wrong_contents_are_refused_and_recomputed(defect, tmp_path, caplog):
    store = ArtefactStore(tmp_path)
    arrays = _defects()[defect]
    if defect == "object array":  # np.savez would pickle it: write the member by hand
        path = store.path(KEY)
        path.parent.mkdir(parents=True)
        with zipfile.ZipFile(path, "w") as zf:
            for name, value in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, value, allow_pickle=True)
                zf.writestr(f"{name}.npy", buf.getvalue())
    else:
        write_arrays(store, arrays)
    with pytest.raises(ArtefactError, match=str(store.path(KEY))):
        store.load(KEY)
    with caplog.at_level(logging.WARNING):
        assert store.load_valid(KEY, "a" * 64, "b" * 64, need_geometry=False) is None  # -> recomputed
    assert "recomputing pair" in caplog.text


def test_declared_size_far_beyond_the_shapes(tmp_path):
    """A deflated member of 64 MB (a few KB on disk) is refused from the zip directory, before reading."""
    store = ArtefactStore(tmp_path)
    arrays = genuine().to_arrays()
    path = store.path(KEY)
    path.parent.mkdir(parents=True)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, value in {**arrays, "pts_ii": np.zeros((4096, 4096), np.float32)}.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, value, allow_pickle=False)
            zf.writestr(f"{name}.npy", buf.getvalue())
    assert path.stat().st_size < 1 << 20
    tracemalloc.start()
    with pytest.raises(ArtefactError, match="declares"):
        store.load(KEY)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20, f"loading allocated {peak / 1e6:.0f} MB"


def test_header_claiming_a_huge_shape(tmp_path):
    """A member whose .npy header claims (100000, 100000, 3) but holds a few bytes is refused unread."""
    store = ArtefactStore(tmp_path)
    arrays = genuine().to_arrays()
    path = store.path(KEY)
    path.parent.mkdir(parents=True)
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f2", "fortran_order": False,
                                                  "shape": (100000, 100000, 3)})
    with zipfile.ZipFile(path, "w") as zf:
        for name, value in arrays.items():
            if name == "pts_ii":
                zf.writestr("pts_ii.npy", header.getvalue() + b"\x00" * 64)
                continue
            buf = io.BytesIO()
            np.lib.format.write_array(buf, value)
            zf.writestr(f"{name}.npy", buf.getvalue())
    tracemalloc.start()
    with pytest.raises(ArtefactError, match="header says"):
        store.load(KEY)
    assert tracemalloc.get_traced_memory()[1] < 8 << 20
    tracemalloc.stop()


def test_not_a_zip(tmp_path):
    store = ArtefactStore(tmp_path)
    store.path(KEY).parent.mkdir(parents=True)
    store.path(KEY).write_bytes(b"PK\x03\x04" + b"\x00" * 100)
    assert store.load_valid(KEY, "a" * 64, "b" * 64, need_geometry=False) is None
