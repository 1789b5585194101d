"""The scoring API and the ``score`` command, with the tiny reference checkpoint."""
from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import replace
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest

from backbone.checkpoint import load_model
from backbone.preprocess import PreprocessConfig
from heads.vote import four_score_vote, two_score_vote
from mast3r_sfm_dpp.classifier.scoring import CSV_COLUMNS, ScoringConfig, read_scores_csv, score_pairs
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig

REPO = Path(__file__).resolve().parents[3]
SMALL = PreprocessConfig(size=224)


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.fixture(scope="module")
def tower(photo_sets):
    folder = photo_sets / "nle_tower" / "images"
    if not folder.is_dir():
        pytest.skip(f"{folder} missing")
    return folder


@pytest.mark.slow
def test_reference_pair_scores(model, reference, manifest):
    """score_pairs on the reference images reproduces the official 4-score and 2-score results."""
    case = min(manifest["cases"], key=lambda c: c["size"])  # the cheapest case (every size: tests/heads)
    z = np.load(reference / case["npz"])
    paths = [reference / case["p"], reference / case["q"]]
    pre = PreprocessConfig(size=case["size"])
    tol = manifest["tolerance"]["logits_scores_abs"]
    four = score_pairs(paths, [(0, 1)], model, preprocess=pre, progress=False)[0]
    assert abs(four.score - float(z["score_four_score"])) <= tol
    sm = [z[f"{o}_dg_{h}_softmax"][0] for o in ("pq", "qp") for h in ("head3", "head4")]
    assert four.branch == four_score_vote(*sm).branch
    np.testing.assert_allclose(four.probs, [s[1] for s in sm], atol=tol)
    two = score_pairs(paths, [(0, 1)], model, preprocess=pre, vote="two", progress=False)[0]
    assert abs(two.score - float(z["score_two_score_pq"])) <= tol
    assert two.branch == two_score_vote(*sm[:2]).branch
    # the same through a ScoringConfig: the pairwise stage's vote field, the threshold beside it
    config = ScoringConfig(tau=two.score, preprocess=pre, pairwise=PairwiseConfig(vote="two"))
    again = config.score(paths, [(0, 1)], model, progress=False)[0]
    assert again.score == two.score and again.keep
    assert not replace(config, tau=min(1.0, two.score + 1e-3)).score(paths, [(0, 1)], model, progress=False)[0].keep


@pytest.mark.slow
def test_scores_are_bit_identical_across_runs(model, tower):
    paths = sorted(tower.iterdir())[:3]
    pairs = [(0, 1), (1, 2), (0, 2)]
    a = score_pairs(paths, pairs, model, preprocess=SMALL, progress=False)
    model.train()  # even a caller who left the model in training mode gets eval-mode scores
    b = score_pairs(paths, pairs, model, preprocess=SMALL, progress=False)
    assert not model.training
    assert [s.score for s in a] == [s.score for s in b]
    assert all(np.array_equal(x.probs, y.probs) for x, y in zip(a, b))


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("TQDM_DISABLE", None)  # the progress bars are what the interrupt test waits for
    return subprocess.Popen([sys.executable, "-m", "mast3r_sfm_dpp", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.slow
def test_score_cli_writes_complete_csv(tiny_checkpoint, tower, tmp_path):
    out = tmp_path / "scores.csv"
    proc = _cli("score", tower, "--weights", tiny_checkpoint, "--size", 224, "--out", out, "-q")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    names = sorted(p.name for p in tower.iterdir())
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert {frozenset((r["image1"], r["image2"])) for r in rows} == {frozenset(p) for p in combinations(names, 2)}
    for r in rows:
        probs = [float(r[c]) for c in CSV_COLUMNS[2:6]]
        assert float(r["score"]) == pytest.approx(four_score_vote(*[[1 - p, p] for p in probs]).score, abs=1e-6)
        assert int(r["keep"]) == int(float(r["score"]) >= 0.8)
    assert len(read_scores_csv(out)) == len(rows)


@pytest.mark.slow
def test_interrupted_score_leaves_no_csv(tiny_checkpoint, tower, tmp_path):
    # Six links to each photo: 42 images, 861 pairs, minutes of scoring, so the kill lands mid-run on any machine
    # (the 7 photos alone take seconds: no race between the run and the kill).
    folder = tmp_path / "imgs"
    folder.mkdir()
    for copy in range(6):
        for photo in sorted(tower.iterdir()):
            (folder / f"c{copy}_{photo.name}").symlink_to(photo.resolve())
    out = tmp_path / "scores.csv"
    proc = _cli("score", folder, "--weights", tiny_checkpoint, "--size", 224, "--out", out)
    deadline = time.time() + 300
    seen = ""
    bar = re.compile(r"score:\s+\d+%")  # the scoring bar (not the logger 'cli.score:' of a finished run)
    while time.time() < deadline and not bar.search(seen):  # wait until pairs are being scored
        # what is there now (a buffered read(64) would wait for more output, and the run could finish meanwhile)
        chunk = os.read(proc.stderr.fileno(), 4096).decode(errors="replace")
        if not chunk:
            break
        seen += chunk
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert bar.search(seen), f"the run never reached the scoring loop: {seen[-2000:]}"
    assert proc.returncode == -signal.SIGKILL, f"the run ended before the kill (rc {proc.returncode}): {seen[-2000:]}"
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize("content,message", [("", "empty"), ("nope.jpg other.jpg\n", "nope.jpg")])
def test_score_cli_errors(tiny_checkpoint, tower, tmp_path, content, message):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(content)
    proc = _cli("score", tower, "--pairs", pairs, "--weights", tiny_checkpoint, "--out", tmp_path / "s.csv")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and message in err and "Traceback" not in err


@pytest.mark.slow
def test_score_cli_unreadable_image(tiny_checkpoint, tower, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for p in sorted(tower.iterdir())[:2]:
        (folder / p.name).write_bytes(p.read_bytes())
    (folder / "broken.jpg").write_bytes(sorted(tower.iterdir())[0].read_bytes()[:2000])
    proc = _cli("score", folder, "--weights", tiny_checkpoint, "--out", tmp_path / "s.csv")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and "broken.jpg" in err and "Traceback" not in err
