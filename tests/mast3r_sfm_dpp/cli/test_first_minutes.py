"""What a newcomer sees: a time estimate after the first pair, loud warnings for empty outputs.

Driven from the CLI: ``pairwise`` with the tiny reference network on synthetic photos (every pair computed),
and ``run`` on photos with synthetic artefacts (see ``tests/mast3r_sfm_dpp/conftest.py``).
"""
from __future__ import annotations

import json
import logging
import re

import pytest

from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=5, width=96, height=64, span_deg=100, graph="swin-2-noncyclic",
                                      preset="clean", seed=4))


@pytest.mark.slow
def test_pairwise_logs_a_time_estimate_after_the_first_pair(scene, tmp_path, prepared_run, caplog):
    prep = prepared_run(scene, tmp_path, out=tmp_path / "unused")  # photos and pairs file; artefacts elsewhere
    n_pairs = len(prep.pairs_file.read_text().splitlines())
    with caplog.at_level(logging.INFO):
        assert main(["pairwise", str(prep.photos), "--out", str(tmp_path / "out"), "--weights", prep.args[5],
                     "--size", "96", "--pairs", str(prep.pairs_file), "--batch-size", "1"]) == 0
    records = {r.getMessage(): r for r in caplog.records}
    start = next(r for m, r in records.items() if re.match(rf"pairwise: {n_pairs} pair\(s\) to compute", m))
    estimate = next(m for m in records if re.match(r"pairwise: ~\d+ s for \d+ pairs", m))
    end = next(r for m, r in records.items() if re.match(r"pairwise: \d+ encodings", m))
    assert f" for {n_pairs} pairs" in estimate
    per_pair, per_encoding = map(float, re.search(r"([\d.]+) s per pair, ([\d.]+) s per image", estimate).groups())
    predicted = n_pairs * per_pair + len(scene.names) * per_encoding
    actual = end.created - start.created
    assert 0.2 * actual < predicted < 5 * actual, (predicted, actual)


@pytest.mark.slow
def test_an_empty_points_ply_is_a_loud_warning(scene, tmp_path, prepared_run, caplog):
    prep = prepared_run(scene, tmp_path)
    with caplog.at_level(logging.WARNING):
        assert main([*prep.args, "--conf-threshold", "1e9"]) == 0  # no dense point is that confident
    layout = OutputLayout(prep.out)
    report = json.loads(layout.report_json.read_text())
    assert any("000: points.ply is empty" in w for w in report["warnings"]), report["warnings"]
    assert "points.ply is empty" in caplog.text
    header = layout.component(0).points_ply.read_bytes().split(b"end_header")[0]
    assert b"element vertex 0\n" in header

    with caplog.at_level(logging.WARNING):  # the same run at the default threshold: nothing to warn about
        assert main(["-q", "align", str(prep.out), "--conf-threshold", "1.5"]) == 0
    assert json.loads(layout.report_json.read_text())["warnings"] == []
