"""Pair-file readers on small files written here in the published formats."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.preprocess import PreprocessConfig, sfm_target_shapes
from mast3r_sfm_dpp.classifier.augment import AugmentConfig
from mast3r_sfm_dpp.classifier.datasets import (
    PairDataset,
    load_pair_set,
    load_pair_sets,
    read_pairs,
    read_pairs_csv,
    read_pairs_npy,
)
from mast3r_sfm_dpp.core.errors import UserError

SIDE_EFFECT_FILE = "side_effect_happened"


def _side_effect(path):  # what a hostile pickle would call on load
    open(path, "w").close()
    return "x"


class _Hostile:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return _side_effect, (self.path,)


def _images(root, names, size=(32, 24)):
    for name in names:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", size, (120, 30, 200)).save(root / name)


def test_doppelgangers_pairs_metadata_npy(tmp_path):
    # the published layout: object array, rows (image1, image2, label, number of matches)
    rows = np.array([["a/0001.jpg", "b/0002.jpg", 1, 412], ["a/0003.jpg", "c/0004.jpg", 0, np.int64(17)],
                     ["a/0005.jpg", "a/0006.jpg", np.int64(1), 0.0]], dtype=object)
    np.save(tmp_path / "train_pairs_noflip.npy", rows)
    assert read_pairs_npy(tmp_path / "train_pairs_noflip.npy") == [
        ("a/0001.jpg", "b/0002.jpg", 1), ("a/0003.jpg", "c/0004.jpg", 0), ("a/0005.jpg", "a/0006.jpg", 1)]


def test_npy_of_row_sequences_and_of_plain_strings(tmp_path):
    rows = np.empty(2, dtype=object)
    rows[0] = ["s1/x.jpg", "s1/y.jpg", 0]
    rows[1] = ("s2/x.jpg", "s2/y.jpg", 1.0, 3)
    np.save(tmp_path / "visym_test.npy", rows)
    assert read_pairs(tmp_path / "visym_test.npy") == [("s1/x.jpg", "s1/y.jpg", 0), ("s2/x.jpg", "s2/y.jpg", 1)]
    np.save(tmp_path / "strings.npy", np.array([["p.png", "q.png", "1"], ["p.png", "r.png", "0"]]))
    assert read_pairs(tmp_path / "strings.npy") == [("p.png", "q.png", 1), ("p.png", "r.png", 0)]


def test_npy_with_a_hostile_pickle_is_refused_without_running_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    marker = tmp_path / SIDE_EFFECT_FILE
    rows = np.array([["a.jpg", "b.jpg", 1, _Hostile(str(marker))]], dtype=object)
    np.save(tmp_path / "bad.npy", rows)
    assert not marker.exists()
    with pytest.raises(UserError, match=r"bad\.npy.*_side_effect.*nothing from the file was executed"):
        read_pairs_npy(tmp_path / "bad.npy")
    assert not marker.exists()


def test_npy_cells_other_than_str_and_numbers_are_rejected(tmp_path):
    np.save(tmp_path / "dict.npy", np.array([["a.jpg", "b.jpg", 1, {"k": 1}]], dtype=object))
    with pytest.raises(UserError, match=r"dict\.npy: row 0 holds a dict"):
        read_pairs_npy(tmp_path / "dict.npy")
    np.save(tmp_path / "none.npy", np.array([["a.jpg", "b.jpg", None]], dtype=object))
    with pytest.raises(UserError, match="NoneType"):
        read_pairs_npy(tmp_path / "none.npy")


@pytest.mark.parametrize("bad", [2, -1, 0.5, "yes", float("nan")])
def test_labels_other_than_0_1_are_rejected(tmp_path, bad):
    rows = np.array([["a.jpg", "b.jpg", 1], ["a.jpg", "c.jpg", bad]], dtype=object)
    np.save(tmp_path / "labels.npy", rows)
    with pytest.raises(UserError, match=r"labels\.npy: labels must be 1 \(true match\) or 0.*1 rows.*row 1"):
        read_pairs_npy(tmp_path / "labels.npy")


def test_many_bad_labels_listed_then_counted(tmp_path):
    (tmp_path / "p.csv").write_text("".join(f"a{i}.jpg,b{i}.jpg,{i + 2}\n" for i in range(8)))
    with pytest.raises(UserError, match=r"8 rows have other values: line 1: '2', .*line 5: '6' and 3 more"):
        read_pairs_csv(tmp_path / "p.csv")


def test_csv_with_header_comments_and_extra_columns(tmp_path):
    (tmp_path / "pairs.csv").write_text(
        "# made by hand\nimage1,image2,label,note\n\nx/1.jpg, x/2.jpg ,1,ok\nx/1.jpg,y/9.jpg,0,doppel\n")
    assert read_pairs(tmp_path / "pairs.csv") == [("x/1.jpg", "x/2.jpg", 1), ("x/1.jpg", "y/9.jpg", 0)]


@pytest.mark.parametrize("text, message", [
    ("a.jpg,b.jpg\n", "line 1 has 2 columns"),
    ("", "no pairs"),
    ("a.jpg,,1\n", "does not start with two image names"),
])
def test_csv_errors(tmp_path, text, message):
    (tmp_path / "p.csv").write_text(text)
    with pytest.raises(UserError, match=message):
        read_pairs_csv(tmp_path / "p.csv")


def test_unknown_or_missing_or_corrupt_files(tmp_path):
    with pytest.raises(UserError, match="pair file not found"):
        read_pairs(tmp_path / "nope.csv")
    (tmp_path / "p.txt").write_text("a b 1\n")
    with pytest.raises(UserError, match="unknown pair file type"):
        read_pairs(tmp_path / "p.txt")
    (tmp_path / "trunc.npy").write_bytes(b"\x93NUMPY\x01\x00")
    with pytest.raises(UserError, match=r"trunc\.npy: not a readable"):
        read_pairs(tmp_path / "trunc.npy")


def test_load_pair_set_resolves_images_and_reports_missing(tmp_path):
    _images(tmp_path / "imgs", ["a/1.jpg", "a/2.jpg", "b/3.jpg"])
    (tmp_path / "ok.csv").write_text("a/1.jpg,a/2.jpg,1\na/1.jpg,b/3.jpg,0\n")
    ps = load_pair_set(tmp_path / "ok.csv", tmp_path / "imgs")
    assert ps.name == "ok" and len(ps) == 2
    assert ps.pairs[1].image2 == (tmp_path / "imgs" / "b" / "3.jpg").absolute()
    assert [p.label for p in ps.pairs] == [1, 0] and {p.subset for p in ps.pairs} == {"ok"}

    (tmp_path / "missing.csv").write_text("".join(f"m{i}.jpg,a/1.jpg,1\n" for i in range(7)))
    with pytest.raises(UserError, match=r"missing\.csv: 7 of 8 images not found under .*imgs: m0\.jpg, .* and 2 more"):
        load_pair_set(tmp_path / "missing.csv", tmp_path / "imgs")
    assert len(load_pair_set(tmp_path / "missing.csv", tmp_path / "imgs", check_images=False)) == 7


def test_load_pair_sets_image_roots_and_unique_names(tmp_path):
    for d in ("one", "two"):
        _images(tmp_path / d, ["x.jpg", "y.jpg"])
        (tmp_path / d / "test.csv").write_text("x.jpg,y.jpg,1\n")
    sets = load_pair_sets([tmp_path / "one" / "test.csv", tmp_path / "two" / "test.csv"])
    assert [s.name for s in sets] == ["test", "test_2"]
    assert sets[1].pairs[0].image1 == (tmp_path / "two" / "x.jpg").absolute()
    with pytest.raises(UserError, match="2 image folders for 3 pair files"):
        load_pair_sets([tmp_path / "one" / "test.csv"] * 3, [tmp_path, tmp_path])


# ---------------------------------------------------------------------- PairDataset and augmentations
def _rgb_image(path, w, h, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path)
    return rgb


def test_pair_dataset_without_augmentation(tmp_path):
    a, b = _rgb_image(tmp_path / "a.png", 64, 48), _rgb_image(tmp_path / "b.png", 64, 48, seed=1)
    (tmp_path / "p.csv").write_text("a.png,b.png,0\n")
    ds = PairDataset(load_pair_set(tmp_path / "p.csv").pairs, PreprocessConfig(size=64))
    sample = ds[0]
    assert sample.label == 0 and sample.index == 0 and len(ds) == 1
    # 64 x 48 at size 64 needs neither resize nor crop: the tensors are the normalised pixels
    for img, rgb in ((sample.img1, a), (sample.img2, b)):
        expected = torch.from_numpy((rgb / 255.0 - 0.5) / 0.5).permute(2, 0, 1)[None].float()
        torch.testing.assert_close(img, expected, atol=1e-6, rtol=0)


def test_random_crop_draws_training_shapes_deterministically(tmp_path):
    _rgb_image(tmp_path / "land.png", 90, 60)
    _rgb_image(tmp_path / "port.png", 60, 90)
    (tmp_path / "p.csv").write_text("".join("land.png,land.png,1\nport.png,port.png,1\n" for _ in range(6)))
    pairs = load_pair_set(tmp_path / "p.csv").pairs
    ds = PairDataset(pairs, PreprocessConfig(size=64), AugmentConfig(random_crop=True), seed=3)
    allowed = {shape for _, shape in sfm_target_shapes(64)}
    assert allowed == {(48, 64), (32, 64), (16, 64)}
    drawn, first_epoch = set(), []
    for i in range(len(ds)):
        s = ds[i]
        shape = tuple(s.img1.shape[-2:])
        assert tuple(s.img2.shape[-2:]) == shape  # one resolution per pair
        landscape = shape if i % 2 == 0 else shape[::-1]
        assert landscape in allowed
        drawn.add(landscape)
        again = ds[i]
        assert torch.equal(again.img1, s.img1) and torch.equal(again.img2, s.img2)
        first_epoch.append(s.img1)
    assert len(drawn) > 1
    ds.set_epoch(1)
    assert any(ds[i].img1.shape != img.shape or not torch.equal(ds[i].img1, img) for i, img in enumerate(first_epoch))


def test_npy_whose_header_claims_a_huge_shape_is_refused_unread(tmp_path):
    import io
    import tracemalloc

    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<U20", "fortran_order": False, "shape": (10**9, 3)})
    path = tmp_path / "pairs.npy"
    path.write_bytes(header.getvalue() + b"\x00" * 240)
    tracemalloc.start()
    with pytest.raises(UserError, match="pairs.npy.*header says"):
        read_pairs(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 << 20
