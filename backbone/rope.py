"""2D rotary position embedding ("RoPE100") of the MASt3R encoder and decoders.

The head vector of size ``hd`` is split in two halves of ``D = hd / 2`` channels: the first half is
rotated with the token's row, the second with its column. Inside a half, channel ``i`` is paired
with channel ``i + D/2`` ("rotate half" convention, not adjacent pairs) and rotated by
``s * base**(-2i/D)`` for coordinate ``s``. Applied to queries and keys only.
"""
from __future__ import annotations

import torch
from torch import nn


def _rotate_1d(x: torch.Tensor, coord: torch.Tensor, base: float) -> torch.Tensor:
    """Rotate ``x`` (B, heads, N, D) by the integer coordinates ``coord`` (B, N)."""
    D = x.shape[-1]
    # Frequencies in float32 exactly as the reference computes them: 1 / base ** (even_index / D).
    inv_freq = 1.0 / (base ** (torch.arange(0, D, 2, device=x.device, dtype=torch.float32) / D))
    angles = coord.to(torch.float32)[..., None] * inv_freq  # (B, N, D/2)
    angles = torch.cat((angles, angles), dim=-1)[:, None]  # (B, 1, N, D)
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    first, second = x.chunk(2, dim=-1)
    rotated_half = torch.cat((-second, first), dim=-1)
    return x * cos + rotated_half * sin


def rope_2d(x: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Apply 2D RoPE to per-head vectors.

    Args:
        x: (B, heads, N, hd) queries or keys; ``hd`` divisible by 4.
        pos: (B, N, 2) integer token positions ``(row, col)``.
        base: base frequency (100 for ``pos_embed='RoPE100'``).

    Returns:
        (B, heads, N, hd) rotated vectors, same dtype as ``x``.
    """
    if x.shape[-1] % 4:
        raise ValueError(f"2D RoPE needs a head size divisible by 4, got {x.shape[-1]}")
    if pos.shape[:2] != (x.shape[0], x.shape[2]) or pos.shape[-1] != 2:
        raise ValueError(f"positions {tuple(pos.shape)} do not match tokens {tuple(x.shape)} (expected (B, N, 2))")
    rows, cols = x.chunk(2, dim=-1)
    return torch.cat((_rotate_1d(rows, pos[..., 0], base), _rotate_1d(cols, pos[..., 1], base)), dim=-1)


class RoPE2D(nn.Module):
    """Module wrapper of :func:`rope_2d` (no parameters, no buffers)."""

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """``x`` (B, heads, N, hd), ``pos`` (B, N, 2) -> (B, heads, N, hd)."""
        return rope_2d(x, pos, self.base)

    def extra_repr(self) -> str:
        return f"base={self.base}"
