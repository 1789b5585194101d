"""The two front-ends against the official tensors, plus EXIF, portrait, square and ``to_orig`` checks."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from backbone.preprocess import PreprocessConfig, load_image, load_image_sfm, sfm_crop
from mast3r_sfm_dpp.core.errors import UserError


def _cases(manifest):
    return [(case, side) for case in manifest["cases"] for side in ("p", "q")]


# ---------------------------------------------------------------------- reference tensors
def test_front_ends_match_reference(reference, manifest):
    checked = 0
    for case, side in _cases(manifest):
        ref = np.load(reference / case["npz"])
        path = reference / case[side]
        out = load_image(path, case["size"])
        assert out.img.dtype == torch.float32
        assert out.img.shape == ref[f"img_{side}"].shape, case["name"]
        assert np.abs(out.img.numpy() - ref[f"img_{side}"]).max() <= 1e-6, (case["name"], side)
        assert out.true_shape.dtype == np.int32
        np.testing.assert_array_equal(out.true_shape, ref[f"true_shape_{side}"])
        checked += 1
        if f"map_img_{side}" in ref.files:
            sfm = load_image_sfm(path, case["size"])
            assert sfm.img.shape == ref[f"map_img_{side}"].shape
            assert np.abs(sfm.img.numpy() - ref[f"map_img_{side}"]).max() <= 1e-6, (case["name"], side)
            np.testing.assert_array_equal(sfm.true_shape, ref[f"map_true_shape_{side}"])
            np.testing.assert_allclose(sfm.to_orig_official, ref[f"map_to_orig_{side}"], rtol=0, atol=1e-9)
            checked += 1
    assert checked >= 2


def test_rgb_view_matches_normalised_tensor(reference, manifest):
    case = manifest["cases"][-1]
    for fn in (load_image, load_image_sfm):
        out = fn(reference / case["p"], case["size"])
        back = out.rgb.astype(np.float32).transpose(2, 0, 1)[None] / 127.5 - 1
        assert out.rgb.dtype == np.uint8 and out.rgb.shape == (*out.shape, 3)
        assert np.abs(back - out.img.numpy()).max() <= 0.5 / 127.5 + 1e-6


# ---------------------------------------------------------------------- synthetic images
def _pattern(w: int, h: int, seed: int = 0) -> Image.Image:
    """Smooth but asymmetric colour pattern (so rotations and flips are visible)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / max(w, h)
    chans = [np.sin(6 * x + 2 * y + rng.uniform(0, 3)), np.cos(3 * x * y + 5 * y), x ** 2 - y]
    a = np.stack([(c - c.min()) / (np.ptp(c) + 1e-9) for c in chans], -1)
    return Image.fromarray((a * 255).round().astype(np.uint8))


def _blobs(w: int, h: int, centres, sigma: float) -> Image.Image:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    a = sum(np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma ** 2)) for cx, cy in centres)
    return Image.fromarray(np.repeat(np.round(a * 255).clip(0, 255).astype(np.uint8)[..., None], 3, -1))


# EXIF orientation tag -> the transpose that displays the stored pixels upright (EXIF 2.3 spec)
EXIF_TO_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180, 4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE, 6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


@pytest.mark.parametrize("orientation", sorted(EXIF_TO_TRANSPOSE))
def test_exif_orientation(tmp_path, orientation):
    path = tmp_path / f"o{orientation}.jpg"
    exif = Image.Exif()
    exif[0x0112] = orientation
    _pattern(120, 80).save(path, quality=95, exif=exif)
    stored = Image.open(path).convert("RGB")  # decoded pixels, orientation not applied
    upright = Image.fromarray(np.asarray(stored.transpose(EXIF_TO_TRANSPOSE[orientation])))  # no EXIF left
    got = load_image(path, 224)
    want = load_image(upright, 224)
    np.testing.assert_array_equal(got.img.numpy(), want.img.numpy())
    assert got.orig_size == upright.size
    # the MASt3R-SfM front-end ignores EXIF unless asked (official behaviour)
    np.testing.assert_array_equal(load_image_sfm(path).img.numpy(), load_image_sfm(stored).img.numpy())
    np.testing.assert_array_equal(load_image_sfm(path, exif=True).img.numpy(), load_image_sfm(upright).img.numpy())


def test_portrait_stays_portrait():
    landscape = _pattern(1000, 750, seed=3)
    portrait = landscape.transpose(Image.Transpose.TRANSPOSE)
    for fn in (load_image, load_image_sfm):
        a, b = fn(landscape), fn(portrait)
        assert a.shape == (384, 512) and b.shape == (512, 384)
        # the transposed crop is the crop of the transposed image
        np.testing.assert_array_equal(b.to_orig[:2, [1, 0, 2]], a.to_orig[[1, 0]])
        diff = np.abs(a.img.numpy() - b.img.numpy().transpose(0, 1, 3, 2))
        if fn is load_image_sfm:
            assert diff.max() <= 1e-6  # float resize: only the order of the two separable passes differs
        else:
            # Pillow rounds to uint8 between its horizontal and vertical pass: at most one level apart
            assert diff.max() <= 1 / 127.5 + 1e-6


