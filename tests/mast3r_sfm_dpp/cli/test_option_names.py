"""One name per concept across the commands: old spellings still work (with a warning), human metavars, one
"(default", one CSV vocabulary for the per-pair files."""
from __future__ import annotations

import argparse
import csv
import logging
import re

import pytest

from mast3r_sfm_dpp.classifier.scoring import CSV_COLUMNS, read_scores_csv
from mast3r_sfm_dpp.classifier.train import TrainConfig
from mast3r_sfm_dpp.cli import app
from mast3r_sfm_dpp.cli import colmap as colmap_cli
from mast3r_sfm_dpp.cli import geo_eval as geo_eval_cli
from mast3r_sfm_dpp.cli import train as train_cli
from mast3r_sfm_dpp.cli.options import DEPRECATED, apply_options, dest_of, plain_text
from mast3r_sfm_dpp.core.config import field_docs, resolve_path
from mast3r_sfm_dpp.core.pair_columns import PAIR_COLUMNS
from mast3r_sfm_dpp.geo.sim3 import Sim3RansacConfig
from mast3r_sfm_dpp.integrations.colmap.run import ColmapRunConfig
from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig
from mast3r_sfm_dpp.integrations.pair_lists import read_pair_list
from mast3r_sfm_dpp.sfm.filter import SCENE_GRAPH_COLUMNS, EdgeRecord, SceneGraphRecord


def _subparser(command: str) -> argparse.ArgumentParser:
    parser = app.build_parser(command)
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]


def _parse(argv: list[str]) -> argparse.Namespace:
    return app.build_parser(argv[0]).parse_args(argv)


def _comparable(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if k != "_run"}


# command, old spelling, new spelling, value ('' for a flag)
RENAMES = [
    ("colmap", "--image-size", "--size", "160"),
    ("filter-db", "--image-size", "--size", "160"),
    ("colmap", "--seed", "--colmap-seed", "7"),
    ("run", "--seed", "--retrieval-seed", "7"),
    ("pairwise", "--seed", "--retrieval-seed", "7"),
    ("run", "--colmap-mapper", "--mapper", "global"),
    ("run", "--align-threads", "--threads", "2"),
    ("align", "--align-threads", "--threads", "2"),
    ("train", "--no-amp", "--no-autocast", ""),
]
HEADS = {"run": ["run", "IMAGES", "--out", "OUT"], "pairwise": ["pairwise", "IMAGES", "--out", "OUT"],
         "align": ["align", "OUT"], "colmap": ["colmap", "IMAGES", "--out", "OUT"],
         "filter-db": ["filter-db", "DB", "--out", "OUT"], "train": ["train", "--data", "P", "--out", "OUT"]}


@pytest.mark.parametrize(("command", "old", "new", "value"), RENAMES)
def test_an_old_spelling_parses_to_the_same_arguments_and_warns_naming_the_new_one(command, old, new, value, caplog):
    tail = [value] if value else []
    with caplog.at_level(logging.WARNING):
        now = _parse([*HEADS[command], new, *tail])
    assert not caplog.records
    with caplog.at_level(logging.WARNING):
        before = _parse([*HEADS[command], old, *tail])
    assert _comparable(before) == _comparable(now)
    messages = [r.getMessage() for r in caplog.records]
    assert len(messages) == 1 and old in messages[0] and new in messages[0] and "deprecated" in messages[0]


def test_old_spellings_are_hidden_and_never_shadow_an_option_of_that_name():
    for command in app.COMMANDS:
        sub = _subparser(command)
        text = sub.format_help()
        for olds in DEPRECATED.values():
            for old in olds:
                if sub._option_string_actions.get(old) is not None and \
                        sub._option_string_actions[old].help == argparse.SUPPRESS:
                    assert not re.search(rf"(?<![\w-]){old}(?![\w-])", text), (command, old)
    assert _parse(["train", "--data", "P", "--out", "O", "--seed", "3"]).seed == 3  # train's own seed


def test_one_spelling_per_concept():
    for command in ("run", "score", "pairwise", "evaluate", "colmap", "filter-db", "train"):
        assert "--size" in _subparser(command)._option_string_actions, command
    for command in ("run", "score", "evaluate", "colmap", "filter-db", "train"):
        options = _subparser(command)._option_string_actions
        assert "--autocast" in options and "--no-autocast" in options, command
    assert "--mapper" in _subparser("run")._option_string_actions
    assert "--threads" in _subparser("colmap")._option_string_actions
    for command in ("score", "evaluate", "colmap", "filter-db"):  # they have no encoding cache to budget
        assert "--encoding-budget-mb" not in _subparser(command)._option_string_actions, command


@pytest.mark.parametrize("command", list(app.COMMANDS))
def test_help_has_human_metavars_and_the_default_once(command):
    sub = _subparser(command)
    for action in sub._actions:
        if action.help == argparse.SUPPRESS or not action.option_strings or action.metavar is None:
            continue
        for metavar in action.metavar if isinstance(action.metavar, tuple) else (action.metavar,):
            assert "_" not in metavar and not re.search(r"\d", metavar), (action.option_strings, metavar)
    text = " ".join(sub.format_help().split())
    for entry in re.split(r"\s(?=--[a-z])", text):
        assert entry.count("(default") <= 1, entry
    assert "One of LEVELS" not in text


