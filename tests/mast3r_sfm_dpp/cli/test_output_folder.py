"""An output folder nobody can corrupt: for every command (run, pairwise, align, colmap, view) a call that fails
leaves a finished folder byte-for-byte as it was, a call on a busy folder stops at once naming the holder,
a successful call leaves only its own results, and a replay refuses weights other than those recorded.

The finished folder is built by hand (synthetic pair artefacts, a manifest, result files with recognisable
contents); the alignment, where one runs, is the synthetic truth, so that every test takes about a second.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from backbone.files import file_sha256
from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.cli.app import build_parser
from mast3r_sfm_dpp.cli.common import run_config
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.integrations.viewer.demo import truth_reconstruction
from mast3r_sfm_dpp.sfm import pipeline
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.images import ImageFile
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, pair_key
from mast3r_sfm_dpp.sfm.pairwise.job import PairwiseOutput
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseStats
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, RunManifest, align_output, from_artefacts, pairwise_run, reconstruct
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

REPO = Path(__file__).resolve().parents[3]
PRODUCER = "synthetic-producer"
HOLDER = """
import sys, time
from mast3r_sfm_dpp.core.lock import folder_lock
with folder_lock(sys.argv[1], "run"):
    print("locked", flush=True)
    time.sleep(60)
"""


@pytest.fixture(scope="module")
def scene():
    return make_scene(SyntheticConfig(n_images=4, width=64, height=48, preset="clean", seed=1))


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    """The weights-id memo goes to a fresh cache folder."""
    monkeypatch.setenv("MAST3R_SFM_DPP_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def weights(tmp_path) -> Path:
    path = tmp_path / "ckpt.pth"
    path.write_bytes(b"the weights of the finished run")
    return path


@pytest.fixture
def images(tmp_path, scene) -> Path:
    folder = tmp_path / "images"
    folder.mkdir()
    for k, name in enumerate(scene.names):
        Image.new("RGB", (64, 48), (60 * k, 90, 120)).save(folder / name)
    return folder


@pytest.fixture
def finished(tmp_path, scene, weights) -> OutputLayout:
    """An output folder as a finished run left it: artefacts, manifest (weights by content), results."""
    layout = OutputLayout(tmp_path / "out")
    store = ArtefactStore(layout.artefacts)
    hashes = {a.image_i: a.hash_i for a in scene.artefacts} | {a.image_j: a.hash_j for a in scene.artefacts}
    for art in scene.artefacts:
        store.save(pair_key(art.hash_i, art.hash_j, PRODUCER), art)
    config = RunConfig(weights=str(weights), weights_id=file_sha256(weights), viewer=False, sparse_only=True,
                       depth_maps=False, align=AlignConfig(level="coarse", niter1=10))
    RunManifest(config, images=None, inputs=[(n, hashes[n]) for n in scene.names],
                pairs=[(scene.names.index(a.image_i), scene.names.index(a.image_j)) for a in scene.artefacts],
                producer_id=PRODUCER).write(layout.config)
    comp = layout.component(0)
    comp.sparse_model.mkdir(parents=True)
    for path in (comp.sparse_ply, comp.cameras_json, comp.sparse_model / "cameras.bin", layout.report_json,
                 layout.report_png, layout.viewer, layout.pairs, layout.scene_graph_json, layout.scene_graph_csv):
        path.write_text(f"finished run: {path.name}")
    (layout.root / "notes.txt").write_text("the user's own notes")
    return layout


@pytest.fixture
def truth_aligner(monkeypatch, scene):
    """The alignment replaced by the synthetic truth (the pipeline around it is what is tested)."""
    monkeypatch.setattr(from_artefacts, "align_scene", lambda artefacts, graph, images, config, cache, progress:
                        truth_reconstruction(scene, graph))


def bad_pairs(tmp_path, images) -> Path:
    path = tmp_path / "pairs.txt"
    path.write_text(f"{sorted(os.listdir(images))[0]} img_typo.png\n")
    return path


# ------------------------------------------------------------------------- failed calls change nothing
RUN_FAILURES = {
    "pairs file naming an unknown image": lambda t, i, o, w: ["run", str(i), "--out", str(o), "--weights", str(w),
                                                              "--pairs", str(bad_pairs(t, i))],
    "missing weights": lambda t, i, o, w: ["run", str(i), "--out", str(o), "--weights", str(t / "nothing.pth")],
    "missing image folder": lambda t, i, o, w: ["run", str(t / "no_images"), "--out", str(o), "--weights", str(w)],
    "bad scene graph": lambda t, i, o, w: ["run", str(i), "--out", str(o), "--weights", str(w), "--graph", "swin-x"],
    "bad tau": lambda t, i, o, w: ["run", str(i), "--out", str(o), "--weights", str(w), "--tau", "1.5"],
    "pairwise with a bad pairs file": lambda t, i, o, w: ["pairwise", str(i), "--out", str(o), "--weights", str(w),
                                                          "--pairs", str(bad_pairs(t, i))],
    "align with a bad tau": lambda t, i, o, w: ["align", str(o), "--tau", "-1"],
    "view with no point": lambda t, i, o, w: ["view", str(o), "--max-points", "0"],
    "view of a folder that is no model": lambda t, i, o, w: ["view", str(o / "components")],
}


@pytest.mark.parametrize("case", RUN_FAILURES)
def test_failed_command_leaves_the_folder_byte_identical(case, tmp_path, images, finished, weights, tree_digest,
                                                         capsys):
    before = tree_digest(finished.root)
    code = main(["-q", *RUN_FAILURES[case](tmp_path, images, finished.root, weights)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:"), err
    assert tree_digest(finished.root) == before


def test_library_calls_with_wrong_arguments_change_nothing(finished, images, tree_digest):
    before = tree_digest(finished.root)
    with pytest.raises(TypeError, match="images"):
        reconstruct([images, images], finished.root)
    with pytest.raises(TypeError, match="RunConfig"):
        reconstruct(images, finished.root, {"tau": 0.5})
    with pytest.raises(TypeError, match="RunConfig"):
        align_output(finished.root, {"tau": 0.5})
    assert tree_digest(finished.root) == before
    assert RunManifest.read(finished.config).producer_id == PRODUCER  # still re-alignable


@pytest.mark.parametrize("stage", ["align", "export"])
def test_crash_mid_align_leaves_the_folder_byte_identical(stage, finished, truth_aligner, monkeypatch, tree_digest):
    def crash(*args, **kwargs):
        out = Path(args[1]) if stage == "export" else None
        if out is not None:  # half an export into the folder it was given
            (out / "components" / "000").mkdir(parents=True, exist_ok=True)
            (out / "components" / "000" / "sparse.ply").write_text("half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(from_artefacts, "align_scene" if stage == "align" else "export_reconstruction", crash)
    before = tree_digest(finished.root)
    with pytest.raises(OSError):
        align_output(finished.root, RunConfig(tau=0.3, viewer=False))
    assert tree_digest(finished.root) == before


def test_failed_colmap_rerun_leaves_the_folder_byte_identical(tmp_path, images, finished, tree_digest):
    pytest.importorskip("pycolmap")
    from mast3r_sfm_dpp.integrations.colmap.run import ColmapRunConfig, run_colmap
    from mast3r_sfm_dpp.integrations.colmap.stages import ColmapConfig

    before = tree_digest(finished.root)
    config = ColmapRunConfig(colmap=ColmapConfig(matcher="pairs", pairs_file=str(bad_pairs(tmp_path, images))))
    with pytest.raises(UserError, match="unknown image"):
        run_colmap(images, finished.root, None, config)
    with pytest.raises(UserError, match="does not exist"):
        run_colmap(tmp_path / "no_images", finished.root, None, ColmapRunConfig())
    assert tree_digest(finished.root) == before


# ------------------------------------------------------------------------- one command at a time
@pytest.fixture
def holder(finished):
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(finished.root)], stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=str(REPO)), cwd=REPO)
    assert proc.stdout.readline().strip() == "locked"
    yield proc
    proc.kill()
    proc.wait()


BUSY = {
    "run": lambda i, o, w: ["run", str(i), "--out", str(o), "--weights", str(w)],
    "pairwise": lambda i, o, w: ["pairwise", str(i), "--out", str(o), "--weights", str(w)],
    "run --backend colmap": lambda i, o, w: ["run", str(i), "--out", str(o), "--weights", str(w), "--backend",
                                             "colmap"],
    "align": lambda i, o, w: ["align", str(o)],
    "view": lambda i, o, w: ["view", str(o)],
    "view of a model inside": lambda i, o, w: ["view", str(o / "components" / "000" / "sparse")],
    "colmap": lambda i, o, w: ["colmap", str(i), "--out", str(o), "--weights", str(w)],
}


@pytest.mark.parametrize("command", BUSY)
def test_busy_folder_stops_at_once_naming_the_holder(command, holder, images, finished, weights, tree_digest, capsys):
    if "colmap" in command:
        pytest.importorskip("pycolmap")
    before = tree_digest(finished.root)
    assert main(["-q", *BUSY[command](images, finished.root, weights)]) == 2
    err = capsys.readouterr().err
    assert f"process {holder.pid}" in err and "busy" in err and str(finished.root) in err, err
    assert tree_digest(finished.root) == before


# ------------------------------------------------------------------------- one command's folder is its own
COLMAP_LEFTOVERS = ("sparse/0/cameras.bin", "summary.json", "database.db", "database.json", "database_filtered.db",
                    "scores.csv", "match_pairs.txt", "unfiltered/sparse/0/images.bin", "colmap/report.json",
                    "geo/geo_eval.json")


@pytest.mark.slow  # an export with report.png: about 5 s
def test_rerun_leaves_only_its_own_results(finished, truth_aligner, scene):
    for name in COLMAP_LEFTOVERS:
        (finished.root / name).parent.mkdir(parents=True, exist_ok=True)
        (finished.root / name).write_text("left by another command")
    (finished.root / "scores.csv.cache").mkdir()
    assert main(["-q", "align", str(finished.root), "--tau", "0.3"]) == 0
    for name in COLMAP_LEFTOVERS:
        assert not (finished.root / name.split("/")[0]).exists(), name
    assert (finished.root / "notes.txt").read_text() == "the user's own notes"
    assert (finished.root / "scores.csv.cache").is_dir() and finished.artefacts.is_dir()  # caches stay
    assert RunManifest.read(finished.config).config.tau == 0.3
    report = json.loads(finished.report_json.read_text())
    assert report["tau"] == 0.3 and report["num_registered"] == len(scene.names)
    assert sorted(p.name for p in finished.root.iterdir() if p.name.startswith(".")) == []  # no lock, no staging


def test_nothing_kept_replaces_the_results_with_its_record(finished, truth_aligner, capsys):
    assert main(["align", str(finished.root), "--tau", "1.0"]) == 3
    assert "no connected pair left" in capsys.readouterr().err
    assert not finished.components_dir.exists() and not finished.report_json.exists()
    assert not any(e["kept"] for e in json.loads(finished.scene_graph_json.read_text())["edges"])
    assert RunManifest.read(finished.config).config.tau == 1.0  # the folder describes what it holds


# ------------------------------------------------------------------------- weights recorded by content
@pytest.fixture
def fake_pairwise(monkeypatch, scene):
    """The pairwise job replaced by the synthetic scene's artefacts (the manifest around it is what is tested)."""
    hashes = {a.image_i: a.hash_i for a in scene.artefacts} | {a.image_j: a.hash_j for a in scene.artefacts}
    seen = []

    def job(job):
        seen.append(job.config.weights)
        files = [ImageFile(Path(job.images), n, (64, 48), hashes[n]) for n in scene.names]
        pairs = [(scene.names.index(a.image_i), scene.names.index(a.image_j)) for a in scene.artefacts]
        from mast3r_sfm_dpp.network import weights_id

        return PairwiseOutput(files, [], pairs, list(scene.artefacts), {}, PairwiseStats(loaded=len(pairs)),
                              weights_id(job.config.weights), "complete")

    monkeypatch.setattr(pairwise_run, "run_pairwise_job", job)
    return seen


