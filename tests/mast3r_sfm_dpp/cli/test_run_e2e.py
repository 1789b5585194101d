"""``run`` end to end on real photos (a subset of the cup set) with the tiny reference network.

The network is the tiny reference one with its points moved in front of the cameras (the ``checkpoint``
fixture of ``conftest.py``). What is checked is the pipeline — every output exists, parses and is
consistent — not the quality of a random network.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mast3r_sfm_dpp.sfm.export.colmap_model import read_model

REPO = Path(__file__).resolve().parents[3]
SIZE = 224
N_IMAGES = 4


@pytest.fixture(scope="module")
def photos(photo_subset):
    folder = photo_subset("yan2017_cup", N_IMAGES)
    (folder / "notes.txt").write_text("not an image")
    return folder


def command(photos, out, checkpoint):
    """The run of these tests; one alignment thread, so that two runs on the same artefacts give the same cameras
    (threaded sums in another order moved them by up to 3e-2 on a loaded 2-core machine)."""
    return [sys.executable, "-m", "mast3r_sfm_dpp", "run", str(photos), "--out", str(out), "--weights",
            str(checkpoint), "--size", str(SIZE), "--tau", "0", "--level", "coarse", "--glb", "--threads", "1"]


def run(cmd, **kw):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=900, **kw)


@pytest.fixture(scope="module")
def finished(photos, checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    proc = run(command(photos, out, checkpoint) + ["-q"])
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_all_outputs_exist_and_parse(finished, photos):
    names = sorted(p.name for p in photos.glob("*.jpg"))
    manifest = json.loads((finished / "config.json").read_text())
    config = manifest["config"]
    assert config["tau"] == 0.0 and config["preprocess"]["size"] == SIZE
    assert [name for name, _ in manifest["inputs"]] == names
    assert len(manifest["pairs"]) == N_IMAGES * (N_IMAGES - 1) // 2
    graph = json.loads((finished / "scene_graph.json").read_text())
    assert len(graph["edges"]) == N_IMAGES * (N_IMAGES - 1) // 2
    for e in graph["edges"]:
        assert {"image_i", "image_j", "probs", "score", "kept"} <= set(e) and len(e["probs"]) == 4
    kept = [line.split() for line in (finished / "pairs.txt").read_text().splitlines()]
    assert len(kept) == sum(e["kept"] for e in graph["edges"]) > 0
    report = json.loads((finished / "report.json").read_text())
    assert "notes.txt" in json.dumps(report)  # the skipped non-image file is listed
    assert (finished / "report.png").stat().st_size > 0 and (finished / "viewer.html").is_file()
    comps = sorted((finished / "components").iterdir())
    assert comps
    registered = []
    for comp in comps:
        cloud = trimesh.load(comp / "points.ply")
        assert len(cloud.vertices) > 0 and np.isfinite(cloud.vertices).all()
        cams = json.loads((comp / "cameras.json").read_text())
        model = read_model(comp / "sparse")
        assert {im.name for im in model.images.values()} == {c["name"] for c in cams["images"]}
        registered += [c["name"] for c in cams["images"]]
        assert read_model(comp / "sparse" / "text").images.keys() == model.images.keys()
        for cam in model.cameras.values():  # COLMAP cameras at the original resolution (1067x800)
            assert (cam.width, cam.height) == (1067, 800)
        assert len(trimesh.load(comp / "scene.glb").geometry) > 0
        depth = sorted(p.name for p in (comp / "depth").glob("*.npz"))  # one depth map per registered image
        assert depth == sorted(f"{c['name']}.npz" for c in cams["images"])
    assert sorted(registered + list(report["unregistered"])) == sorted(names + ["notes.txt"])
    assert report["unregistered"]["notes.txt"]


@pytest.mark.slow
def test_interrupted_run_resumes_without_recomputing(photos, checkpoint, finished, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(command(photos, out, checkpoint), cwd=REPO, env=env, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)
    deadline = time.time() + 600
    while time.time() < deadline and len(list((out / "artefacts").glob("*/*.npz"))) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    done = {p: p.stat().st_mtime_ns for p in (out / "artefacts").glob("*/*.npz")}
    assert 2 <= len(done) < N_IMAGES * (N_IMAGES - 1) // 2, "the kill did not land mid-way"
    proc = run(command(photos, out, checkpoint) + ["-v"])
    assert proc.returncode == 0, proc.stderr
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())  # finished pairs were not recomputed
    assert f"{len(done)} of {N_IMAGES * (N_IMAGES - 1) // 2} pairs cached" in proc.stderr
    worst = 0.0
    for comp in sorted((finished / "components").iterdir()):  # same result as the uninterrupted run, up to
        ours = json.loads((out / "components" / comp.name / "cameras.json").read_text())["images"]
        ref = json.loads((comp / "cameras.json").read_text())["images"]  # float noise of other batch layouts
        assert [c["name"] for c in ours] == [c["name"] for c in ref]
        for a, b in zip(ours, ref):
            for key in ("K", "cam2world"):
                # with one alignment thread the resumed run gave the same cameras bit for bit (2 pairs cached);
                # the margin is for CPUs whose kernels round differently with the batch layout (the random
                # network's pairs disagree, and the global initialisation weighs all of them)
                np.testing.assert_allclose(a[key], b[key], rtol=5e-3, atol=5e-3)
                worst = max(worst, float(np.abs(np.subtract(a[key], b[key])).max()))
    print(f"\n{len(done)} pairs cached before the kill; largest camera difference {worst:.2g}")


@pytest.mark.slow
def test_align_reruns_the_later_stages_without_the_network(finished, tmp_path):
    """`align OUT --tau T` on a finished run: re-filtered record, new components, no network (weights renamed away)."""
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    manifest = json.loads((out / "config.json").read_text())
    manifest["config"]["weights"] = str(tmp_path / "gone.pth")  # loading the network would fail
    (out / "config.json").write_text(json.dumps(manifest))
    scores = sorted(e["score"] for e in json.loads((finished / "scene_graph.json").read_text())["edges"])
    tau = (scores[0] + scores[1]) / 2  # drops exactly the lowest-scoring pair
    proc = run([sys.executable, "-m", "mast3r_sfm_dpp", "-q", "align", str(out), "--tau", str(tau),
                "--level", "coarse"])
    assert proc.returncode in (0, 3), proc.stderr
    edges = json.loads((out / "scene_graph.json").read_text())["edges"]
    assert [e["score"] >= tau for e in edges] == [e["kept"] or e["reason"].startswith("too few") for e in edges]
    assert sum(not e["kept"] for e in edges) >= 1
    assert json.loads((out / "config.json").read_text())["config"]["tau"] == tau


@pytest.mark.slow
def test_colmap_backend_on_the_same_artefacts(photos, checkpoint, finished, tmp_path):
    """``run --backend colmap`` on real photos, resuming from the finished run's artefacts.

    The random network's matches are mostly wrong, so COLMAP's RANSAC keeps few and its mapper may find
    no model; what is checked is the database built from the real artefacts (original resolution, one
    match list per kept pair) and that the outcome is either a consistent model or a clear stop.
    """
    pycolmap = pytest.importorskip("pycolmap")
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    done = {p: p.stat().st_mtime_ns for p in (out / "artefacts").glob("*/*.npz")}
    proc = run([arg for arg in command(photos, out, checkpoint) if arg != "--glb"] + ["--backend", "colmap"])
    assert all(p.stat().st_mtime_ns == t for p, t in done.items())  # the pairwise stage was not run again
    kept = [line.split() for line in (finished / "pairs.txt").read_text().splitlines()]
    db = pycolmap.Database.open(str(out / "database.db"))
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        assert sorted(images.values()) == sorted(p.name for p in photos.glob("*.jpg"))
        for image_id in images:
            kp = db.read_keypoints(image_id)
            assert len(kp) > 0 and (kp[:, 0] >= 0).all() and (kp[:, 0] <= 1067).all() and (kp[:, 1] <= 800).all()
        assert db.num_matched_image_pairs() == len(kept)
    finally:
        db.close()
    if proc.returncode == 3:
        assert "not registered by the COLMAP mapper" in proc.stderr and "Traceback" not in proc.stderr
        return
    assert proc.returncode == 0, proc.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["backend"]["name"] == "colmap"
    for comp in report["components"]:
        model = read_model(out / comp["folder"] / "sparse")
        assert sorted(im.name for im in model.images.values()) == sorted(comp["images"])
