"""2D rotary position embedding ("RoPE100") of the MASt3R encoder and decoders.

The head vector of size ``hd`` is split in two halves of ``D = hd / 2`` channels: the first half is
rotated with the token's row, the second with its column. Inside a half, channel ``i`` is paired
with channel ``i + D/2`` ("rotate half" convention, not adjacent pairs) and rotated by
``s * base**(-2i/D)`` for coordinate ``s``. Applied to queries and keys only.

The cos/sin tables depend only on the positions and the head size, so a model computes them once
per forward (:func:`rope_tables`) and every attention layer applies them (:func:`apply_rope`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class RopeTables:
    """Rotation tables for one set of token positions and one head size."""

    cos: torch.Tensor
    """(B, 1, N, hd) float32 cosines, broadcast over heads."""
    sin: torch.Tensor
    """(B, 1, N, hd) float32 sines, negated on the first quarter of each half (the "rotate half" sign)."""


def rope_tables(pos: torch.Tensor, head_dim: int, base: float = 100.0) -> RopeTables:
    """Tables of :func:`apply_rope` for positions ``pos`` (B, N, 2) ``(row, col)`` and head size ``head_dim``
    (divisible by 4)."""
    if head_dim % 4:
        raise ValueError(f"2D RoPE needs a head size divisible by 4, got {head_dim}")
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must be (B, N, 2), got {tuple(pos.shape)}")
    D = head_dim // 2
    # Frequencies in float32 exactly as the reference computes them: 1 / base ** (even_index / D).
    inv_freq = 1.0 / (base ** (torch.arange(0, D, 2, device=pos.device, dtype=torch.float32) / D))
    angles = pos.to(torch.float32)[..., None] * inv_freq  # (B, N, 2, D/2): rows, then columns
    cos, sin = angles.cos(), angles.sin()
    # per half [a, a] for cos and [-s, s] for sin: (B, N, 2, D) -> (B, 1, N, hd)
    cos = torch.cat((cos, cos), dim=-1).flatten(-2)[:, None]
    sin = torch.cat((-sin, sin), dim=-1).flatten(-2)[:, None]
    return RopeTables(cos, sin)


def apply_rope(x: torch.Tensor, tables: RopeTables) -> torch.Tensor:
    """Rotate per-head vectors ``x`` (B, heads, N, hd) with ``tables`` of the same B, N and hd."""
    if x.shape[-1] != tables.cos.shape[-1] or x.shape[-2] != tables.cos.shape[-2]:
        raise ValueError(f"RoPE tables {tuple(tables.cos.shape)} do not match tokens {tuple(x.shape)}")
    cos, sin = tables.cos.to(x.dtype), tables.sin.to(x.dtype)
    # partner of channel i inside each half is i +- D/2: swap the two quarters of each half
    swapped = x.unflatten(-1, (2, 2, -1)).flip(-2).flatten(-3)
    return (x * cos).addcmul_(swapped, sin)  # the addcmul kernel, in place: one (B, heads, N, hd) tensor less


def rope_2d(x: torch.Tensor, pos: torch.Tensor, base: float = 100.0) -> torch.Tensor:
    """Apply 2D RoPE to per-head vectors: ``x`` (B, heads, N, hd), ``pos`` (B, N, 2) integer
    ``(row, col)`` -> (B, heads, N, hd), same dtype as ``x``."""
    if pos.shape[:2] != (x.shape[0], x.shape[2]):
        raise ValueError(f"positions {tuple(pos.shape)} do not match tokens {tuple(x.shape)} (expected (B, N, 2))")
    return apply_rope(x, rope_tables(pos, x.shape[-1], base))


class RoPE2D(nn.Module):
    """Module form of the 2D RoPE with its base frequency (no parameters, no buffers)."""

    def __init__(self, base: float = 100.0):
        super().__init__()
        self.base = float(base)

    def tables(self, pos: torch.Tensor, head_dim: int) -> RopeTables:
        """:func:`rope_tables` with this module's base."""
        return rope_tables(pos, head_dim, self.base)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """``x`` (B, heads, N, hd), ``pos`` (B, N, 2) -> (B, heads, N, hd)."""
        return rope_2d(x, pos, self.base)

    def extra_repr(self) -> str:
        return f"base={self.base}"
