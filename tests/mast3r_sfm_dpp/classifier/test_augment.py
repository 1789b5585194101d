"""The training augmentations on synthetic images: crop geometry and the colour-jitter factors."""
from __future__ import annotations

import numpy as np
import torch

from mast3r_sfm_dpp.classifier.augment import color_jitter, random_resized_crop


def test_random_resized_crop_geometry():
    # x-ramp image: each column holds its own column index
    img = torch.arange(64.0).repeat(1, 3, 48, 1)
    rng = np.random.default_rng(0)
    same = random_resized_crop(img, (48, 64), (1.0, 1.0), rng)
    torch.testing.assert_close(same, img, atol=1e-4, rtol=0)  # whole image, same size: identity
    for _ in range(5):
        out = random_resized_crop(img, (16, 64), (0.5, 0.5), rng)  # a 32 x 8 window
        assert out.shape == (1, 3, 16, 64)
        span = out.amax() - out.amin()
        assert 30 <= span <= 32  # the 32-column window's ramp, stretched to 64 columns


def test_color_jitter_factors():
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.uniform(-1, 1, (1, 3, 8, 8))).float()
    torch.testing.assert_close(color_jitter(img, 1.0, 1.0, 1.0, 0.0), img, atol=1e-6, rtol=0)
    assert torch.all(color_jitter(img, 0.0, 1.0, 1.0, 0.0) == -1)  # brightness 0: black
    grey = color_jitter(img, 1.0, 1.0, 0.0, 0.0)  # saturation 0: R = G = B
    torch.testing.assert_close(grey[:, 0], grey[:, 1], atol=1e-6, rtol=0)
    flat = color_jitter(img, 1.0, 0.0, 1.0, 0.0)  # contrast 0: one grey level everywhere
    assert float(flat.amax() - flat.amin()) < 1e-6
    red = torch.tensor([1.0, -1.0, -1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
    green = torch.tensor([-1.0, 1.0, -1.0]).reshape(1, 3, 1, 1).expand(1, 3, 2, 2)
    torch.testing.assert_close(color_jitter(red, 1.0, 1.0, 1.0, 1 / 3), green, atol=1e-5, rtol=0)
