"""``align OUT``: re-filter, re-align and re-export an output folder from its artefacts, without the network."""
from __future__ import annotations

import json

import pytest

from mast3r_sfm_dpp import network
from mast3r_sfm_dpp.cli import main
from mast3r_sfm_dpp.cli import run as run_command
from mast3r_sfm_dpp.cli.app import build_parser
from mast3r_sfm_dpp.cli.common import run_config
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import ArtefactStore, pair_key
from mast3r_sfm_dpp.sfm.pipeline import RunConfig, RunManifest
from mast3r_sfm_dpp.testing import SyntheticConfig, make_scene

PRODUCER = "synthetic-producer"


@pytest.fixture(scope="module")
def scene():
    """Two true arcs of 5 cameras; 2 doppelganger edges (score 0.1) and the true ones 0.95, some at 0.85."""
    return make_scene(SyntheticConfig(n_images=5, width=96, height=72, span_deg=100, graph="swin-2-noncyclic",
                                      preset="clean", doppelgangers=2, seed=4))


def _folder(scene, out, names_order=None):
    """An output folder as `pairwise` leaves it: artefacts, and the run manifest naming them."""
    layout = OutputLayout(out)
    store = ArtefactStore(layout.artefacts)
    names = names_order or scene.names
    hashes = {a.image_i: a.hash_i for a in scene.artefacts} | {a.image_j: a.hash_j for a in scene.artefacts}
    pairs = []
    for art in scene.artefacts:
        store.save(pair_key(art.hash_i, art.hash_j, PRODUCER), art)
        pairs.append((names.index(art.image_i), names.index(art.image_j)))
    config = RunConfig(viewer=False, align=AlignConfig(level="coarse", niter1=150))
    RunManifest(config, images=None, inputs=[(n, hashes[n]) for n in names], pairs=pairs,
                producer_id=PRODUCER).write(layout.config)
    return layout


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("align must not load the network")

    monkeypatch.setattr(network, "load_network", refuse)


def _edges(layout):
    return json.loads(layout.scene_graph_json.read_text())["edges"]


@pytest.mark.slow
def test_align_refilters_realigns_and_reexports(scene, tmp_path, no_network):
    layout = _folder(scene, tmp_path / "out")
    assert main(["-q", "align", str(layout.root)]) == 0
    dropped = {frozenset((e["image_i"], e["image_j"])) for e in _edges(layout) if not e["kept"]}
    assert dropped == {frozenset(p) for p in scene.doppelganger_pairs}
    comps = layout.components()
    assert len(comps) == 1 and comps[0].points_ply.is_file() and comps[0].cameras_json.is_file()
    cams = json.loads(comps[0].cameras_json.read_text())
    assert len(cams["images"] if isinstance(cams, dict) else cams) == len(scene.names)

    # the doppelganger filter off: the same artefacts now keep the doppelganger edges
    assert main(["-q", "align", str(layout.root), "--no-filter", "--level", "coarse"]) == 0
    assert all(e["kept"] for e in _edges(layout))
    saved = RunManifest.read(layout.config).config
    assert not saved.filter_enabled and saved.align.niter1 == 150  # given options saved, the rest kept


def test_tau_above_every_score_stops_with_the_record(scene, tmp_path, no_network, capsys):
    layout = _folder(scene, tmp_path / "out")
    assert main(["align", str(layout.root), "--tau", "0.99"]) == 3
    assert "no connected pair left" in capsys.readouterr().err
    assert not any(e["kept"] for e in _edges(layout))


def test_missing_artefact_and_missing_manifest_are_clear_errors(scene, tmp_path, capsys):
    assert main(["align", str(tmp_path / "nothing")]) == 2
    assert "no run manifest" in capsys.readouterr().err
    layout = _folder(scene, tmp_path / "out")
    victim = scene.artefacts[0]
    ArtefactStore(layout.artefacts).path(pair_key(victim.hash_i, victim.hash_j, PRODUCER)).unlink()
    assert main(["align", str(layout.root)]) == 2
    err = capsys.readouterr().err
    assert f"{victim.image_i} {victim.image_j}" in err and "rerun `pairwise`" in err


def test_run_config_option_reproduces_a_run(scene, tmp_path):
    layout = _folder(scene, tmp_path / "out")
    args = build_parser("run").parse_args(["run", "imgs", "--out", "x", "--config", str(layout.config), "--tau", "0.5"])
    cfg = run_config(args, [path for paths in run_command.OPTIONS.values() for path in paths])
    saved = RunManifest.read(layout.config).config
    assert cfg.tau == 0.5 and cfg.align == saved.align and cfg.viewer == saved.viewer == False  # noqa: E712
