"""The two image front-ends of MASt3R, bit-exact with the official tensors.

* :func:`load_image` - the ``load_images`` style (dust3r loader, used by the demos and the COLMAP-side
  script): EXIF orientation, Pillow resize of the uint8 image (LANCZOS when shrinking, BICUBIC otherwise),
  centre crop to multiples of 16 (a square image becomes 4:3), then normalisation.
* :func:`load_image_sfm` - the MASt3R-SfM front-end (``scene_prepare_images``): normalisation first, centre
  crop of the *original* to the closest training aspect ratio, then a bilinear antialiased resize of the
  float tensor to 512 x {384, 336, 288, 256, 160} (transposed for portrait images). The official code
  ignores EXIF orientation; so does this one unless ``exif=True``.

Both keep portrait images portrait (natural layout, ``landscape_only=False``) and return a
:class:`PreprocessedImage` whose ``to_orig`` maps network pixel centres to original pixel centres
(integer pixel-centre convention, :mod:`mast3r_sfm_dpp.core.types`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal, get_args

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageOps

from backbone.errors import UserError

PATCH = 16
"""Network patch size: crops are multiples of it."""

SFM_RATIOS = (Fraction(4, 3), Fraction(32, 21), Fraction(16, 9), Fraction(2, 1), Fraction(16, 5))
"""Landscape aspect ratios (W/H) of the MASt3R-SfM front-end; 512 x {384, 336, 288, 256, 160} at size 512."""

MIN_SIZE, MAX_SIZE = 32, 2048
"""Network long sides accepted (multiples of :data:`PATCH`; MASt3R checkpoints are trained at 512)."""

MAX_ASPECT = 8.0
"""Most elongated image accepted (long side / short side); beyond it the network input would be a
sliver (or, at size 224, a huge resize)."""

MAX_PIXELS = 100_000_000
"""Largest decoded image accepted (W x H), checked from the file header before decoding."""

Frontend = Literal["loader", "sfm"]
FRONTENDS: tuple[str, ...] = get_args(Frontend)
"""Names of the front-ends, as used by :class:`PreprocessConfig`."""

ImageSource = str | os.PathLike | Image.Image


@dataclass
class PreprocessedImage:
    """One image ready for the network."""

    img: torch.Tensor
    """(1, 3, H, W) float32 in [-1, 1] (``(x / 255 - 0.5) / 0.5``)."""
    true_shape: np.ndarray
    """(1, 2) int32 ``[[H, W]]``."""
    to_orig: np.ndarray
    """(3, 3) float64: network pixel centre ``(x, y, 1)`` -> original pixel centre (after EXIF rotation
    when it was applied)."""
    orig_size: tuple[int, int]
    """Original ``(W, H)`` (after EXIF rotation when it was applied)."""
    rgb: np.ndarray
    """(H, W, 3) uint8 network-resolution view of ``img``, for colouring points."""
    to_orig_official: np.ndarray | None = None
    """(3, 3) float64 matrix the official MASt3R-SfM front-end returns (``load_image_sfm`` only; else
    ``None``). It maps corner-origin network coordinates (pixel centre ``+ 0.5``) to corner-origin
    original coordinates, but uses the unrounded crop offset ``(W - crop_W) / 2`` where the crop itself
    starts at ``int(round(...))``: half a pixel off on an axis where ``W - crop_W`` is odd. Kept for
    parity with official exports; use ``to_orig``."""

    @property
    def shape(self) -> tuple[int, int]:
        """Network-resolution ``(H, W)``."""
        return int(self.true_shape[0, 0]), int(self.true_shape[0, 1])


@dataclass(frozen=True)
class PreprocessConfig:
    """Which front-end prepares the images, and at what size."""

    frontend: Frontend = "loader"
    """``'loader'`` (:func:`load_image`, the MASt3R-SfM demo loader, EXIF-aware) or ``'sfm'``
    (:func:`load_image_sfm`, the Doppelgangers++ MASt3R-SfM integration). Default ``'loader'``."""
    size: int = 512
    """Long side of the network image (512 for MASt3R checkpoints; ``'loader'`` also accepts 224, the
    short-side DUSt3R-224 rule). Default 512."""
    square_ok: bool = False
    """``'loader'`` only: keep square images square instead of cropping them to 4:3. Default False."""
    exif: bool | None = None
    """Apply the EXIF orientation tag. ``None`` (default) = the official behaviour of the front-end
    (``'loader'``: yes, ``'sfm'``: no)."""

    def __post_init__(self) -> None:
        if not isinstance(self.frontend, str) or self.frontend not in FRONTENDS:
            raise UserError(f"frontend: unknown preprocessing front-end {self.frontend!r} "
                            f"(choose from {', '.join(FRONTENDS)})")
        if not isinstance(self.square_ok, bool):
            raise TypeError(f"PreprocessConfig.square_ok must be true or false, got {self.square_ok!r}")
        if self.exif is not None and not isinstance(self.exif, bool):
            raise TypeError(f"PreprocessConfig.exif must be true, false or None, got {self.exif!r}")
        if isinstance(self.size, bool) or not isinstance(self.size, int) or not MIN_SIZE <= self.size <= MAX_SIZE \
                or self.size % PATCH:
            raise UserError(f"size (long side of the network image) must be a multiple of {PATCH} in "
                            f"{MIN_SIZE}..{MAX_SIZE}, got {self.size!r}")
        if self.frontend == "sfm" and min(h for _, (h, _w) in sfm_target_shapes(self.size)) < PATCH:
            raise UserError(f"size {self.size} is too small for the 'sfm' front-end (its 16:5 target would be "
                            f"thinner than {PATCH} pixels); use at least 64")
        if self.frontend == "sfm" and self.square_ok:
            raise UserError("square_ok only applies to the 'loader' front-end")

    @property
    def use_exif(self) -> bool:
        """The resolved EXIF flag."""
        return self.frontend == "loader" if self.exif is None else self.exif

    def id(self) -> str:
        """Stable identifier of the preprocessing (part of artefact cache keys)."""
        return f"{self.frontend}-s{self.size}-sq{int(self.square_ok)}-exif{int(self.use_exif)}"

    def check_size(self, width: int, height: int, source: str = "image") -> None:
        """Raise :class:`UserError` (naming ``source`` and why) if a ``width`` x ``height`` image cannot be
        prepared: more than :data:`MAX_PIXELS`, more elongated than :data:`MAX_ASPECT`, or a crop thinner
        than one patch."""
        long_side, short_side = max(width, height), min(width, height)
        if short_side < 1 or width * height > MAX_PIXELS:
            raise UserError(f"{source}: image of {width}x{height} pixels is outside 1..{MAX_PIXELS // 10**6} "
                            f"megapixels")
        if long_side / short_side > MAX_ASPECT:
            raise UserError(f"{source}: image of {width}x{height} is too elongated (aspect ratio "
                            f"{long_side / short_side:.1f}, at most {MAX_ASPECT:g})")
        if self.frontend == "loader" and self.size != 224 and round(short_side * self.size / long_side) < PATCH:
            raise UserError(f"{source}: image of {width}x{height} is too elongated for a {self.size} network input")

    def load(self, source: ImageSource) -> PreprocessedImage:
        """Prepare one image with this configuration (its size checked from the header before decoding)."""
        self.check_size(*image_size(source), source=_source_name(source))
        if self.frontend == "loader":
            return load_image(source, self.size, square_ok=self.square_ok, exif=self.use_exif)
        return load_image_sfm(source, self.size, exif=self.use_exif)


# ---------------------------------------------------------------------- shared pieces
def image_size(source: ImageSource) -> tuple[int, int]:
    """Stored ``(W, H)`` of an image, from the file header only (nothing is decoded)."""
    if isinstance(source, Image.Image):
        return source.size
    try:
        with Image.open(source) as image:
            return image.size
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise UserError(f"{os.fspath(source)}: cannot read image ({exc})") from None


def to_rgb(image: Image.Image) -> Image.Image:
    """8-bit RGB of any Pillow mode: 16-bit and 32-bit integer images (``I;16*``, ``I``) are scaled from
    their bit depth to 8 bits, float images (``F``) from [0, 1] (or from their range when it exceeds
    it), palettes with transparency go through RGBA; alpha is dropped (not composited)."""
    if image.mode.startswith("I") or image.mode == "F":
        values = np.asarray(image, dtype=np.float64)
        if image.mode == "F":
            lo, hi = (0.0, 1.0) if values.size == 0 or (values.min() >= 0 and values.max() <= 1) \
                else (float(values.min()), float(values.max()))
        else:
            lo, hi = 0.0, 65535.0 if image.mode.startswith("I;16") or values.max(initial=0) <= 65535 \
                else float(2**32 - 1)
        scaled = np.clip(np.round((values - lo) * 255.0 / max(hi - lo, 1e-12)), 0, 255).astype(np.uint8)
        return Image.fromarray(scaled, "L").convert("RGB")
    if image.mode == "P" and "transparency" in image.info:
        image = image.convert("RGBA")
    return image.convert("RGB")


def open_rgb(source: ImageSource, exif: bool) -> Image.Image:
    """Decode ``source`` (path or PIL image) to an RGB image; optionally apply its EXIF orientation.

    Alpha is dropped (not composited), as Pillow's ``convert('RGB')`` and the official loaders do; other
    modes are converted by :func:`to_rgb` (a 16-bit image is scaled to 8 bits, not clipped to white).
    """
    if isinstance(source, Image.Image):
        return to_rgb(ImageOps.exif_transpose(source) if exif else source)
    try:
        with Image.open(source) as image:
            if exif:
                image = ImageOps.exif_transpose(image)
            return to_rgb(image)
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise UserError(f"{os.fspath(source)}: cannot read image ({exc})") from None


def normalize(rgb: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, H, W) float32 ``(x / 255 - 0.5) / 0.5``, the official float32 ops in order."""
    t = torch.from_numpy(np.array(rgb)).permute(2, 0, 1).float().div(255)
    return ((t - 0.5) / 0.5)[None].contiguous()


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """(1, 3, H, W) float in [-1, 1] -> (H, W, 3) uint8 (rounded)."""
    x = (img[0].permute(1, 2, 0) * 0.5 + 0.5) * 255
    return x.round().clamp(0, 255).to(torch.uint8).numpy()


