"""Training augmentations of the labelled pairs: random resized crop among the training aspect ratios, colour jitter.

NumPy/PyTorch ops only (no torchvision); every draw comes from the generator the caller passes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentations (all off by default). Random draws depend only on (seed, epoch, index)."""

    random_crop: bool = False
    """Crop each pair to one of the training resolutions of :func:`backbone.preprocess.sfm_target_shapes`
    (512 x 384/336/288/256/160 at size 512; transposed for portrait images), drawn uniformly per pair:
    each image gets a window of that aspect ratio covering ``crop_scale`` of the largest such window,
    at a uniform random position, resized (bilinear, antialiased) to the resolution. Replaces the
    front-end's centre crop. Default False."""
    crop_scale: tuple[float, float] = (0.7, 1.0)
    """Range of the window's side relative to the largest window of the drawn aspect ratio. Default (0.7, 1)."""
    color_jitter: bool = False
    """Per-image colour jitter in this order: brightness, contrast, saturation, hue. Default False."""
    brightness: float = 0.4
    """Brightness factor drawn from ``[1 - b, 1 + b]``. Default 0.4."""
    contrast: float = 0.4
    """Contrast factor drawn from ``[1 - c, 1 + c]`` (blend with the mean grey level). Default 0.4."""
    saturation: float = 0.4
    """Saturation factor drawn from ``[1 - s, 1 + s]`` (blend with the grey image). Default 0.4."""
    hue: float = 0.1
    """Hue shift drawn from ``[-h, h]`` turns of the colour wheel. Default 0.1."""

    @property
    def enabled(self) -> bool:
        return self.random_crop or self.color_jitter


def random_resized_crop(img: torch.Tensor, target: tuple[int, int], scale: tuple[float, float],
                        rng: np.random.Generator) -> torch.Tensor:
    """(1, 3, H, W) image -> (1, 3, h, w) random window of aspect ``w/h`` resized to ``target = (h, w)``.

    A landscape ``target`` is transposed for a portrait image. The window side is a fraction drawn from
    ``scale`` of the largest window of that aspect ratio; its position is uniform.
    """
    H, W = img.shape[-2:]
    th, tw = target if W >= H else target[::-1]
    s = rng.uniform(*scale)
    cw = min(W, H * tw / th) * s
    cw, ch = max(1, int(round(cw))), max(1, int(round(cw * th / tw)))
    ch = min(ch, H)
    y0, x0 = int(rng.integers(H - ch + 1)), int(rng.integers(W - cw + 1))
    window = img[..., y0:y0 + ch, x0:x0 + cw]
    return F.interpolate(window, size=(th, tw), mode="bilinear", align_corners=False, antialias=True)


def color_jitter(img: torch.Tensor, brightness: float, contrast: float, saturation: float, hue: float
                 ) -> torch.Tensor:
    """Jitter a (1, 3, H, W) image in [-1, 1]: factors for brightness/contrast/saturation, hue shift in turns.

    Works on ``[0, 1]`` colours, clamping after each step; grey = ITU-R 601 luma.
    """
    x = (img * 0.5 + 0.5).clamp(0, 1)
    x = (x * brightness).clamp(0, 1)
    x = (_grey(x).mean(dim=(-2, -1), keepdim=True) * (1 - contrast) + x * contrast).clamp(0, 1)
    x = (_grey(x) * (1 - saturation) + x * saturation).clamp(0, 1)
    if hue:
        x = _hsv_to_rgb(*_rgb_to_hsv(x, hue))
    return (x - 0.5) / 0.5


def _grey(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) -> (..., 1, H, W) luma."""
    return (0.299 * x[..., 0:1, :, :] + 0.587 * x[..., 1:2, :, :] + 0.114 * x[..., 2:3, :, :])


def _rgb_to_hsv(x: torch.Tensor, hue_shift: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 3, H, W) RGB in [0, 1] -> hue (turns, shifted by ``hue_shift``, mod 1), saturation, value."""
    r, g, b = x.unbind(-3)
    v, _ = x.max(-3)
    delta = v - x.min(-3)[0]
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    h = torch.where(v == r, (g - b) / safe, torch.where(v == g, 2 + (b - r) / safe, 4 + (r - g) / safe))
    h = torch.where(delta > 0, h / 6, torch.zeros_like(h))
    s = torch.where(v > 0, delta / torch.where(v > 0, v, torch.ones_like(v)), torch.zeros_like(v))
    return (h + hue_shift) % 1.0, s, v


def _hsv_to_rgb(h: torch.Tensor, s: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`_rgb_to_hsv` (hue in turns) -> (..., 3, H, W)."""
    k = torch.stack([(n + h * 6) % 6 for n in (5.0, 3.0, 1.0)], dim=-3)
    return v.unsqueeze(-3) - (v * s).unsqueeze(-3) * (torch.minimum(k, 4 - k).clamp(0, 1))
