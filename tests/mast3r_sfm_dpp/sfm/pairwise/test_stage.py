"""The pairwise stage on disk: resume after a crash, corrupt/stale artefacts, geometry policy, contents.

Five 64x48 crops of the reference cup photo and the tiny reference checkpoint: every pair costs a
fraction of a second. Recomputation is counted on the network itself (rows through ``model.decode``,
rows through the 3D heads), never on the stage's own statistics alone.
"""
from __future__ import annotations

import shutil
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from backbone.checkpoint import load_model
from backbone.inference import PairInference
from backbone.preprocess import PreprocessConfig
from mast3r_sfm_dpp.sfm.images import discover_images, validate_images
from mast3r_sfm_dpp.sfm.pairwise.artefact import GEOMETRY_KEYS, ArtefactStore, pair_key
from mast3r_sfm_dpp.sfm.pairwise.stage import PairwiseConfig, compute_artefacts

PRE = PreprocessConfig(size=64)
SHAPE = (48, 64)  # network (H, W) of a 64x48 image at size 64
PAIRS = list(combinations(range(5), 2))

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


def write_crops(reference: Path, manifest: dict, folder: Path, n: int = 5) -> None:
    """``n`` overlapping 64x48 views (PNG) cut from the reference cup photo."""
    src = Image.open(reference / manifest["cases"][0]["q"]).convert("RGB").resize((160, 120))
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        src.crop((12 * k, 7 * k, 12 * k + 64, 7 * k + 48)).save(folder / f"view{k}.png")


@pytest.fixture(scope="module")
def images(reference, manifest, tmp_path_factory):
    folder = tmp_path_factory.mktemp("stage_images")
    write_crops(reference, manifest, folder)
    return validate_images(discover_images(folder))[0]


@pytest.fixture(scope="module")
def reference_run(model, images, tmp_path_factory):
    """An uninterrupted run with geometry for every pair: (store folder, artefacts)."""
    root = tmp_path_factory.mktemp("reference_store")
    arts, stats = compute_artefacts(images, PAIRS, model, "tiny", ArtefactStore(root), config(geometry="all"), PRE,
                                    progress=False)
    assert stats.computed == len(PAIRS) and stats.with_geometry == len(PAIRS)
    return root, arts


def config(**kw) -> PairwiseConfig:
    return PairwiseConfig(device="cpu", batch_size=2, **kw)


class Counter:
    """Counts rows through ``model.decode`` and through the 3D heads (branch 1)."""

    def __init__(self, model, monkeypatch):
        self.decoded = self.heads = 0
        decode, head_3d = model.decode, model.head_3d

        def counted_decode(tok1, *args, **kw):
            self.decoded += tok1.shape[0]
            return decode(tok1, *args, **kw)

        def counted_head(branch, tokens, shape):
            self.heads += tokens[0].shape[0] if branch == 1 else 0
            return head_3d(branch, tokens, shape)

        monkeypatch.setattr(model, "decode", counted_decode)
        monkeypatch.setattr(model, "head_3d", counted_head)

    @property
    def pairs(self) -> float:
        """Unordered pairs decoded (two rows each: both orders)."""
        return self.decoded / 2


def copy_store(src: Path, dst: Path) -> ArtefactStore:
    shutil.copytree(src, dst)
    return ArtefactStore(dst)


def assert_same(a, b) -> None:
    """Two artefacts of the same pair agree (batch composition may change float rounding)."""
    assert (a.image_i, a.image_j, a.hash_i, a.hash_j) == (b.image_i, b.image_j, b.hash_i, b.hash_j)
    np.testing.assert_allclose(a.probs, b.probs, atol=1e-5)
    assert a.has_geometry == b.has_geometry
    if a.has_geometry:
        for key in GEOMETRY_KEYS:
            if key.startswith(("pts", "conf")):
                np.testing.assert_allclose(a.geometry[key].astype(np.float32), b.geometry[key].astype(np.float32),
                                           rtol=2e-3, atol=1e-4, err_msg=key)
        ma = set(map(tuple, np.concatenate([a.geometry["xy_i"], a.geometry["xy_j"]], 1).tolist()))
        mb = set(map(tuple, np.concatenate([b.geometry["xy_i"], b.geometry["xy_j"]], 1).tolist()))
        assert len(ma & mb) >= 0.99 * max(len(ma), len(mb))


def key_of(images, i: int, j: int, cfg: PairwiseConfig) -> str:
    return pair_key(images[i].sha256, images[j].sha256, cfg.producer_id("tiny", PRE))


