"""Every command on bad arguments: exit code 2, one line on stderr, no traceback, and no work started.

Run in-process through :func:`mast3r_sfm_dpp.cli.main`: missing files, a folder where a file is expected
and the reverse, unreadable (binary garbage) files, wrong types and out-of-range values. Each case must
fail in its checks, before any network runs: the whole sweep takes seconds.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from PIL import Image

from mast3r_sfm_dpp.cli.app import COMMANDS, main

GARBAGE = bytes(range(256)) * 8


@pytest.fixture(scope="module")
def paths(tmp_path_factory, tiny_checkpoint):
    """A small world of good and bad inputs; returns name -> path (as str)."""
    root = tmp_path_factory.mktemp("bad_args")
    images = root / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(images / f"im{k}.png")
    (root / "garbage.bin").write_bytes(GARBAGE)
    (root / "a_file.txt").write_text("not a folder\n")
    (root / "a_dir").mkdir()
    (root / "pairs.txt").write_text("im0.png im1.png\n")
    (root / "scores.csv").write_text("image1,image2,score\nim0.png,im1.png,0.5\n")
    (root / "labels.csv").write_text("image1,image2,label\nimages/im0.png,images/im1.png,1\n")
    (root / "geotags.csv").write_text("name,lat,lon\nim0.png,45.0,7.0\nim1.png,45.0001,7.0\n")
    (root / "cameras.csv").write_text("name,lat,lon,heading,hfov_deg\nim0.png,45.0,7.0,0,60\n"
                                      "im1.png,45.00001,7.0,0,60\n")
    (root / "run_out").mkdir()
    (root / "aligned").mkdir()  # a finished pairwise stage: config.json saved by `pairwise`
    assert main(["pairwise", str(images), "--out", str(root / "aligned"), "--weights", str(tiny_checkpoint),
                 "--size", "64", "-q"]) == 0
    return {"root": str(root), "images": str(images), "weights": str(tiny_checkpoint), "missing": str(root / "nope"),
            "garbage": str(root / "garbage.bin"), "file": str(root / "a_file.txt"), "dir": str(root / "a_dir"),
            "pairs": str(root / "pairs.txt"), "scores": str(root / "scores.csv"), "labels": str(root / "labels.csv"),
            "geotags": str(root / "geotags.csv"), "cameras": str(root / "cameras.csv"), "out": str(root / "out"),
            "inside": str(images / "out"),
            "under_file": str(root / "a_file.txt" / "out"), "recon": str(root / "run_out"),
            "aligned": str(root / "aligned")}


def _network_cases(cmd: str, p: dict, out: str) -> list[list[str]]:
    """Bad options shared by the commands that run the network on IMAGES."""
    base = [cmd, p["images"], "--out", out, "--weights", p["weights"]]
    cases = [base + ["--tau", "nan"], base + ["--tau", "1.5"], base + ["--tau", "-0.1"], base + ["--tau", "abc"],
             base + ["--batch-size", "0"], base + ["--batch-size", "100000"], base + ["--device", "nodevice"],
             [cmd, p["missing"], "--out", out, "--weights", p["weights"]],
             [cmd, p["file"], "--out", out, "--weights", p["weights"]],
             [cmd, p["images"], "--out", out, "--weights", p["missing"]],
             [cmd, p["images"], "--out", out, "--weights", p["dir"]],
             [cmd, p["images"], "--out", out, "--weights", p["garbage"]],
             [cmd, p["images"], "--weights", p["weights"]]]
    if not torch.cuda.is_available():
        cases.append(base + ["--device", "cuda"])
    return cases


def _labelled_good(cmd: str, p: dict) -> list[str]:
    """A good command line of a command that reads labelled pair files (``train``, ``evaluate``)."""
    return [cmd, "--data", p["labels"], "--out", p["out"], "--weights", p["weights"]]


def _labelled_data_cases(cmd: str, p: dict) -> list[list[str]]:
    """Bad inputs shared by the commands that read labelled pair files."""
    good = _labelled_good(cmd, p)
    return [[cmd, "--data", p["missing"], "--out", p["out"], "--weights", p["weights"]],
            [cmd, "--data", p["dir"], "--out", p["out"], "--weights", p["weights"]],
            [cmd, "--data", p["garbage"], "--out", p["out"], "--weights", p["weights"]],
            [cmd, "--data", p["labels"], "--out", p["file"], "--weights", p["weights"]],
            [cmd, "--data", p["labels"], "--out", p["out"], "--weights", p["missing"]],
            [*good, "--batch-size", "0"], [*good, "--device", "nodevice"]]


def cases(p: dict) -> dict[str, list[list[str]]]:
    """Command -> argument lists that are each wrong in one way."""
    out_folder = p["out"]
    csv_out = p["out"] + ".csv"
    train, evaluate = _labelled_good("train", p), _labelled_good("evaluate", p)
    return {
        "run": _network_cases("run", p, out_folder) + [
            ["run", p["images"], "--out", p["file"], "--weights", p["weights"]],
            ["run", p["images"], "--out", p["under_file"], "--weights", p["weights"]],
            ["run", p["images"], "--out", p["inside"], "--weights", p["weights"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--size", "0"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--size", "100000"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--size", "100"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--pairs", p["missing"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--pairs", p["dir"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--pairs", p["garbage"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--graph", "bogus-3"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--conf-threshold", "nan"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--level", "nope"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--min-matches", "-1"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--dist-timeout-s", "-1"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--align-device", "nodevice"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--threads", "-5"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--niter1", "-1"],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--config", p["missing"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--config", p["garbage"]],
            ["run", p["images"], "--out", out_folder, "--weights", p["weights"], "--config", p["dir"]]],
        "align": [
            ["align", p["missing"]],
            ["align", p["file"]],
            ["align", p["dir"]],
            ["align", p["recon"], "--tau", "nan"],
            ["align", p["aligned"], "--tau", "nan"],
            ["align", p["aligned"], "--min-matches", "-1"],
            ["align", p["aligned"], "--conf-threshold", "nan"],
            ["align", p["aligned"], "--align-device", "nodevice"]],
        "pairwise": _network_cases("pairwise", p, out_folder) + [
            ["pairwise", p["images"], "--out", p["file"], "--weights", p["weights"]],
            ["pairwise", p["images"], "--out", p["inside"], "--weights", p["weights"]],
            ["pairwise", p["images"], "--out", out_folder, "--weights", p["weights"], "--min-matches", "-1"],
            ["pairwise", p["images"], "--out", out_folder, "--weights", p["weights"], "--dist-timeout", "-1"],
            ["pairwise", p["images"], "--out", out_folder, "--weights", p["weights"], "--pairs", p["garbage"]]],
        "score": _network_cases("score", p, csv_out) + [
            ["score", p["images"], "--out", p["dir"], "--weights", p["weights"]],
            ["score", p["images"], "--out", p["under_file"], "--weights", p["weights"]],
            ["score", p["images"], "--out", csv_out, "--weights", p["weights"], "--pairs", p["missing"]],
            ["score", p["images"], "--out", csv_out, "--weights", p["weights"], "--pairs", p["garbage"]],
            ["score", p["images"], "--out", csv_out, "--weights", p["weights"], "--size", "7"]],
        "train": _labelled_data_cases("train", p) + [
            [*train, "--epochs", "0"], [*train, "--lr", "nan"], [*train, "--focal-gamma", "nan"],
            [*train, "--num-workers", "-1"], [*train, "--size", "0"]],
        "evaluate": _labelled_data_cases("evaluate", p) + [[*evaluate, "--chunk-pairs", "0"]],
        "geo-eval": [
            ["geo-eval", p["missing"], "--geotags", p["geotags"]],
            ["geo-eval", p["file"], "--geotags", p["geotags"]],
            ["geo-eval", p["recon"], "--geotags", p["missing"], "--out", out_folder],
            ["geo-eval", p["recon"], "--geotags", p["dir"], "--out", out_folder],
            ["geo-eval", p["recon"], "--geotags", p["garbage"], "--out", out_folder],
            ["geo-eval", p["recon"], "--from-exif", p["missing"], "--out", out_folder],
            ["geo-eval", p["recon"], "--geotags", p["geotags"], "--out", p["file"]],
            ["geo-eval", p["recon"], "--geotags", p["geotags"], "--threshold", "nan"],
            ["geo-eval", p["recon"], "--geotags", p["geotags"], "--threshold", "-1"],
            ["geo-eval", p["recon"], "--geotags", p["geotags"], "--max-iterations", "0"]],
        "mine-pairs": [
            ["mine-pairs", "--metadata", p["missing"], "--pairs", p["pairs"], "--out", p["out"] + ".npy"],
            ["mine-pairs", "--metadata", p["dir"], "--pairs", p["pairs"], "--out", p["out"] + ".npy"],
            ["mine-pairs", "--metadata", p["garbage"], "--pairs", p["pairs"], "--out", p["out"] + ".npy"],
            ["mine-pairs", "--metadata", p["geotags"], "--pairs", p["missing"], "--out", p["out"] + ".npy"],
            ["mine-pairs", "--metadata", p["geotags"], "--pairs", p["garbage"], "--out", p["out"] + ".npy"],
            ["mine-pairs", "--metadata", p["geotags"], "--pairs", p["pairs"], "--out", p["dir"]],
            ["mine-pairs", "--metadata", p["geotags"], "--pairs", p["pairs"], "--out", p["under_file"]],
            ["mine-pairs", "--metadata", p["cameras"], "--pairs", p["pairs"], "--out", p["out"] + ".npy",
             "--parallel-angle", "nan"],
            ["mine-pairs", "--metadata", p["cameras"], "--pairs", p["pairs"], "--out", p["out"] + ".npy",
             "--near-distance", "-1"]],
        "colmap": [
            ["colmap", p["missing"], "--out", out_folder, "--weights", p["weights"]],
            ["colmap", p["file"], "--out", out_folder, "--weights", p["weights"]],
            ["colmap", p["images"], "--out", p["file"], "--weights", p["weights"]],
            ["colmap", p["images"], "--out", p["inside"], "--weights", p["weights"]],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["missing"]],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--tau", "nan"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--batch-size", "0"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--size", "0"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--device", "nodevice"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--pairs", p["missing"]],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--overlap", "0"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--max-image-size", "0"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--max-features", "0"],
            ["colmap", p["images"], "--out", out_folder, "--weights", p["weights"], "--scene-graph", "bogus"]],
        "filter-db": [
            ["filter-db", p["missing"], "--out", p["out"] + ".db", "--scores", p["scores"]],
            ["filter-db", p["dir"], "--out", p["out"] + ".db", "--scores", p["scores"]],
            ["filter-db", p["garbage"], "--out", p["out"] + ".db", "--scores", p["scores"]],
            ["filter-db", p["file"], "--out", p["out"] + ".db", "--scores", p["scores"]],
            ["filter-db", p["garbage"], "--out", p["dir"], "--scores", p["scores"]],
            ["filter-db", p["garbage"], "--out", p["out"] + ".db", "--scores", p["scores"], "--tau", "nan"]],
        "view": [
            ["view", p["missing"]],
            ["view", p["file"]],
            ["view", p["dir"]],
            ["view", p["recon"], "--max-points", "0"],
            ["view", p["recon"], "--output", p["dir"]],
            ["view", p["recon"], "--output", p["under_file"]]],
        "weights": [
            ["weights", "path", "nope"],
            ["weights", "download", "dgpp", "--cache-dir", p["file"]],
            ["weights", "frobnicate"]],
    }


@pytest.mark.slow
def test_every_command_is_swept(paths):
    assert set(cases(paths)) == set(COMMANDS)


@pytest.mark.slow
@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_bad_arguments(command, paths, capsys, monkeypatch):
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", paths["root"] + "/cache")
    failures = []
    for argv in cases(paths)[command]:
        try:
            code = main(argv + ["-q"])
        except SystemExit as exc:  # argparse
            code = exc.code
        except Exception as exc:  # noqa: BLE001 - reported with the others below
            code = f"raised {type(exc).__name__}: {exc}"
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        if code != 2 or len(lines) != 1 or "Traceback" in err or not lines[0].startswith("error: "):
            failures.append(f"{' '.join(argv)}\n  -> exit {code}, stderr: {err!r}")
    assert not failures, "\n".join(failures)


def test_values_in_messages(paths, capsys):
    """The message names the problem: the bad value or the missing path."""
    p = paths
    assert main(["run", p["images"], "--out", p["out"], "--weights", p["weights"], "--tau", "nan"]) == 2
    err = capsys.readouterr().err
    assert "tau" in err and "nan" in err and "[0, 1]" in err
    assert main(["run", p["images"], "--out", p["inside"], "--weights", p["weights"]]) == 2
    assert "inside the input folder" in capsys.readouterr().err
    assert main(["score", p["images"], "--out", p["dir"], "--weights", p["weights"]]) == 2
    assert p["dir"] in capsys.readouterr().err
    assert main(["run", p["images"], "--out", p["out"], "--weights", p["weights"], "--device", "nodevice"]) == 2
    err = capsys.readouterr().err
    assert "nodevice" in err and "available: " in err and "cpu" in err


@pytest.mark.parametrize("before", [None, "0"])
def test_quiet_leaves_the_callers_environment_as_it_was(paths, monkeypatch, before):
    # --quiet silences tqdm through TQDM_DISABLE; an in-process caller's later subprocesses must not inherit it
    if before is None:
        monkeypatch.delenv("TQDM_DISABLE", raising=False)
    else:
        monkeypatch.setenv("TQDM_DISABLE", before)
    assert main(["score", paths["file"], "--weights", paths["weights"], "--out", paths["out"] + ".csv", "-q"]) == 2
    assert os.environ.get("TQDM_DISABLE") == before
