"""Noise models of the synthetic predictions (docs/method.md §8.2): the presets and the random fields.

Per decoder pass, i.e. per ordered pair: a global scale ``exp(N(0, scale_sigma))`` of both point maps of the
pass, a rigid error on the partner map ``X_ji`` (rotation ``N(0, rot_deg)`` about a random axis, translation
``N(0, trans_frac) x`` median depth), a multiplicative depth error (a unit-std bicubic upsampling of a 6 x 8
Gaussian grid times ``depth_smooth``, plus white noise) on both maps; confidences are ``1 + exp(0.5 x`` a
smooth field``)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mast3r_sfm_dpp.core.geometry import rotation_about_axis


@dataclass(frozen=True)
class NoisePreset:
    """Per-pass corruption of the synthetic predictions (§8.2)."""

    scale_sigma: float = 0.0
    """Std of the log of the per-pass global scale."""
    rot_deg: float = 0.0
    """Std (degrees) of the per-pass rotation error of the partner map ``X_ji``."""
    trans_frac: float = 0.0
    """Std of the per-pass translation error of ``X_ji``, as a fraction of the median depth."""
    depth_smooth: float = 0.0
    """Std of the low-frequency multiplicative depth error."""
    depth_white: float = 0.0
    """Std of the per-pixel multiplicative depth error."""
    match_px: float = 0.0
    """Std (px) of the Gaussian noise added to the projected match pixels before rounding."""
    outlier_frac: float = 0.0
    """Fraction of matches replaced by uniformly random pixel pairs."""


PRESETS: dict[str, NoisePreset] = {
    "clean": NoisePreset(),
    "mild": NoisePreset(0.05, 1.0, 0.01, 0.02, 0.005, 0.7, 0.05),
    "hard": NoisePreset(0.15, 3.0, 0.03, 0.05, 0.01, 1.5, 0.25),
}


def smooth_field(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int] = (6, 8)) -> np.ndarray:
    """Unit-std low-frequency random field of ``shape`` (bicubic upsampling of a coarse grid)."""
    low = torch.from_numpy(rng.standard_normal((1, 1) + cells))
    up = torch.nn.functional.interpolate(low, size=shape, mode="bicubic", align_corners=False)[0, 0].numpy()
    return up / max(float(up.std()), 1e-12)


def depth_noise(rng: np.random.Generator, shape: tuple[int, int], noise: NoisePreset) -> np.ndarray:
    """Multiplicative factor ``1 + smooth + white`` of ``shape``."""
    return 1.0 + noise.depth_smooth * smooth_field(rng, shape) + noise.depth_white * rng.standard_normal(shape)


def confidence(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Confidence map ``1 + exp(0.5 x`` a smooth field``)`` of ``shape``."""
    return 1.0 + np.exp(0.5 * smooth_field(rng, shape))


def rigid_error(rng: np.random.Generator, noise: NoisePreset, median_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (3, 3) and translation (3,) error of one pass's partner map."""
    rot = rotation_about_axis(rng.standard_normal(3), np.radians(rng.normal(0, noise.rot_deg)))
    return rot, rng.normal(0, noise.trans_frac, 3) * median_depth
