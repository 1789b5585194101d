"""Graph filtering at tau, connected components, isolated-image reasons and the scene-graph record."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.filter import Edge, SceneGraphRecord, filter_graph
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact


def test_keep_iff_score_at_least_tau():
    tau = 0.8
    below = np.nextafter(tau, 0.0)
    g = filter_graph([("a", "b", tau), ("c", "d", below), ("e", "f", 0.95)], tau=tau)
    assert g.kept == [True, False, True]
    assert g.record.edges[1].reason.startswith("doppelganger filter")
    assert g.components == [["a", "b"], ["e", "f"]]


def test_nan_score_kept_only_without_filter():
    on = filter_graph([("a", "b", math.nan)])
    off = filter_graph([("a", "b", math.nan)], filter_enabled=False)
    assert on.kept == [False] and "NaN" in on.record.edges[0].reason
    assert off.kept == [True] and off.components == [["a", "b"]]


def test_filter_disabled_keeps_low_scores_but_not_empty_pairs():
    g = filter_graph([("a", "b", 0.1, 100), ("b", "c", 0.95, 0)], filter_enabled=False)
    assert g.kept == [True, False]
    assert g.isolated == {"c": "no pair with matches"}


def test_min_matches_threshold():
    g = filter_graph([("a", "b", 0.9, 15), ("c", "d", 0.9, 16), ("e", "f", 0.9)], min_matches=16)
    assert g.kept == [False, True, True]  # unknown count (None) is never dropped for it
    assert g.record.edges[0].reason == "too few matches (15 < 16)"


def test_components_largest_first_ties_by_first_name():
    edges = [("x", "y", 0.9), ("b", "c", 0.9), ("p", "q", 0.9), ("q", "r", 0.9), ("a", "z", 0.9)]
    g = filter_graph(edges)
    assert g.components == [["p", "q", "r"], ["a", "z"], ["b", "c"], ["x", "y"]]
    assert sorted(g.component_edges(0)) == [2, 3]


def test_isolated_reasons():
    edges = [("a", "b", 0.9, 50), ("a", "c", 0.42, 50), ("c", "d", 0.3, 50), ("a", "e", 0.9, 0),
             ("f", "a", 0.1, 0)]
    g = filter_graph(edges, images=["a", "b", "c", "d", "e", "f", "lonely"])
    assert g.components == [["a", "b"]]
    assert g.isolated["c"] == "all edges dropped by the doppelganger filter (best score 0.42)"
    assert g.isolated["d"] == "all edges dropped by the doppelganger filter (best score 0.30)"
    assert g.isolated["e"] == "no pair with matches"
    assert g.isolated["lonely"] == "in no evaluated pair"
    assert g.isolated["f"].startswith("all edges dropped by the doppelganger filter")


def test_duplicate_and_self_pairs():
    g = filter_graph([("a", "b", 0.9), ("b", "a", 0.9), ("c", "c", 0.9)])
    assert g.kept == [True, False, False]
    assert [e.reason for e in g.record.edges[1:]] == ["duplicate pair", "self pair"]


def test_artefacts_as_edges():
    geo = {"xy_i": np.zeros((20, 2), np.int32), "xy_j": np.zeros((20, 2), np.int32),
           "match_conf": np.ones(20, np.float32)}
    art = PairArtefact("i.png", "j.png", "h1", "h2", (8, 8), (8, 8), np.array([0.9, 0.8, 0.7, 0.6]), 0.85, "max",
                       geometry=geo)
    scored_only = PairArtefact("i.png", "k.png", "h1", "h3", (8, 8), (8, 8), np.full(4, 0.2), 0.2, "min")
    e = Edge.of(art)
    assert (e.num_matches, e.probs, e.branch) == (20, pytest.approx((0.9, 0.8, 0.7, 0.6)), "max")
    g = filter_graph([art, scored_only])
    assert g.kept == [True, False]
    assert g.isolated == {"k.png": "all edges dropped by the doppelganger filter (best score 0.20)"}


def test_record_json_and_csv(tmp_path):
    g = filter_graph([("a", "b", 0.9, 30), ("b", "c", math.nan, 30), ("c", "d", 0.5, 3)], images=["e"])
    g.record.write_json(tmp_path / "g.json")
    g.record.write_csv(tmp_path / "g.csv")
    raw = json.loads((tmp_path / "g.json").read_text())  # strict JSON: NaN written as null
    assert raw["edges"][1]["score"] is None and raw["tau"] == 0.8
    back = SceneGraphRecord.read_json(tmp_path / "g.json")
    assert [e.kept for e in back.edges] == [True, False, False]
    assert math.isnan(back.edges[1].score) and back.isolated == g.isolated
    rows = list(csv.DictReader((tmp_path / "g.csv").open()))
    assert [r["keep"] for r in rows] == ["1", "0", "0"]
    assert rows[2]["reason"].startswith("doppelganger filter") and rows[0]["num_matches"] == "30"
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize("content, message", [
    ('{"tau": 0.8, "edges": [', r"g\.json:1: scene graph record is not valid JSON"),
    ('{"tau": 0.8}', r"g\.json: not a scene graph record \(KeyError"),
])
def test_a_damaged_record_is_a_clear_error_naming_the_file(tmp_path, content, message):
    (tmp_path / "g.json").write_text(content)
    with pytest.raises(UserError, match=message):
        SceneGraphRecord.read_json(tmp_path / "g.json")
