"""Input discovery and validation."""
from __future__ import annotations

import hashlib
import logging

import numpy as np
import pytest
from PIL import Image

from backbone.preprocess import load_image
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.sfm.images import discover_images, scan_folder, validate_images


def _jpeg(path, w=64, h=48, seed=0):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path, quality=90)
    return path


def test_missing_folder(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        discover_images(tmp_path / "nope")
    (tmp_path / "file.jpg").write_bytes(b"x")
    with pytest.raises(UserError, match="not a folder"):
        discover_images(tmp_path / "file.jpg")


def test_empty_folder(tmp_path):
    with pytest.raises(UserError, match="no image files"):
        discover_images(tmp_path)


def test_discovery_sorts_filters_and_lists_skipped(tmp_path, caplog):
    for name in ("b.JPG", "a.png", "c.TiFf", "d.webp", "e.bmp", "f.jpeg"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "notes.txt").write_text("hi")
    (tmp_path / "cameras.json").write_text("{}")
    (tmp_path / ".hidden.jpg").write_bytes(b"")
    sub = tmp_path / "sub"
    sub.mkdir()
    (sub / "g.jpg").write_bytes(b"")
    (tmp_path / ".git").mkdir()
    (tmp_path / ".git" / "h.jpg").write_bytes(b"")
    with caplog.at_level(logging.INFO, logger="mast3r_sfm_dpp.sfm.images"):
        files = discover_images(tmp_path)
    assert [f.name for f in files] == ["a.png", "b.JPG", "c.TiFf", "d.webp", "e.bmp", "f.jpeg"]
    assert files[0].path == tmp_path / "a.png"
    assert "cameras.json" in caplog.text and "notes.txt" in caplog.text
    assert scan_folder(tmp_path).skipped == ["cameras.json", "notes.txt"]
    assert [f.name for f in discover_images(tmp_path, recursive=True)] == [
        "a.png", "b.JPG", "c.TiFf", "d.webp", "e.bmp", "f.jpeg", "sub/g.jpg"]


def test_one_image_is_not_enough(tmp_path):
    _jpeg(tmp_path / "only.jpg")
    (tmp_path / "readme.md").write_text("x")
    with pytest.raises(UserError, match=r"1 valid image\(s\) of 1.*at least 2") as exc:
        validate_images(discover_images(tmp_path))
    assert str(tmp_path) in str(exc.value)


def test_truncated_jpeg_skip_and_fail(tmp_path):
    for i in range(3):
        _jpeg(tmp_path / f"img{i}.jpg", 256, 192, seed=i)
    data = (tmp_path / "img1.jpg").read_bytes()
    (tmp_path / "img1.jpg").write_bytes(data[: len(data) // 2])
    (tmp_path / "fake.png").write_bytes(b"\x89PNG not really")
    files = discover_images(tmp_path)
    good, bad = validate_images(files, on_error="skip")
    assert [f.name for f in good] == ["img0.jpg", "img2.jpg"]
    assert set(bad) == {"img1.jpg", "fake.png"} and "truncated" in bad["img1.jpg"]
    for f in good:
        assert f.sha256 == hashlib.sha256(f.path.read_bytes()).hexdigest()
        assert f.size == (256, 192)
    with pytest.raises(UserError, match="fake.png"):
        validate_images(files, on_error="fail")
    with pytest.raises(UserError, match="img1.jpg.*truncated"):
        validate_images([f for f in files if f.name != "fake.png"], on_error="fail")
    with pytest.raises(UserError, match="on_error"):
        validate_images(files, on_error="ignore")


def test_png_with_alpha_loads_as_rgb(tmp_path):
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 256, (384, 512, 4), dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "alpha.png")
    _jpeg(tmp_path / "plain.jpg")
    good, bad = validate_images(discover_images(tmp_path))
    assert not bad and [f.name for f in good] == ["alpha.png", "plain.jpg"]
    out = load_image(good[0].path, 512)  # 512x384 needs neither resize nor crop
    assert out.img.shape == (1, 3, 384, 512)
    np.testing.assert_array_equal(out.rgb, rgba[..., :3])  # alpha dropped, colours untouched


@pytest.mark.parametrize("recursive", [False, True])
def test_broken_links_are_skipped_with_a_reason_not_lost(tmp_path, recursive):
    for i in range(2):
        _jpeg(tmp_path / f"img{i}.jpg", seed=i)
    (tmp_path / "loop.jpg").symlink_to(tmp_path / "loop.jpg")
    (tmp_path / "gone.jpg").symlink_to(tmp_path / "deleted.jpg")
    (tmp_path / "good link.jpg").symlink_to(tmp_path / "img0.jpg")
    files = discover_images(tmp_path, recursive=recursive)
    assert [f.name for f in files] == ["gone.jpg", "good link.jpg", "img0.jpg", "img1.jpg", "loop.jpg"]
    good, bad = validate_images(files)
    assert [f.name for f in good] == ["good link.jpg", "img0.jpg", "img1.jpg"]
    assert "symbolic link loop" in bad["loop.jpg"]
    assert "dangling symbolic link" in bad["gone.jpg"] and "deleted.jpg" in bad["gone.jpg"]


@pytest.mark.parametrize("name", ["IMG 0001.jpg", "Photo (1).jpg", "a  b.jpg"])
def test_names_with_inner_spaces_are_valid(tmp_path, name):
    _jpeg(tmp_path / name)
    _jpeg(tmp_path / "other.jpg", seed=1)
    good, bad = validate_images(discover_images(tmp_path))
    assert name in [f.name for f in good] and not bad


@pytest.mark.parametrize("name", ["tab\there.jpg", " lead.jpg", "line\nbreak.jpg"])
def test_names_no_line_format_can_hold_are_skipped_with_a_reason(tmp_path, name):
    for i in range(2):
        _jpeg(tmp_path / f"img{i}.jpg", seed=i)
    _jpeg(tmp_path / name, seed=3)
    good, bad = validate_images(discover_images(tmp_path))
    assert len(good) == 2 and name in bad and "rename the file" in bad[name]