def test_replay_from_another_folder_uses_the_recorded_weights(tmp_path, images, fake_pairwise, monkeypatch):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "ckpt.pth").write_bytes(b"checkpoint A")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "ckpt.pth").write_bytes(b"checkpoint B, another network")
    monkeypatch.chdir(tmp_path / "a")
    out = tmp_path / "out"
    (tmp_path / "a" / "pairs.txt").write_text("img_000.png img_001.png\n")
    assert main(["-q", "pairwise", str(images), "--out", str(out), "--weights", "ckpt.pth", "--pairs",
                 "pairs.txt"]) == 0
    saved = RunManifest.read(out / "config.json").config
    assert saved.weights == str(tmp_path / "a" / "ckpt.pth")  # absolute: a hint that does not depend on the cwd
    assert saved.weights_id == file_sha256(tmp_path / "a" / "ckpt.pth")
    assert saved.pairs_file == str(tmp_path / "a" / "pairs.txt")

    monkeypatch.chdir(tmp_path / "b")  # a file of the same name here: not the one replayed
    assert main(["-q", "pairwise", str(images), "--out", str(tmp_path / "out2"), "--config",
                 str(out / "config.json")]) == 0
    assert fake_pairwise[-1] == str(tmp_path / "a" / "ckpt.pth")


