"""Messages say what happened: refused checkpoints, NaN network outputs, bad scores files and databases,
and no message names an option that does not exist."""
from __future__ import annotations

import ast
import json
import os
import re
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.checkpoint import CheckpointError, load_model, save_checkpoint
from mast3r_sfm_dpp.classifier.scoring import read_scores_csv
from mast3r_sfm_dpp.cli.app import build_parser, main
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts

REPO = Path(__file__).resolve().parents[2]


class RunsCode:
    def __reduce__(self):
        return os.system, ("echo this must never run",)


@pytest.mark.parametrize("zipped", [True, False])
def test_checkpoint_with_code_says_so(zipped, tmp_path, capsys):
    path = tmp_path / "evil.pth"
    torch.save({"model": {}, "payload": RunsCode()}, path, _use_new_zipfile_serialization=zipped)
    with pytest.raises(CheckpointError) as err:
        load_model(path)
    text = str(err.value)
    assert "contains code" in text and "nothing from the file was executed" in text and "system" in text
    assert "weights_only=False" not in text and "weights_only` set to `False" not in text
    assert "this must never run" not in capsys.readouterr().out


@pytest.fixture(scope="module")
def nan_weights(tiny_checkpoint, tmp_path_factory):
    model = load_model(tiny_checkpoint)
    with torch.no_grad():
        model.head4.proj.weight.fill_(float("nan"))
    return save_checkpoint(tmp_path_factory.mktemp("nan") / "nan.pth", model)


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    folder = tmp_path_factory.mktemp("msg_images")
    rng = np.random.default_rng(3)
    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / f"im{k}.png")
    return folder


def test_nan_scores_are_an_error_not_a_csv(nan_weights, images, tmp_path, capsys):
    out = tmp_path / "scores.csv"
    code = main(["score", str(images), "--out", str(out), "--weights", str(nan_weights), "--size", "64", "-q"])
    err = capsys.readouterr().err
    assert code == 2 and "not finite" in err and "im0.png" in err and err.splitlines() == [err.strip()]
    assert not out.exists()


def test_nan_in_the_pairwise_stage_is_an_error(nan_weights, images, tmp_path):
    from backbone.preprocess import PreprocessConfig

    files = validate_images(discover_images(images))[0]
    store = ArtefactStore(tmp_path / "store")
    with pytest.raises(UserError, match="not finite"):
        compute_artefacts(files, [(0, 1)], load_model(nan_weights), "nan", store, PairwiseConfig(device="cpu"),
                          PreprocessConfig(size=64), progress=False)
    assert store.keys() == []  # nothing cached from a broken network


@pytest.mark.parametrize("content,expected", [
    (b"image1,image2,score\na.png,b.png\n", ":2: row too short"),
    (b"image1,image2,score\na.png,b.png,0.5\nc.png,,0.5\n", ":3: row too short"),
    (b"image1,image2,score\na.png,b.png,high\n", ":2: score 'high' is not a number"),
    (b"image1,image2,score\na.png,b.png,1.5\n", ":2: score '1.5' is not in [0, 1]"),
    (b"image1,image2,score\na.png,b.png,nan\n", ":2: score 'nan' is not in [0, 1]"),
    (b"image1,image2,score\na.png,b.png,0.5\nb.png,a.png,0.9\n",
     ":3: pair a.png / b.png has score 0.9 here but 0.5 on line 2"),
    (b"name,other\na,b\n", ":1: a scores CSV needs the columns"),
    (bytes(range(256)) * 4, "not a text CSV file"),
    (b"image1,image2,score\na.png,b.png,0.5\x00\n", ":2: score"),
])
def test_bad_scores_files_name_file_and_line(content, expected, tmp_path):
    path = tmp_path / "scores.csv"
    path.write_bytes(content)
    with pytest.raises(UserError) as err:
        read_scores_csv(path)
    assert str(err.value).startswith(str(path)) and expected in str(err.value)


def test_scores_file_repeating_a_pair_with_the_same_score_is_fine(tmp_path):
    path = tmp_path / "scores.csv"
    path.write_text("image1,image2,score\na.png,b.png,0.5\nb.png,a.png,0.5\n")
    assert read_scores_csv(path) == {frozenset(("a.png", "b.png")): 0.5}


def test_filter_db_on_a_database_without_colmap_tables(tmp_path, capsys):
    pytest.importorskip("pycolmap")
    db = tmp_path / "other.db"
    with closing(sqlite3.connect(db)) as con:
        con.execute("CREATE TABLE notes (text)")
        con.commit()
    before = db.read_bytes()
    scores = tmp_path / "scores.csv"
    scores.write_text("image1,image2,score\na.png,b.png,0.5\n")
    assert main(["filter-db", str(db), "--out", str(tmp_path / "f.db"), "--scores", str(scores), "-q"]) == 2
    err = capsys.readouterr().err
    assert str(db) in err and "not a readable COLMAP database" in err and "two_view_geometries" in err
    assert db.read_bytes() == before and not (tmp_path / "f.db").exists()


def _options_of_every_command() -> set[str]:
    options = set()
    stack = [build_parser()]
    while stack:
        parser = stack.pop()
        for action in parser._actions:
            options.update(o for o in action.option_strings if o.startswith("--"))
            if isinstance(getattr(action, "choices", None), dict):
                stack.extend(action.choices.values())
    return options


EXTERNAL = re.compile(r"--(nproc|nnodes|disable-|enable-|headless|no-sandbox|no-first-run|use-gl)")
"""Options of other programs named in messages or command lines (torchrun, Chromium)."""


def test_messages_name_only_existing_options():
    """Every ``--option`` in a string of the library is an option of some command (a prefix such as
    ``--colmap-``, naming a family of options, is not an option)."""
    known = _options_of_every_command()
    unknown = []
    for root in ("mast3r_sfm_dpp", "backbone", "heads"):
        for path in (REPO / root).rglob("*.py"):
            if path.parts[-2:] == ("cli", "options.py"):  # documents the forms of generated options
                continue
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Constant) and isinstance(node.value, str):
                    for option in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*[a-z0-9](?![\w-])", node.value):
                        if option not in known and not EXTERNAL.match(option):
                            unknown.append(f"{path.relative_to(REPO)}: {option}")
    assert not unknown, unknown


def test_no_filter_computes_geometry_whatever_tau(tiny_checkpoint, images, tmp_path, capsys):
    """--no-filter uses every pair, so every pair gets matches even at tau 1 (the stricter the tau, the fewer
    pairs would get them with the filter on); no message talks about tau."""
    out = tmp_path / "out"
    code = main(["run", str(images), "--out", str(out), "--weights", str(tiny_checkpoint), "--size", "64",
                 "--no-filter", "--tau", "1.0", "--sparse-only", "-q"])
    assert code in (0, 3)  # aligning random pixels may fail; the pairs are what matters here
    assert "tau" not in capsys.readouterr().err
    edges = json.loads((out / "scene_graph.json").read_text())["edges"]
    assert edges and all(e["num_matches"] > 0 and e["kept"] for e in edges)
