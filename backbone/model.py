"""The MASt3R network (+ optional Doppelgangers++ classifier heads) with the official state-dict names.

Data flow for one ordered pair (view 1, view 2), see ``shared/reference/ARCHITECTURE.md``:
patch embedding + shared encoder per image -> shared ``decoder_embed`` -> two decoders in
lock-step (``dec_blocks`` for view 1, ``dec_blocks2`` for view 2, each cross-attending to the
other branch's previous output) -> per branch a list of ``L + 1`` token tensors -> heads
(``downstream_head1/2``: points, confidence, descriptors; ``head3/head4``: DG logits).

Images are embedded in their natural layout (portrait stays portrait), which is what the official
loader does (``PatchEmbedDust3R``, ``landscape_only=False``). All rows of a batch share one shape.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from backbone.errors import UserError
from heads.doppelganger import DoppelgangerHead

from .blocks import DecoderBlock, EncoderBlock, PatchEmbed, layer_norm
from .config import MAST3R_VITL_512, ModelConfig
from .dpt import DPTHead
from .local_features import LocalFeatureHead
from .postprocess import postprocess
from .rope import RoPE2D

TokenList = list[torch.Tensor]
"""Per-branch head input: ``[enc (B,N,E), block_1 (B,N,D), ..., block_{L-1}, dec_norm(block_L)]``."""


class PointDescHead(nn.Module):
    """``downstream_head{1,2}``: DPT head (points + confidence) and local-feature head (descriptors)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        enc, dec = config.enc_embed_dim, config.dec_embed_dim
        self.dpt = DPTHead((enc, dec, dec, dec), config.hooks, config.patch_size)
        self.head_local_features = LocalFeatureHead(enc, dec, config.desc_dim + int(config.two_confs),
                                                    config.patch_size)

    def forward(self, tokens: Sequence[torch.Tensor], shape: tuple[int, int]) -> torch.Tensor:
        """Token list, image ``shape`` (H, W) -> raw (B, 4 + d [+1], H, W): 4 DPT channels, then the
        local-feature channels."""
        local = self.head_local_features.pixels(tokens[0], tokens[-1], shape)
        return torch.cat((self.dpt(tokens, shape), local), dim=1)


