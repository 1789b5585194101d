"""Transformer building blocks of MASt3R: patch embedding, attention, MLP, encoder/decoder blocks.

All LayerNorms use ``eps = 1e-6``; GELU is the exact (erf) form; attention goes through
:func:`torch.nn.functional.scaled_dot_product_attention` (scale ``1/sqrt(head size)``) with 2D
RoPE on queries and keys (tables precomputed per forward, :func:`backbone.rope.rope_tables`).
Attribute names are those of the official state dict.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .rope import RopeTables, apply_rope

LN_EPS = 1e-6


def layer_norm(dim: int) -> nn.LayerNorm:
    """The backbone's LayerNorm (eps 1e-6)."""
    return nn.LayerNorm(dim, eps=LN_EPS)


def grid_positions(batch: int, rows: int, cols: int, device: torch.device | None = None) -> torch.Tensor:
    """(batch, rows*cols, 2) int64 ``(row, col)`` positions of a row-major token grid."""
    r, c = torch.meshgrid(torch.arange(rows, device=device), torch.arange(cols, device=device), indexing="ij")
    return torch.stack((r, c), dim=-1).reshape(1, rows * cols, 2).repeat(batch, 1, 1)


class PatchEmbed(nn.Module):
    """Non-overlapping patch embedding (``PatchEmbedDust3R``: any orientation, natural layout)."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``img`` (B, 3, H, W), H and W multiples of the patch size ->
        tokens (B, N, E) row-major and positions (B, N, 2) int64 ``(row, col)``."""
        B, _, H, W = img.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        tokens = self.proj(img).flatten(2).transpose(1, 2)
        return tokens, grid_positions(B, H // p, W // p, img.device)


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, C) -> (B, heads, N, C / heads)."""
    B, N, C = x.shape
    return x.reshape(B, N, heads, C // heads).transpose(1, 2)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, N, hd) -> (B, N, heads * hd)."""
    B, h, N, hd = x.shape
    return x.transpose(1, 2).reshape(B, N, h * hd)


class Attention(nn.Module):
    """Self-attention with a fused ``qkv`` projection and 2D RoPE."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: RopeTables) -> torch.Tensor:
        """``x`` (B, N, C) with the RoPE tables of its positions -> (B, N, C)."""
        B, N, C = x.shape
        q, k, v = self.qkv(x).reshape(B, N, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, rope), apply_rope(k, rope)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class CrossAttention(nn.Module):
    """Cross-attention with separate ``projq``/``projk``/``projv`` and 2D RoPE on both sides."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                qrope: RopeTables, krope: RopeTables) -> torch.Tensor:
        """``query`` (B, Nq, C), ``key``/``value`` (B, Nk, C) with the RoPE tables of the query and key
        positions -> (B, Nq, C)."""
        q = apply_rope(_split_heads(self.projq(query), self.num_heads), qrope)
        k = apply_rope(_split_heads(self.projk(key), self.num_heads), krope)
        v = _split_heads(self.projv(value), self.num_heads)
        return self.proj(_merge_heads(F.scaled_dot_product_attention(q, k, v)))


class Mlp(nn.Module):
    """``fc1`` -> exact GELU -> ``fc2``."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim or in_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in_dim) -> (..., out_dim)."""
        return self.fc2(self.act(self.fc1(x)))


class EncoderBlock(nn.Module):
    """Pre-LN ViT block: ``x + attn(norm1(x))``, then ``x + mlp(norm2(x))``."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, rope: RopeTables) -> torch.Tensor:
        """``x`` (B, N, C) with the RoPE tables of its positions -> (B, N, C)."""
        x = x + self.attn(self.norm1(x), rope)
        return x + self.mlp(self.norm2(x))


class DecoderBlock(nn.Module):
    """Decoder block: self-attention, cross-attention to the other branch (``norm_y`` on its tokens), MLP."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, norm_mem: bool = True):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = Attention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.norm3 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.norm_y = layer_norm(dim) if norm_mem else nn.Identity()

    def forward(self, x: torch.Tensor, y: torch.Tensor, xrope: RopeTables, yrope: RopeTables) -> torch.Tensor:
        """Own tokens ``x`` (B, N, C), other branch ``y`` (B, M, C), with the RoPE tables of their
        positions -> updated ``x`` (B, N, C)."""
        x = x + self.attn(self.norm1(x), xrope)
        y = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y, y, xrope, yrope)
        return x + self.mlp(self.norm3(x))