def resize_to_source(resized_size: tuple[int, int], source_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) pixel-centre map from an image resized to ``resized_size`` (W, H) back to ``source_size``.

    Pillow and ``interpolate(align_corners=False)`` both place output pixel ``u`` at source coordinate
    ``(u + 0.5) * W_src / W_out - 0.5``.
    """
    sx, sy = source_size[0] / resized_size[0], source_size[1] / resized_size[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def crop_to_source(offset: tuple[int, int]) -> np.ndarray:
    """(3, 3) map from a crop starting at integer ``offset`` (x, y) back to the uncropped image."""
    return np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])


def _true_shape(h: int, w: int) -> np.ndarray:
    return np.array([[h, w]], dtype=np.int32)


def _source_name(source: ImageSource) -> str:
    if isinstance(source, Image.Image):
        return getattr(source, "filename", "") or "<PIL image>"
    return os.fspath(source)


# ---------------------------------------------------------------------- load_images style
def load_image(source: ImageSource, size: int = 512, square_ok: bool = False, exif: bool = True) -> PreprocessedImage:
    """The official ``load_images`` front-end for one image.

    ``size == 224``: the short side becomes ~224 and the centre square is kept (224 x 224). Any other
    size: the long side becomes ``size`` and the centre crop is rounded down to multiples of 16; an
    exactly square resized image is cropped to 4:3 unless ``square_ok``. Each axis is resized to
    ``round(dim * target / long_side)`` with LANCZOS when shrinking, BICUBIC when enlarging or equal.
    """
    image = open_rgb(source, exif)
    w1, h1 = image.size
    long_side = max(w1, h1)
    target = round(size * max(w1 / h1, h1 / w1)) if size == 224 else size
    resample = Image.Resampling.LANCZOS if long_side > target else Image.Resampling.BICUBIC
    image = image.resize(tuple(int(round(d * target / long_side)) for d in (w1, h1)), resample)
    w, h = image.size
    cx, cy = w // 2, h // 2
    if size == 224:
        half_w = half_h = min(cx, cy)
    else:
        half_w, half_h = ((2 * cx) // PATCH) * (PATCH // 2), ((2 * cy) // PATCH) * (PATCH // 2)
        if w == h and not square_ok:
            half_h = 3 * half_w // 4
    if half_w == 0 or half_h == 0:
        raise UserError(f"{_source_name(source)}: image of {w1}x{h1} is too elongated for a {size} network input")
    box = (cx - half_w, cy - half_h, cx + half_w, cy + half_h)
    rgb = np.array(image.crop(box))
    to_orig = resize_to_source((w, h), (w1, h1)) @ crop_to_source(box[:2])
    return PreprocessedImage(normalize(rgb), _true_shape(*rgb.shape[:2]), to_orig, (w1, h1), rgb)


# ---------------------------------------------------------------------- MASt3R-SfM style
def sfm_target_shapes(size: int = 512) -> list[tuple[Fraction, tuple[int, int]]]:
    """Landscape ``(ratio W/H, (H, W))`` targets of the MASt3R-SfM front-end at long side ``size``.

    The short side is ``size / ratio`` rounded down to a multiple of 16 (exact at 512: 384, 336, 288,
    256, 160).
    """
    return [(r, (int(size / r) // PATCH * PATCH, size)) for r in SFM_RATIOS]


def sfm_crop(w: int, h: int, size: int = 512) -> tuple[tuple[int, int, int, int], tuple[int, int]]:
    """Crop box ``(x0, y0, crop_W, crop_H)`` of a ``w`` x ``h`` original and the target ``(H, W)``.

    The ratio closest to ``w / h`` is chosen among :data:`SFM_RATIOS` (their inverses for portrait,
    ``h > w``; a square image counts as landscape and gets 4:3). An image whose (long, short) size is
    already a target is used whole, without resizing. Because the distance is measured on ``w / h``
    in both cases, an aspect ratio very close to the midpoint of two candidates (e.g. 1.4222..1.4286
    between 4:3 and 32:21) picks a different target than its transpose; elsewhere the choice is
    symmetric.
    """
    targets = sfm_target_shapes(size)
    portrait = h > w
    if (max(w, h), min(w, h)) in {(tw, th) for _, (th, tw) in targets}:
        return (0, 0, w, h), (h, w)
    ratios = [float(1 / r) if portrait else float(r) for r, _ in targets]
    aspect = w / h
    best = min(range(len(ratios)), key=lambda i: abs(aspect - ratios[i]))
    ratio, (th, tw) = ratios[best], targets[best][1]
    crop_w, crop_h = w, h
    if aspect > ratio:
        crop_w = int(h * ratio)
    elif aspect < ratio:
        crop_h = int(w / ratio)
    x0, y0 = int(round((w - crop_w) / 2)), int(round((h - crop_h) / 2))
    return (x0, y0, crop_w, crop_h), ((tw, th) if portrait else (th, tw))


def load_image_sfm(source: ImageSource, size: int = 512, exif: bool = False) -> PreprocessedImage:
    """The official MASt3R-SfM front-end (``scene_prepare_images``) for one image.

    Centre crop to the closest training aspect ratio (:func:`sfm_crop`), then resize of the normalised
    float tensor with ``interpolate(mode='bilinear', antialias=True, align_corners=False)`` (torchvision's
    tensor ``Resize``). ``exif=False`` (default) reproduces the official code, which ignores the EXIF
    orientation.
    """
    image = open_rgb(source, exif)
    w1, h1 = image.size
    (x0, y0, cw, ch), target = sfm_crop(w1, h1, size)
    # Normalisation is element-wise, so cropping the uint8 array first gives the same floats.
    img = normalize(np.asarray(image)[y0:y0 + ch, x0:x0 + cw])
    if target != (ch, cw):
        img = F.interpolate(img, size=target, mode="bilinear", align_corners=False, antialias=True)
    th, tw = target
    to_orig = crop_to_source((x0, y0)) @ resize_to_source((tw, th), (cw, ch))
    official = np.array([[cw / tw, 0.0, (w1 - cw) / 2], [0.0, ch / th, (h1 - ch) / 2], [0.0, 0.0, 1.0]])
    return PreprocessedImage(img, _true_shape(th, tw), to_orig, (w1, h1), to_uint8(img), official)
