"""The Doppelgangers++ classifier head (``head3`` on decoder branch 1, ``head4`` on branch 2).

Written from ``shared/reference/ARCHITECTURE.md`` §8. The paper describes a pre-LN Transformer;
the released code (and therefore the released weights) uses PyTorch's default
``nn.TransformerEncoderLayer``, which is **post-LN** (``x = norm(x + sublayer(x))``) with ReLU and
LayerNorm eps 1e-5. We follow the code: a pre-LN head would not reproduce the released weights.

In evaluation mode the three layers run through :func:`encoder_layer`, the same arithmetic written with
:func:`torch.nn.functional.scaled_dot_product_attention`: on the CPU PyTorch's fused inference kernel
for ``nn.TransformerEncoderLayer`` computes this attention over 4N = 3,072 tokens noticeably slower than
the SDPA kernel (``examples/benchmarks/scoring.py`` compares both on request). Training mode (dropout) uses the
``nn.TransformerEncoder`` module itself.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NUM_LAYERS = 3
NUM_HEADS = 8
FFN_DIM = 2048
DROPOUT = 0.1


def head_hooks(dec_depth: int) -> tuple[int, int, int, int]:
    """Indices of the token groups taken from the per-branch list of ``dec_depth + 1`` tensors."""
    return (0, dec_depth * 2 // 4, dec_depth * 3 // 4, dec_depth)


def encoder_layer(layer: nn.TransformerEncoderLayer, x: torch.Tensor) -> torch.Tensor:
    """Inference of one post-LN ``nn.TransformerEncoderLayer`` (ReLU, no mask, batch first) via SDPA.

    ``x`` (B, T, D) -> (B, T, D): ``x = norm1(x + attn(x))``, then ``x = norm2(x + linear2(relu(linear1(x))))``.
    """
    attn = layer.self_attn
    B, T, D = x.shape
    heads = attn.num_heads
    qkv = F.linear(x, attn.in_proj_weight, attn.in_proj_bias).view(B, T, 3, heads, D // heads).permute(2, 0, 3, 1, 4)
    mixed = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(B, T, D)
    x = layer.norm1(x + attn.out_proj(mixed))
    return layer.norm2(x + layer.linear2(layer.linear1(x).relu_()))  # in place: one (B, T, 2048) tensor less


class DoppelgangerHead(nn.Module):
    """Transformer classifier over multi-layer decoder tokens of one branch.

    Input: the per-branch token list ``[enc (B,N,E), dec_1 (B,N,D), ..., dec_norm(dec_L) (B,N,D)]``.
    The encoder tokens are projected to ``D`` (``feat_proj``), concatenated along the token axis
    with the decoder tokens at hooks 2L/4, 3L/4 and L into ``(B, 4N, D)``, passed through three
    post-LN encoder layers (8 heads, FFN 2048, no positional encoding), max-pooled over tokens and
    projected to 2 logits. Index 1 = "same surface / true match", index 0 = "doppelganger".

    State-dict names (``feat_proj``, ``transformer_encoder.layers.k.*``, ``proj``) match the
    official checkpoint. Dropout (p=0.1) is active in training mode only; keep the model in
    evaluation mode (``model.eval()``) for reproducible scores.
    """

    def __init__(self, dec_embed_dim: int, dec_depth: int, enc_embed_dim: int = 1024):
        super().__init__()
        self.hooks = head_hooks(dec_depth)
        self.feat_proj = nn.Linear(enc_embed_dim, dec_embed_dim)
        layer = nn.TransformerEncoderLayer(
            d_model=dec_embed_dim, nhead=NUM_HEADS, dim_feedforward=FFN_DIM, dropout=DROPOUT,
            activation="relu", layer_norm_eps=1e-5, batch_first=True, norm_first=False,
        )
        self.transformer_encoder = nn.TransformerEncoder(layer, num_layers=NUM_LAYERS, enable_nested_tensor=False)
        self.proj = nn.Linear(dec_embed_dim, 2)

    def token_sequence(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        """``(B, 4N, D)`` sequence entering the transformer, groups ordered as the hooks."""
        h0, h1, h2, h3 = self.hooks
        return torch.cat([self.feat_proj(tokens[h0].float()), tokens[h1].float(), tokens[h2].float(),
                          tokens[h3].float()], dim=1)

    def pooled(self, sequence: torch.Tensor) -> torch.Tensor:
        """``(B, 4N, D)`` sequence -> ``(B, D)`` max-pooled transformer output."""
        if self.training:
            return self.transformer_encoder(sequence).amax(dim=1)
        for layer in self.transformer_encoder.layers:
            sequence = encoder_layer(layer, sequence)
        return sequence.amax(dim=1)

    def forward(self, tokens: list[torch.Tensor]) -> torch.Tensor:
        """Per-branch token list -> ``(B, 2)`` logits (index 1 = true match)."""
        return self.proj(self.pooled(self.token_sequence(tokens)))