def test_square_image_cropped_to_4_3():
    square = _pattern(600, 600, seed=5)
    out = load_image(square, 512)
    assert out.shape == (384, 512)
    full = np.asarray(square.resize((512, 512), Image.Resampling.LANCZOS))
    np.testing.assert_array_equal(out.rgb, full[64:448])  # the centre 4:3 band
    assert load_image(square, 512, square_ok=True).shape == (512, 512)
    sfm = load_image_sfm(square)
    assert sfm.shape == (384, 512)
    np.testing.assert_allclose(sfm.to_orig @ [0, 0, 1], [600 / 1024 - 0.5, 75 + 450 / 768 - 0.5, 1])


def test_to_orig_closed_form():
    # 1024x840 -> resized 512x420 (x0.5), crop rows 2..418 -> pixel centre (u, v) -> (2u + 0.5, 2(v + 2) + 0.5)
    out = load_image(_pattern(1024, 840), 512)
    assert out.shape == (416, 512) and out.orig_size == (1024, 840)
    np.testing.assert_allclose(out.to_orig, [[2, 0, 0.5], [0, 2, 4.5], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize("size", [(1334, 1000), (1067, 801), (333, 250), (801, 1203), (700, 700), (1500, 560)])
def test_to_orig_maps_pixel_centres(size):
    """Blob centroids found at network resolution land on the blob centres drawn in the original."""
    w, h = size
    sigma = max(w, h) / 60
    centres = [(0.3 * w + 0.37, 0.4 * h + 0.21), (0.7 * w - 0.13, 0.55 * h + 0.44), (0.5 * w, 0.5 * h)]
    image = _blobs(w, h, centres, sigma)
    for fn in (load_image, load_image_sfm):
        out = fn(image)
        g = out.rgb[..., 0].astype(np.float64)
        r = int(3 * sigma * max(out.shape) / max(w, h)) + 2
        inv = np.linalg.inv(out.to_orig)
        for cx, cy in centres:
            u0, v0 = np.round((inv @ [cx, cy, 1])[:2]).astype(int)
            win = g[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
            vv, uu = np.mgrid[v0 - r:v0 + r + 1, u0 - r:u0 + r + 1]
            u, v = (win * uu).sum() / win.sum(), (win * vv).sum() / win.sum()
            np.testing.assert_allclose((out.to_orig @ [u, v, 1])[:2], [cx, cy], atol=0.06, err_msg=fn.__name__)


@pytest.mark.parametrize("w,h,box,target", [
    (1920, 1080, (0, 0, 1920, 1080), (288, 512)),   # exactly 16:9
    (1500, 1000, (0, 8, 1500, 984), (336, 512)),    # 1.5 is closest to 32/21: crop rows
    (1334, 1000, (0, 0, 1333, 1000), (384, 512)),   # offset round(0.5) = 0
    (1336, 1000, (2, 0, 1333, 1000), (384, 512)),   # offset round(1.5) = 2
    (1600, 500, (0, 0, 1600, 500), (160, 512)),     # 16:5
    (1080, 1920, (0, 0, 1080, 1920), (512, 288)),   # portrait, exactly 9:16
    (1000, 1400, (0, 34, 1000, 1333), (512, 384)),  # portrait, closest 3:4, offset round(33.5) = 34
    (512, 336, (0, 0, 512, 336), (336, 512)),       # already a network size: used as is
    (384, 512, (0, 0, 384, 512), (512, 384)),
    (900, 900, (0, 112, 900, 675), (384, 512)),     # square counts as landscape -> 4:3
])
def test_sfm_crop_table(w, h, box, target):
    assert sfm_crop(w, h) == (box, target)


def test_config_id_and_dispatch():
    image = _pattern(640, 480)
    loader, sfm = PreprocessConfig(), PreprocessConfig(frontend="sfm")
    assert loader.id() == "loader-s512-sq0-exif1" and sfm.id() == "sfm-s512-sq0-exif0"
    assert PreprocessConfig(frontend="sfm", exif=True).id() != sfm.id()
    np.testing.assert_array_equal(sfm.load(image).img.numpy(), load_image_sfm(image).img.numpy())
    np.testing.assert_array_equal(loader.load(image).img.numpy(), load_image(image).img.numpy())
    for bad in (dict(frontend="colmap"), dict(size=500), dict(frontend="sfm", square_ok=True)):
        with pytest.raises(UserError):
            PreprocessConfig(**bad)


def test_unreadable_file_names_it(tmp_path):
    path = tmp_path / "broken.jpg"
    path.write_bytes(b"not an image")
    with pytest.raises(UserError, match="broken.jpg"):
        load_image(path)
