"""``pairwise video.mp4`` then ``align OUT`` with the tiny network: frames extracted, chosen, paired in sequence."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mast3r_sfm_dpp.sfm.scene_graph.graphs import make_pairs, sequential_graph

REPO = Path(__file__).resolve().parents[3]
SIZE = 224


def run(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "mast3r_sfm_dpp", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900)


@pytest.mark.slow
def test_video_frames_go_through_the_pipeline(write_video, checkpoint, tmp_path):
    video = write_video(tmp_path / "walk.mp4", n=6, blurred=(2,), duplicates=(4,))
    out = tmp_path / "out"
    proc = run(["-q", "pairwise", str(video), "--out", str(out), "--weights", str(checkpoint), "--size", str(SIZE),
                "--tau", "0", "--every", "1"])
    assert proc.returncode == 0, proc.stderr
    used = [f"frame_{k:06d}_t{k / 10:08.3f}s.jpg" for k in range(6) if k not in (2, 4)]
    assert sorted(p.name for p in (out / "frames").iterdir()) == used
    manifest = json.loads((out / "config.json").read_text())
    assert [name for name, _ in manifest["inputs"]] == used
    assert manifest["images"] == str((out / "frames").resolve())
    assert sorted(map(tuple, manifest["pairs"])) == sorted(make_pairs(len(used), sequential_graph(len(used))))
    reasons = {f["index"]: f["reason"] for f in manifest["video"]["frames"] if not f["used"]}
    assert sorted(reasons) == [2, 4] and reasons[2].startswith("blurred") and reasons[4].startswith("near-dup")

    proc = run(["-q", "align", str(out), "--level", "coarse", "--niter1", "100", "--no-viewer"])
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["video"]["source"] == str(video.resolve())
    assert report["video"]["used"] == 4 and report["video"]["skipped"] == 2
    assert {f["name"] for f in report["video"]["frames"] if f["used"]} == set(used)