class CrashingStore(ArtefactStore):
    """A store whose ``save`` raises after ``limit`` successful saves (a run killed mid-way)."""

    def __init__(self, root, limit: int):
        super().__init__(root)
        self.limit, self.saves = limit, 0

    def save(self, key, artefact):
        if self.saves == self.limit:
            raise RuntimeError("simulated crash")
        self.saves += 1
        return super().save(key, artefact)


@pytest.mark.slow
def test_resume_after_crash_recomputes_only_missing_pairs(model, images, reference_run, tmp_path, monkeypatch):
    _, ref = reference_run
    with pytest.raises(RuntimeError, match="simulated crash"):
        compute_artefacts(images, PAIRS, model, "tiny", CrashingStore(tmp_path, limit=4), config(geometry="all"), PRE,
                          progress=False)
    store = ArtefactStore(tmp_path)
    assert len(store.keys()) == 4
    count = Counter(model, monkeypatch)
    arts, stats = compute_artefacts(images, PAIRS, model, "tiny", store, config(geometry="all"), PRE, progress=False)
    assert count.pairs == len(PAIRS) - 4 and count.heads == 2 * (len(PAIRS) - 4)
    assert (stats.loaded, stats.computed) == (4, len(PAIRS) - 4)
    for a, b in zip(arts, ref):
        assert_same(a, b)
    count.decoded = 0
    compute_artefacts(images, PAIRS, model, "tiny", store, config(geometry="all"), PRE, progress=False)
    assert count.decoded == 0  # a third run computes nothing


def test_corrupt_and_foreign_artefacts_are_recomputed(model, images, reference_run, tmp_path, monkeypatch, caplog):
    root, ref = reference_run
    store = copy_store(root, tmp_path / "store")
    cfg = config(geometry="all")
    truncated = store.path(key_of(images, 0, 1, cfg))
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    # pair (2, 3)'s file replaced by pair (0, 4)'s: right name, other images inside
    shutil.copyfile(store.path(key_of(images, 0, 4, cfg)), store.path(key_of(images, 2, 3, cfg)))
    count = Counter(model, monkeypatch)
    arts, stats = compute_artefacts(images, PAIRS, model, "tiny", store, cfg, PRE, progress=False)
    assert count.pairs == 2 and stats.computed == 2
    assert "unreadable" in caplog.text and "belongs to other images" in caplog.text
    for a, b in zip(arts, ref):
        assert_same(a, b)
    assert store.load(key_of(images, 2, 3, cfg)).image_j == images[3].name


def test_changed_image_bytes_or_producer_recompute(model, images, reference_run, tmp_path, monkeypatch):
    root, _ = reference_run
    store = copy_store(root, tmp_path / "store")
    folder = tmp_path / "images"
    shutil.copytree(images[0].root, folder)
    with Image.open(folder / images[2].name) as im:  # one pixel changed: other bytes, so other keys
        pixels = np.array(im)
    pixels[0, 0] = 255 - pixels[0, 0]
    Image.fromarray(pixels).save(folder / images[2].name)
    edited = validate_images(discover_images(folder))[0]
    count = Counter(model, monkeypatch)
    compute_artefacts(edited, PAIRS, model, "tiny", store, config(geometry="all"), PRE, progress=False)
    assert count.pairs == sum(2 in p for p in PAIRS)  # only the 4 pairs of the edited image
    count.decoded = 0
    arts, _ = compute_artefacts(images, PAIRS[:1], model, "tiny", store, config(geometry="all", precision="float32"),
                                PRE, progress=False)
    assert count.pairs == 1 and arts[0].geometry["pts_ii"].dtype == np.float32  # other producer: recomputed


@pytest.mark.slow
def test_geometry_only_for_kept_pairs_and_upgrade_when_tau_lowered(model, images, reference_run, tmp_path,
                                                                   monkeypatch):
    _, ref = reference_run
    scores = np.array([a.score for a in ref])
    tau = float(np.median(scores))
    kept = scores >= tau
    assert 0 < kept.sum() < len(PAIRS)
    store = ArtefactStore(tmp_path)
    count = Counter(model, monkeypatch)
    arts, _ = compute_artefacts(images, PAIRS, model, "tiny", store, config(), PRE, progress=False, tau=tau)
    assert [a.has_geometry for a in arts] == kept.tolist()
    assert count.heads == 2 * kept.sum()  # the 3D/descriptor heads ran for the kept pairs only
    np.testing.assert_allclose([a.score for a in arts], scores, atol=1e-5)

    count.decoded = count.heads = 0
    arts, stats = compute_artefacts(images, PAIRS, model, "tiny", store, config(), PRE, progress=False,
                                    tau=float(scores.min()))
    assert all(a.has_geometry for a in arts)
    assert count.pairs == (~kept).sum() == stats.computed  # only the score-only artefacts were upgraded
    for a, b in zip(arts, ref):
        assert_same(a, b)

    count.decoded = count.heads = 0
    arts, _ = compute_artefacts(images, PAIRS, model, "tiny", ArtefactStore(tmp_path / "none"), config(geometry="none"),
                                PRE, progress=False)
    assert count.heads == 0 and not any(a.has_geometry for a in arts)