class MASt3R(nn.Module):
    """MASt3R (``AsymmetricMASt3R``) built from a :class:`ModelConfig`.

    ``head3``/``head4`` (:class:`heads.doppelganger.DoppelgangerHead`) exist iff
    ``config.add_dg_pred_head``. No buffers; every state-dict entry is a parameter.
    ``mask_token`` and ``refinenet4.resConfUnit1`` are unused at inference but kept for loading.
    """

    def __init__(self, config: ModelConfig = MAST3R_VITL_512):
        super().__init__()
        self.config = c = config
        self.rope = RoPE2D(c.rope_base)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, c.dec_embed_dim))
        self.patch_embed = PatchEmbed(c.patch_size, c.enc_embed_dim)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(c.enc_embed_dim, c.enc_num_heads, c.mlp_ratio) for _ in range(c.enc_depth))
        self.enc_norm = layer_norm(c.enc_embed_dim)
        self.decoder_embed = nn.Linear(c.enc_embed_dim, c.dec_embed_dim)
        self.dec_blocks = self._decoder()
        self.dec_norm = layer_norm(c.dec_embed_dim)
        self.dec_blocks2 = self._decoder()
        self.downstream_head1 = PointDescHead(c)
        self.downstream_head2 = PointDescHead(c)
        if c.add_dg_pred_head:
            self.head3 = DoppelgangerHead(c.dec_embed_dim, c.dec_depth, c.enc_embed_dim)
            self.head4 = DoppelgangerHead(c.dec_embed_dim, c.dec_depth, c.enc_embed_dim)

    def _decoder(self) -> nn.ModuleList:
        c = self.config
        return nn.ModuleList(
            DecoderBlock(c.dec_embed_dim, c.dec_num_heads, c.mlp_ratio, c.norm_im2_in_dec)
            for _ in range(c.dec_depth))

    @property
    def has_dg_heads(self) -> bool:
        """Whether the Doppelgangers++ classifier heads exist."""
        return self.config.add_dg_pred_head

    # ------------------------------------------------------------------ encoder / decoder
    def encode(self, img: torch.Tensor, true_shape: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode a batch of same-shape images.

        Args:
            img: (B, 3, H, W) in [-1, 1], H and W multiples of the patch size.
            true_shape: (B, 2) integer ``[H, W]`` per row; must equal the tensor's shape.

        Returns:
            tokens (B, N, E) after ``enc_norm`` and positions (B, N, 2) int64 ``(row, col)``.
        """
        H, W = img.shape[-2:]
        shapes = torch.as_tensor(true_shape).reshape(-1, 2)
        if shapes.shape[0] != img.shape[0] or not bool(((shapes[:, 0] == H) & (shapes[:, 1] == W)).all()):
            raise ValueError(f"true_shape {shapes.tolist()} does not match the image batch {tuple(img.shape)}: "
                             "images are processed in their natural layout and a batch shares one shape")
        tokens, pos = self.patch_embed(img)
        rope = self.rope.tables(pos, self.config.enc_embed_dim // self.config.enc_num_heads)
        for block in self.enc_blocks:
            tokens = block(tokens, rope)
        return self.enc_norm(tokens), pos

    def decoder_states(self, tok1: torch.Tensor, pos1: torch.Tensor, tok2: torch.Tensor, pos2: torch.Tensor
                       ) -> tuple[TokenList, TokenList]:
        """Raw decoder states of both branches: ``[decoder_embed, block_1, ..., block_L]`` each.

        ``tok1`` (B, N1, E) at ``pos1`` (B, N1, 2) is view 1, ``tok2`` (B, N2, E) at ``pos2`` view 2;
        entries are (B, N1, D) / (B, N2, D), without ``dec_norm``.
        """
        head_dim = self.config.dec_embed_dim // self.config.dec_num_heads
        rope1, rope2 = self.rope.tables(pos1, head_dim), self.rope.tables(pos2, head_dim)
        a, b = self.decoder_embed(tok1), self.decoder_embed(tok2)
        states1, states2 = [a], [b]
        for block1, block2 in zip(self.dec_blocks, self.dec_blocks2):
            a, b = block1(a, b, rope1, rope2), block2(b, a, rope2, rope1)
            states1.append(a)
            states2.append(b)
        return states1, states2

    def head_inputs(self, enc: torch.Tensor, states: Sequence[torch.Tensor]) -> TokenList:
        """Encoder output (B, N, E) + raw decoder states of one branch -> the ``L + 1`` float32 head inputs
        ``[enc, block_1, ..., block_{L-1}, dec_norm(block_L)]``."""
        return [enc.float(), *(s.float() for s in states[1:-1]), self.dec_norm(states[-1]).float()]

    def decode(self, tok1: torch.Tensor, pos1: torch.Tensor, tok2: torch.Tensor, pos2: torch.Tensor
               ) -> tuple[TokenList, TokenList]:
        """Encoder outputs of view 1 and view 2 -> per-branch head input lists (L + 1 float32 tensors each,
        see :meth:`head_inputs`)."""
        states1, states2 = self.decoder_states(tok1, pos1, tok2, pos2)
        return self.head_inputs(tok1, states1), self.head_inputs(tok2, states2)

    # ------------------------------------------------------------------ heads
    def _point_head(self, branch: int) -> PointDescHead:
        if branch not in (1, 2):
            raise ValueError(f"branch must be 1 or 2, got {branch!r}")
        return self.downstream_head1 if branch == 1 else self.downstream_head2

    def head_3d_raw(self, branch: int, tokens: Sequence[torch.Tensor], shape: tuple[int, int]) -> torch.Tensor:
        """Raw output of ``downstream_head{branch}`` before activations: (B, 4 + d [+1], H, W)."""
        return self._point_head(branch)(tokens, (int(shape[0]), int(shape[1])))

    def head_3d(self, branch: int, tokens: Sequence[torch.Tensor], shape: tuple[int, int]) -> dict[str, torch.Tensor]:
        """3D + descriptor head of one branch on its token list, image ``shape`` (H, W) ->
        ``pts3d`` (B,H,W,3), ``conf`` (B,H,W), ``desc`` (B,H,W,d), ``desc_conf`` (B,H,W).

        Branch 2's points are expressed in view 1's camera frame.
        """
        return self.activate(self.head_3d_raw(branch, tokens, shape))

    def activate(self, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        """Post-processing of a raw head tensor (B, 4 + d [+1], H, W) with this model's activation modes
        (``desc_conf_mode=None`` falls back to ``conf_mode``; without ``two_confs`` desc_conf = conf)."""
        c = self.config
        return postprocess(raw, c.desc_dim, c.conf_mode, c.effective_desc_conf_mode, c.two_confs)

    def classify(self, tokens1: Sequence[torch.Tensor], tokens2: Sequence[torch.Tensor]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """DG logits of ``head3`` on branch 1 and ``head4`` on branch 2: two (B, 2) tensors
        (index 1 = same surface / true match)."""
        if not self.has_dg_heads:
            raise UserError("this model has no Doppelgangers++ classifier heads (head3/head4): it is a plain "
                            "MASt3R model; load Doppelgangers++ weights to score pairs")
        return self.head3(list(tokens1)), self.head4(list(tokens2))

    # ------------------------------------------------------------------ full forward
    def forward(self, img1: torch.Tensor, shape1: torch.Tensor, img2: torch.Tensor, shape2: torch.Tensor):
        """Official-style forward of B ordered pairs (view 1 = ``img1`` (B,3,H1,W1), view 2 = ``img2``).

        Returns ``(res1, res2)`` (+ ``(logits3, logits4)`` (B, 2) each with DG heads): ``res1`` has
        ``pts3d``, ``conf``, ``desc``, ``desc_conf``; ``res2`` the same with ``pts3d_in_other_view``.
        """
        if img1.shape == img2.shape:
            tokens, pos = self.encode(torch.cat((img1, img2)), torch.cat((shape1, shape2)))
            (tok1, tok2), (pos1, pos2) = tokens.chunk(2), pos.chunk(2)
        else:
            (tok1, pos1), (tok2, pos2) = self.encode(img1, shape1), self.encode(img2, shape2)
        list1, list2 = self.decode(tok1, pos1, tok2, pos2)
        res1 = self.head_3d(1, list1, img1.shape[-2:])
        res2 = self.head_3d(2, list2, img2.shape[-2:])
        res2["pts3d_in_other_view"] = res2.pop("pts3d")
        if self.has_dg_heads:
            return (res1, res2, *self.classify(list1, list2))
        return res1, res2