def test_pairs_files_have_one_metavar():
    for command in ("run", "pairwise", "score", "colmap", "mine-pairs"):
        action = _subparser(command)._option_string_actions["--pairs"]
        assert action.metavar == "PAIRS", command


def test_the_two_per_pair_csv_files_share_one_header(tmp_path):
    assert CSV_COLUMNS[:len(PAIR_COLUMNS)] == SCENE_GRAPH_COLUMNS[:len(PAIR_COLUMNS)] == PAIR_COLUMNS
    assert "keep" in CSV_COLUMNS and "keep" in SCENE_GRAPH_COLUMNS
    record = SceneGraphRecord(0.8, True, 16, [EdgeRecord("a.png", "b.png", [0.9, 0.8, 0.7, 0.6], 0.75, "four", 20,
                                                         False, "score < tau")])
    record.write_csv(tmp_path / "scene_graph.csv")
    with open(tmp_path / "scene_graph.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == SCENE_GRAPH_COLUMNS
    assert (rows[0]["image1"], rows[0]["p_head4_21"], rows[0]["keep"]) == ("a.png", "0.6", "0")
    assert read_scores_csv(tmp_path / "scene_graph.csv") == {frozenset(("a.png", "b.png")): 0.75}


def test_readers_accept_the_old_scene_graph_header(tmp_path):
    old = tmp_path / "old_scene_graph.csv"
    old.write_text("image_i,image_j,prob_0,prob_1,prob_2,prob_3,score,branch,num_matches,kept,reason\n"
                   "a.png,b.png,0.9,0.8,0.7,0.6,0.75,four,20,0,score < tau\n")
    assert read_scores_csv(old) == {frozenset(("a.png", "b.png")): 0.75}
    assert read_pair_list(old, ["a.png", "b.png"]) == [(0, 1)]


REQUIRED = {TrainConfig: {"data": ["P"], "out_dir": "OUT"}}
"""Fields without a default, for a default instance."""


@pytest.mark.parametrize(("command", "root", "paths"), [
    ("colmap", ColmapRunConfig, colmap_cli.COLMAP_OPTIONS + colmap_cli.OUTPUT_OPTIONS),
    ("geo-eval", Sim3RansacConfig, geo_eval_cli.RANSAC_OPTIONS),
    ("train", TrainConfig, train_cli.TRAIN_OPTIONS),
])
def test_options_of_colmap_geo_eval_and_train_are_generated_from_their_configs(command, root, paths):
    """Help from the field docstring, the default from the dataclass (not typed a second time)."""
    sub = _subparser(command)
    for path in paths:
        owner, name = resolve_path(root, path)
        action = next(a for a in sub._actions if a.dest == dest_of(path, root=root))
        assert action.default == getattr(owner(**REQUIRED.get(owner, {})), name), path
        assert action.help.startswith(plain_text(field_docs(owner)[name])[:40]), path


def test_colmap_geo_eval_and_train_options_set_their_config_fields():
    args = _parse(["colmap", "IMAGES", "--out", "OUT", "--matcher", "sequential", "--overlap", "4", "--max-features",
                   "100", "--camera-mode", "single", "--mapper", "global", "--colmap-seed", "3", "--threads", "2",
                   "--also-unfiltered", "--no-viewer", "--export-splat", "--tau", "0.6"])
    config = colmap_cli.run_config(args)
    assert config.colmap == ColmapConfig(matcher="sequential", overlap=4, max_num_features=100, camera_mode="single",
                                         mapper="global", seed=3, num_threads=2)
    assert config.also_unfiltered and not config.viewer and config.export_splat and config.scoring.tau == 0.6
    assert colmap_cli.run_config(_parse(["colmap", "IMAGES", "--out", "OUT"])) == ColmapRunConfig()
    args = _parse(["geo-eval", "RECON", "--geotags", "tags.csv", "--threshold", "5", "--seed", "2"])
    assert apply_options(Sim3RansacConfig(), args, geo_eval_cli.RANSAC_OPTIONS) == Sim3RansacConfig(threshold=5.0,
                                                                                                     seed=2)
    args = _parse(["train", "--data", "P", "--out", "OUT", "--epochs", "2", "--loss", "focal", "--no-autocast",
                   "--reinit-heads", "--cache-dir", "C", "--size", "224", "--seed", "4"])
    assert train_cli.train_config(args) == TrainConfig(data=["P"], out_dir="OUT", epochs=2, loss="focal",
                                                       autocast=None, reinit_heads=True, cache_dir="C", size=224,
                                                       seed=4)
    assert train_cli.train_config(_parse(["train", "--data", "P", "--out", "OUT"])) == TrainConfig(["P"], "OUT")