def test_artefact_contents(model, images, reference_run):
    root, arts = reference_run
    runner = PairInference(model, device="cpu", progress=False)
    runner.encode_images({k: PRE.load(im.path) for k, im in enumerate(images)})
    direct = runner.run_pairs([(0, 3)], geometry=True)[0].geometry
    art = arts[PAIRS.index((0, 3))]
    s = art.partner_stride
    H, W = SHAPE
    g = art.geometry
    assert art.shape_i == art.shape_j == SHAPE
    assert g["pts_ii"].shape == (H, W, 3) and g["pts_ii"].dtype == np.float16 and g["conf_ii"].shape == (H, W)
    assert g["pts_ji"].shape == (H // s, W // s, 3) and g["conf_ij"].shape == (H // s, W // s)
    # self maps at full resolution, partner maps sampled at pixel centres s//2 + k*s
    np.testing.assert_allclose(g["pts_ii"], direct.ii.pts3d.numpy().astype(np.float16), rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(g["pts_ji"], direct.ji.pts3d.numpy()[s // 2::s, s // 2::s].astype(np.float16),
                               rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(g["conf_ij"], direct.ij.conf.numpy()[s // 2::s, s // 2::s], rtol=1e-4)
    assert (g["conf_ii"] >= 1).all() and ((0 <= art.probs) & (art.probs <= 1)).all()
    for a in arts:  # matches: integer pixels inside both images, one confidence each, no repeats
        xy_i, xy_j = a.geometry["xy_i"], a.geometry["xy_j"]
        assert len(xy_i) > 0 and xy_i.dtype == np.int32 and a.geometry["match_conf"].shape == (len(xy_i),)
        for xy in (xy_i, xy_j):
            assert (xy >= 0).all() and (xy[:, 0] < W).all() and (xy[:, 1] < H).all()
        assert len(np.unique(np.concatenate([xy_i, xy_j], 1), axis=0)) == len(xy_i)
    # the store keeps one file per unordered pair; asking for (j, i) returns the same pair swapped
    assert len(ArtefactStore(root).keys()) == len(PAIRS)
    swapped, stats = compute_artefacts(images, [(3, 0)], model, "tiny", ArtefactStore(root), config(geometry="all"),
                                       PRE, progress=False)
    assert stats.loaded == 1 and swapped[0].image_i == images[3].name
    np.testing.assert_array_equal(swapped[0].probs, art.probs[[2, 3, 0, 1]])
    np.testing.assert_array_equal(swapped[0].geometry["xy_i"], g["xy_j"])


@pytest.mark.slow
def test_a_tight_encoding_budget_recomputes_encodings_not_pairs(model, images, reference_run, tmp_path, caplog):
    _, ref = reference_run
    caplog.set_level("INFO", logger="mast3r_sfm_dpp.sfm.pairwise")
    one = compute_artefacts(images, PAIRS, model, "tiny", ArtefactStore(tmp_path / "b"),
                            PairwiseConfig(device="cpu", batch_size=1, geometry="all", encoding_budget_mb=1e-6), PRE,
                            progress=False)
    _, unbounded = compute_artefacts(images, PAIRS, model, "tiny", ArtefactStore(tmp_path / "c"),
                                     config(geometry="all", encoding_budget_mb=None), PRE, progress=False)
    arts, tight = one
    assert unbounded.encoded == 5 and unbounded.recomputed == 0  # each image encoded once
    assert tight.computed == len(PAIRS) and tight.encoded == 5 + tight.recomputed >= 5
    for a, b in zip(arts, ref):
        assert_same(a, b)
    assert "recomputed" in caplog.text and "on disk" in caplog.text  # encodings and the disk estimate logged


def test_the_old_name_of_compute_artefacts_warns_and_works():
    from mast3r_sfm_dpp.sfm.pairwise import stage

    with pytest.warns(DeprecationWarning, match="compute_artefacts"):
        old = stage.run_pairwise
    assert old is compute_artefacts
    with pytest.raises(AttributeError):
        stage.no_such_name  # noqa: B018
