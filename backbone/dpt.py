"""DPT head of MASt3R (``downstream_head{1,2}.dpt``): 3D points + confidence from four token maps.

Widths are fixed whatever the model size: per-hook 96/192/384/768, fusion 256, last 128,
4 output channels (x, y, z, confidence before activation). The four convolutions
``scratch.layer{1..4}_rn`` are registered a second time as ``scratch.layer_rn.{0..3}`` so the
state dict carries both official names (same tensors).
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

HOOK_WIDTHS = (96, 192, 384, 768)
FUSION_WIDTH = 256
LAST_WIDTH = 128
OUT_CHANNELS = 4


class Upsample2x(nn.Module):
    """Bilinear upsampling by exactly 2 with ``align_corners=True``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, C, 2h, 2w)."""
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` with 3x3 convolutions."""

    def __init__(self, width: int):
        super().__init__()
        self.conv1 = nn.Conv2d(width, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, h, w) -> (B, C, h, w)."""
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """``main (+ resConfUnit1(skip))`` -> ``resConfUnit2`` -> upsample x2 -> ``out_conv`` (1x1)."""

    def __init__(self, width: int):
        super().__init__()
        self.out_conv = nn.Conv2d(width, width, 1)
        self.resConfUnit1 = ResidualConvUnit(width)
        self.resConfUnit2 = ResidualConvUnit(width)
        self.upsample = Upsample2x()

    def forward(self, main: torch.Tensor, skip: torch.Tensor | None = None) -> torch.Tensor:
        """``main`` (B, C, h, w), optional ``skip`` of the same shape -> (B, C, 2h, 2w)."""
        if skip is not None:
            main = main + self.resConfUnit1(skip)
        return self.out_conv(self.upsample(self.resConfUnit2(main)))


class Scratch(nn.Module):
    """Per-hook 3x3 projections to the fusion width and the four fusion blocks."""

    def __init__(self, widths: Sequence[int] = HOOK_WIDTHS, fusion: int = FUSION_WIDTH):
        super().__init__()
        projections = [nn.Conv2d(w, fusion, 3, padding=1, bias=False) for w in widths]
        for k, conv in enumerate(projections, start=1):
            setattr(self, f"layer{k}_rn", conv)
        self.layer_rn = nn.ModuleList(projections)  # second name of the same modules (official state dict)
        for k in range(1, len(widths) + 1):
            setattr(self, f"refinenet{k}", FusionBlock(fusion))


def _act_postprocess(in_dims: Sequence[int], widths: Sequence[int]) -> nn.ModuleList:
    """Hook k: 1x1 conv to ``widths[k]``, then resample to 4x, 2x, 1x, 1/2x the token grid."""
    (d0, d1, d2, d3), (w0, w1, w2, w3) = in_dims, widths
    return nn.ModuleList([
        nn.Sequential(nn.Conv2d(d0, w0, 1), nn.ConvTranspose2d(w0, w0, kernel_size=4, stride=4)),
        nn.Sequential(nn.Conv2d(d1, w1, 1), nn.ConvTranspose2d(w1, w1, kernel_size=2, stride=2)),
        nn.Sequential(nn.Conv2d(d2, w2, 1)),
        nn.Sequential(nn.Conv2d(d3, w3, 1), nn.Conv2d(w3, w3, kernel_size=3, stride=2, padding=1)),
    ])


class DPTHead(nn.Module):
    """Dense prediction head over the token list entries at ``hooks``.

    Args:
        in_dims: widths of the four hooked entries (encoder width, then decoder width three times).
        hooks: indices into the per-branch token list (``ModelConfig.hooks``).
        patch_size: pixels per token side.
    """

    def __init__(self, in_dims: Sequence[int], hooks: Sequence[int], patch_size: int = 16):
        super().__init__()
        if len(in_dims) != 4 or len(hooks) != 4:
            raise ValueError("the DPT head takes exactly four hooked token maps")
        self.hooks = tuple(hooks)
        self.patch_size = patch_size
        self.scratch = Scratch()
        self.head = nn.Sequential(
            nn.Conv2d(FUSION_WIDTH, LAST_WIDTH, 3, padding=1),
            Upsample2x(),
            nn.Conv2d(LAST_WIDTH, LAST_WIDTH, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(LAST_WIDTH, OUT_CHANNELS, 1),
        )
        self.act_postprocess = _act_postprocess(in_dims, HOOK_WIDTHS)

    def forward(self, tokens: Sequence[torch.Tensor], shape: tuple[int, int]) -> torch.Tensor:
        """Per-branch token list (entries (B, N, C_k)), image ``shape`` (H, W) -> (B, 4, H, W)."""
        h, w = shape[0] // self.patch_size, shape[1] // self.patch_size
        maps = []
        for k, hook in enumerate(self.hooks):
            x = rearrange(tokens[hook], "b (h w) c -> b c h w", h=h, w=w)
            maps.append(self.scratch.layer_rn[k](self.act_postprocess[k](x)))
        l1, l2, l3, l4 = maps
        s = self.scratch
        path = s.refinenet4(l4)[:, :, : l3.shape[2], : l3.shape[3]]  # crop matters for odd token grids
        path = s.refinenet3(path, l3)
        path = s.refinenet2(path, l2)
        path = s.refinenet1(path, l1)
        return self.head(path)
