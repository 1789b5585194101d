"""Every Pillow mode becomes correct 8-bit RGB, and images that cannot be prepared are refused from their
header, before any decoding (a 1x20000 image must not take gigabytes, a 16-bit PNG must not turn white)."""
from __future__ import annotations

import struct
import tracemalloc
import zlib

import numpy as np
import pytest
from PIL import Image

from backbone.errors import UserError
from backbone.preprocess import MAX_ASPECT, PreprocessConfig, image_size, to_rgb

GRADIENT16 = (np.arange(48 * 64, dtype=np.float64).reshape(48, 64) * 65535 / (48 * 64 - 1)).astype(np.uint16)
EXPECTED8 = np.round(GRADIENT16 / 65535 * 255).astype(np.uint8)


def test_16_bit_png_is_scaled_not_clipped(tmp_path):
    path = tmp_path / "g16.png"
    Image.fromarray(GRADIENT16).save(path)
    assert Image.open(path).mode.startswith("I")
    rgb = PreprocessConfig(size=64).load(path).rgb
    assert rgb.shape == (48, 64, 3)
    np.testing.assert_allclose(rgb[..., 0].astype(int), EXPECTED8.astype(int), atol=1)
    assert rgb.mean() == pytest.approx(127.5, abs=1.5)  # Pillow's convert('RGB') makes it almost all white


@pytest.mark.parametrize("mode", ["I;16", "I", "F"])
def test_wide_modes(mode):
    if mode == "F":
        image = Image.fromarray((GRADIENT16 / 65535).astype(np.float32), "F")
    elif mode == "I":
        image = Image.fromarray(GRADIENT16.astype(np.int32), "I")
    else:
        image = Image.fromarray(GRADIENT16)
    rgb = np.asarray(to_rgb(image))
    assert rgb.dtype == np.uint8 and rgb.shape == (48, 64, 3)
    np.testing.assert_allclose(rgb[..., 1].astype(int), EXPECTED8.astype(int), atol=1)


def test_float_image_beyond_unit_range_uses_its_range():
    values = np.linspace(-10, 30, 48 * 64, dtype=np.float32).reshape(48, 64)
    rgb = np.asarray(to_rgb(Image.fromarray(values, "F")))
    assert rgb.min() == 0 and rgb.max() == 255


def test_palette_with_transparency_la_and_cmyk():
    palette = Image.new("P", (8, 8), 3)
    palette.putpalette([0, 0, 0, 10, 20, 30, 40, 50, 60, 200, 100, 50] + [0] * (256 * 3 - 12))
    palette.info["transparency"] = 3
    assert np.asarray(to_rgb(palette))[0, 0].tolist() == [200, 100, 50]  # colour kept, alpha dropped
    la = Image.merge("LA", [Image.new("L", (4, 4), 90), Image.new("L", (4, 4), 0)])
    assert np.asarray(to_rgb(la))[0, 0].tolist() == [90, 90, 90]
    cmyk = Image.new("CMYK", (4, 4), (0, 255, 255, 0))  # pure red
    assert np.asarray(to_rgb(cmyk))[0, 0].tolist() == [255, 0, 0]


def test_rgb_is_unchanged():
    rgb = np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    np.testing.assert_array_equal(np.asarray(to_rgb(Image.fromarray(rgb))), rgb)


@pytest.mark.parametrize("size", [(1, 20000), (20000, 1), (100, 1000)])
@pytest.mark.parametrize("frontend,net", [("loader", 512), ("loader", 224), ("sfm", 512)])
def test_elongated_images_are_refused_cheaply(size, frontend, net, tmp_path):
    path = tmp_path / "thin.png"
    Image.new("RGB", size, (10, 20, 30)).save(path)
    tracemalloc.start()
    with pytest.raises(UserError, match="too elongated") as err:
        PreprocessConfig(frontend=frontend, size=net).load(path)
    assert tracemalloc.get_traced_memory()[1] < 32 << 20
    tracemalloc.stop()
    assert str(path) in str(err.value)


def test_aspect_limit_itself_is_accepted(tmp_path):
    path = tmp_path / "wide.png"
    Image.new("RGB", (int(64 * MAX_ASPECT), 64)).save(path)
    assert PreprocessConfig(size=512).load(path).shape == (64, 512)


def png_header_only(path, width: int, height: int) -> None:
    """A PNG whose header announces ``width`` x ``height`` with no pixel data (decoding would fail)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


def test_huge_image_is_refused_from_its_header(tmp_path):
    path = tmp_path / "huge.png"
    png_header_only(path, 12000, 10000)  # 120 MP: over our limit, under Pillow's own
    with pytest.warns(Image.DecompressionBombWarning):
        assert image_size(path) == (12000, 10000)
    with pytest.raises(UserError, match="megapixels"), pytest.warns(Image.DecompressionBombWarning):
        PreprocessConfig().load(path)
    png_header_only(path, 30000, 20000)  # Pillow refuses to open it at all: still a UserError naming the file
    with pytest.raises(UserError, match="huge.png"):
        PreprocessConfig().load(path)


@pytest.mark.parametrize("size", [0, 16, 100, 4096, 10**5, -512])
def test_size_bounds(size):
    with pytest.raises(UserError, match="size"):
        PreprocessConfig(size=size)


def test_sfm_needs_a_size_its_targets_fit():
    with pytest.raises(UserError, match="sfm"):
        PreprocessConfig(frontend="sfm", size=48)
    assert PreprocessConfig(frontend="loader", size=48).size == 48