def test_replay_refuses_weights_whose_content_changed(tmp_path, images, finished, weights, fake_pairwise,
                                                      tree_digest, capsys):
    recorded = file_sha256(weights)
    weights.write_bytes(b"retrained: same path, other content")
    before = tree_digest(finished.root)
    assert main(["-q", "run", str(images), "--out", str(finished.root), "--config", str(finished.config)]) == 2
    err = capsys.readouterr().err
    assert recorded in err and file_sha256(weights) in err and str(weights) in err, err
    assert tree_digest(finished.root) == before and fake_pairwise == []  # refused before any work
    weights.unlink()
    assert main(["-q", "run", str(images), "--out", str(finished.root), "--config", str(finished.config)]) == 2
    assert recorded in capsys.readouterr().err and tree_digest(finished.root) == before


def test_weights_given_explicitly_replace_the_recorded_ones(tmp_path, finished, weights):
    other = tmp_path / "other.pth"
    other.write_bytes(b"another checkpoint")
    args = build_parser("run").parse_args(["run", "imgs", "--out", "x", "--config", str(finished.config),
                                           "--weights", str(other)])
    from mast3r_sfm_dpp.cli import run as run_command

    cfg = run_config(args, [p for paths in run_command.OPTIONS.values() for p in paths])
    assert cfg.weights == str(other) and cfg.weights_id is None
    assert pipeline.check_weights(cfg) == (str(other), None)
    with pytest.raises(UserError, match="not the ones the configuration records"):
        pipeline.check_weights(RunConfig(weights=str(other), weights_id=file_sha256(weights)))


def test_report_counts_images_not_model_memberships(scene):
    from mast3r_sfm_dpp.sfm.export.report import build_report
    from mast3r_sfm_dpp.sfm.filter import filter_graph

    recon = truth_reconstruction(scene, filter_graph(scene.artefacts, 0.3, images=scene.names))
    comp = recon.components[0]
    overlapping = type(comp)(list(comp.images[:2]), comp.sparse, comp.edges, dict(comp.stats))
    recon.components.append(overlapping)  # two models sharing two images (COLMAP can return such models)
    report = build_report(recon, None)
    assert report["num_registered"] == len(scene.names) == len({n for c in recon.components for n in c.names})
    assert report["num_images"] == len(scene.names) + len(recon.unregistered)
    assert np.isfinite(report["num_registered"])
