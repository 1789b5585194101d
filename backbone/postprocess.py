"""Activations turning the raw head tensor into points, confidences and descriptors (pure functions).

Raw channels (after permuting to channels-last): 0..2 point coordinates, 3 confidence, then the
``d`` descriptor channels and, with ``two_confs``, one descriptor-confidence channel.
"""
from __future__ import annotations

import torch

POINT_EPS = 1e-8


def points_exp(v: torch.Tensor) -> torch.Tensor:
    """``depth_mode=('exp', -inf, inf)``: ``v / max(|v|, 1e-8) * expm1(|v|)`` on (..., 3)."""
    d = v.norm(dim=-1, keepdim=True)
    return v / d.clamp(min=POINT_EPS) * torch.expm1(d)


def conf_exp(x: torch.Tensor, mode: tuple) -> torch.Tensor:
    """``mode=('exp', vmin, vmax)``: ``vmin + min(exp(x), vmax - vmin)`` element-wise."""
    _, vmin, vmax = mode
    return vmin + x.exp().clamp(max=vmax - vmin)


def normalize_desc(x: torch.Tensor) -> torch.Tensor:
    """Descriptors divided by their Euclidean norm over the last axis (no epsilon, as the reference)."""
    return x / x.norm(dim=-1, keepdim=True)


def postprocess(raw: torch.Tensor, desc_dim: int, conf_mode: tuple, desc_conf_mode: tuple,
                two_confs: bool) -> dict[str, torch.Tensor]:
    """Raw head output (B, 4 + d [+1], H, W) -> ``pts3d`` (B,H,W,3), ``conf`` (B,H,W),
    ``desc`` (B,H,W,d), ``desc_conf`` (B,H,W).

    ``desc_conf`` is ``conf`` itself when ``two_confs`` is false.
    """
    expected = 4 + desc_dim + int(two_confs)
    if raw.shape[1] != expected:
        raise ValueError(f"raw head tensor has {raw.shape[1]} channels, expected {expected}")
    x = raw.permute(0, 2, 3, 1)
    conf = conf_exp(x[..., 3], conf_mode)
    return {
        "pts3d": points_exp(x[..., 0:3]),
        "conf": conf,
        "desc": normalize_desc(x[..., 4 : 4 + desc_dim]),
        "desc_conf": conf_exp(x[..., 4 + desc_dim], desc_conf_mode) if two_confs else conf,
    }
