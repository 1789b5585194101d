"""An int8 copy of the network for fast CPU inference (dynamic quantisation of the linear layers).

:func:`quantized_copy` returns a second :class:`~backbone.model.MASt3R` that shares every float
parameter with the original and replaces the ``nn.Linear`` layers of the parts listed in
:data:`QUANTIZED_PARTS` by PyTorch's dynamically quantised int8 linears (weights int8 per output
channel, activations quantised per batch on the fly, int32 accumulation; fbgemm/x86 kernels). On a
CPU without bf16 units this runs those layers about twice as fast as float32 matrix products. Attention
products, LayerNorms, the DPT convolutions and the Doppelgangers++ attention stay float32.

The deviation this causes depends on the weights, so callers check it on the data at hand (see
:mod:`mast3r_sfm_dpp.sfm.pairwise.precision`); this module only builds the copy.
"""
from __future__ import annotations

import copy
import warnings

import torch
from torch import nn

from .model import MASt3R

QUANTIZED_PARTS = ("enc_blocks", "decoder_embed", "dec_blocks", "dec_blocks2", "head3.transformer_encoder",
                   "head4.transformer_encoder")
"""Modules whose ``nn.Linear`` layers become int8: the encoder and decoder blocks and the feed-forward
layers of the Doppelgangers++ transformers (their attention projections are not ``nn.Linear`` modules,
and ``feat_proj``/``proj`` are outside these parts: all stay float32). The 3D/descriptor heads stay float32."""


def quantization_available() -> bool:
    """Whether this PyTorch build has a CPU engine for dynamically quantised linears."""
    return any(engine in torch.backends.quantized.supported_engines for engine in ("x86", "fbgemm", "onednn"))


def quantized_copy(model: MASt3R, parts: tuple[str, ...] = QUANTIZED_PARTS) -> MASt3R:
    """A CPU evaluation-mode copy of ``model`` with int8 dynamic linears in ``parts``.

    The float parameters are shared with ``model`` (no second float copy of the weights); the int8
    weights add about a quarter of the quantised layers' float size. ``model`` itself is not changed.
    """
    if not quantization_available():
        raise RuntimeError("this PyTorch build has no CPU quantisation engine (x86/fbgemm/onednn)")
    if next(model.parameters()).device.type != "cpu":
        raise ValueError("int8 dynamic quantisation runs on the CPU only; move the model to the CPU first")
    clone = copy.deepcopy(model, memo={id(p): p for p in model.parameters()})
    quant = torch.ao.quantization
    present = {name for name, _ in clone.named_modules()}
    spec = {name: quant.per_channel_dynamic_qconfig for name in parts if name in present}
    with warnings.catch_warnings():  # the eager quantisation API is deprecated in favour of torchao
        warnings.simplefilter("ignore")
        quant.quantize_dynamic(clone.eval(), spec, dtype=torch.qint8,
                               mapping={nn.Linear: torch.ao.nn.quantized.dynamic.Linear}, inplace=True)
    return clone
