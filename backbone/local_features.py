"""Local-feature head of MASt3R (``downstream_head{1,2}.head_local_features``).

An MLP on the concatenation of the encoder tokens and the normalised last decoder tokens, whose
``C * p * p`` outputs per token are pixel-shuffled into a ``C``-channel map at full resolution
(``C`` = descriptor dimension + 1 descriptor-confidence channel when ``two_confs``).
"""
from __future__ import annotations

import torch
from einops import rearrange

from .blocks import Mlp

HIDDEN_RATIO = 4


def tokens_to_pixels(x: torch.Tensor, grid: tuple[int, int], patch_size: int) -> torch.Tensor:
    """Pixel shuffle of per-token features.

    ``x`` (B, N, C*p*p) on a row-major ``grid`` (h, w) -> (B, C, h*p, w*p); output channel ``k`` at
    pixel ``(p*r + a, p*c + b)`` is feature ``k*p*p + a*p + b`` of token ``(r, c)``.
    """
    h, w = grid
    return rearrange(x, "b (h w) (c p1 p2) -> b c (h p1) (w p2)", h=h, w=w, p1=patch_size, p2=patch_size)


class LocalFeatureHead(Mlp):
    """``fc1`` (in -> 4 in), exact GELU, ``fc2`` (4 in -> C p^2), then pixel shuffle.

    Args:
        enc_dim: encoder width (list entry 0).
        dec_dim: decoder width (last list entry).
        out_channels: ``C`` = descriptor dimension (+1 with ``two_confs``).
        patch_size: ``p``.
    """

    def __init__(self, enc_dim: int, dec_dim: int, out_channels: int, patch_size: int = 16):
        in_dim = enc_dim + dec_dim
        super().__init__(in_dim, HIDDEN_RATIO * in_dim, out_channels * patch_size**2)
        self.patch_size = patch_size

    def pixels(self, enc_tokens: torch.Tensor, dec_tokens: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
        """``enc_tokens`` (B, N, E), ``dec_tokens`` (B, N, D), image ``shape`` (H, W) -> (B, C, H, W)."""
        p = self.patch_size
        features = self(torch.cat((enc_tokens, dec_tokens), dim=-1))
        return tokens_to_pixels(features, (shape[0] // p, shape[1] // p), p)
