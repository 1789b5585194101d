"""What the classifier heads read, computed once by the frozen backbone: per-pair features and their disk cache.

:func:`compute_features` runs the encoder once per image and both decoder orders; :func:`head_logits` runs the
two heads on those features (batched per token count); :class:`FeatureCache` keeps them per pair on disk,
keyed by the content of both images, a fingerprint of the backbone tensors and the preprocessing, so later
epochs and later runs cost only the heads.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
from dataclasses import dataclass, fields
from pathlib import Path

import torch

from backbone.model import MASt3R
from heads.doppelganger import DoppelgangerHead
from mast3r_sfm_dpp.classifier.datasets import (
    LabelledPair,
    PairSample,
)
from mast3r_sfm_dpp.core.files import atomic_write_bytes, file_sha256

log = logging.getLogger(__name__)

CACHE_VERSION = 1
BACKBONE_GROUPS = ("patch_embed", "enc_blocks", "enc_norm", "decoder_embed", "dec_blocks", "dec_blocks2", "dec_norm")
"""State-dict groups the classifier inputs depend on (the feature-cache fingerprint)."""


# ---------------------------------------------------------------------- frozen-backbone features
@dataclass
class PairFeatures:
    """What the two heads read for one pair (image 1, image 2), both orders.

    ``enc*`` are encoder outputs; ``dec{pass}_{view}`` are the decoder tokens at the heads' hooks
    2L/4, 3L/4 and L (the last one after ``dec_norm``) of that view's branch in that pass.
    """

    enc1: torch.Tensor
    """(N1, E) encoder tokens of image 1."""
    enc2: torch.Tensor
    """(N2, E) encoder tokens of image 2."""
    dec12_1: torch.Tensor
    """(3, N1, D) pass 1->2, branch 1 (image 1): head3's decoder tokens."""
    dec12_2: torch.Tensor
    """(3, N2, D) pass 1->2, branch 2 (image 2): head4's decoder tokens."""
    dec21_1: torch.Tensor
    """(3, N2, D) pass 2->1, branch 1 (image 2): head3's decoder tokens."""
    dec21_2: torch.Tensor
    """(3, N1, D) pass 2->1, branch 2 (image 1): head4's decoder tokens."""

    SLOTS = (("head3", "enc1", "dec12_1"), ("head4", "enc2", "dec12_2"),
             ("head3", "enc2", "dec21_1"), ("head4", "enc1", "dec21_2"))
    """The four predictions, in the order of :class:`backbone.inference.PairResult` logits
    (pass 1->2 head3, head4, pass 2->1 head3, head4): (head, encoder tokens, decoder tokens)."""

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> PairFeatures:
        return PairFeatures(**{f.name: getattr(self, f.name).to(device, dtype) for f in fields(self)})

    def to_dict(self) -> dict[str, torch.Tensor]:
        """Compact copies (a view would make ``torch.save`` write its whole batch's storage)."""
        return {f.name: getattr(self, f.name).clone(memory_format=torch.contiguous_format) for f in fields(self)}


def backbone_fingerprint(model: MASt3R) -> str:
    """SHA-256 over the names, shapes and bytes of the tensors the classifier inputs depend on."""
    h = hashlib.sha256(model.config.to_constructor_string().encode())
    for name, tensor in model.state_dict().items():
        if name.split(".", 1)[0] in BACKBONE_GROUPS:
            t = tensor.detach().cpu().contiguous()
            h.update(f"{name}{tuple(t.shape)}{t.dtype}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _hook_list(hooks: tuple[int, ...], enc: torch.Tensor, dec: torch.Tensor) -> list[torch.Tensor | None]:
    """A head's per-branch input list with only the hook entries filled: the heads read nothing else.

    ``enc`` (B, N, E), ``dec`` (B, 3, N, D).
    """
    tokens: list[torch.Tensor | None] = [None] * (hooks[-1] + 1)
    tokens[hooks[0]] = enc
    for k, h in enumerate(hooks[1:]):
        tokens[h] = dec[:, k]
    return tokens


@torch.no_grad()
def compute_features(model: MASt3R, samples: list[PairSample], device: torch.device,
                     autocast_dtype: torch.dtype | None = None) -> list[PairFeatures]:
    """Frozen-backbone features of ``samples`` (one encoder pass per image, both decoder orders).

    Pairs are batched by their two image shapes; with equal shapes both orders share one decoder call.
    """
    hooks = model.config.hooks
    amp = (torch.autocast(device_type=device.type, dtype=autocast_dtype) if autocast_dtype
           else contextlib.nullcontext())
    groups: dict[tuple, list[int]] = {}
    for k, s in enumerate(samples):
        groups.setdefault((tuple(s.img1.shape[-2:]), tuple(s.img2.shape[-2:])), []).append(k)
    out: list[PairFeatures | None] = [None] * len(samples)
    for (shape1, shape2), members in groups.items():
        img1 = torch.cat([samples[k].img1 for k in members]).to(device)
        img2 = torch.cat([samples[k].img2 for k in members]).to(device)
        n = len(members)
        with amp:
            if shape1 == shape2:
                tok, pos = model.encode(torch.cat((img1, img2)), torch.tensor([shape1] * 2 * n))
                (tok1, tok2), (pos1, pos2) = tok.chunk(2), pos.chunk(2)
                fwd_1, fwd_2 = model.decode(torch.cat((tok1, tok2)), torch.cat((pos1, pos2)),
                                            torch.cat((tok2, tok1)), torch.cat((pos2, pos1)))
                b1 = [t[:n] for t in fwd_1], [t[:n] for t in fwd_2]
                b2 = [t[n:] for t in fwd_1], [t[n:] for t in fwd_2]
            else:
                tok1, pos1 = model.encode(img1, torch.tensor([shape1] * n))
                tok2, pos2 = model.encode(img2, torch.tensor([shape2] * n))
                b1, b2 = model.decode(tok1, pos1, tok2, pos2), model.decode(tok2, pos2, tok1, pos1)

        enc1, enc2 = tok1.float(), tok2.float()
        d12_1, d12_2, d21_1, d21_2 = (_decoder_hooks(branch, hooks) for branch in (*b1, *b2))
        for r, k in enumerate(members):
            out[k] = PairFeatures(enc1[r], enc2[r], d12_1[r], d12_2[r], d21_1[r], d21_2[r])
    return out  # type: ignore[return-value]


def _decoder_hooks(branch: list[torch.Tensor], hooks: tuple[int, ...]) -> torch.Tensor:
    """(n, 3, N, D) float32 decoder tokens of one branch's head-input list at the hooks after the first."""
    return torch.stack([branch[h].float() for h in hooks[1:]], dim=1)


def head_logits(model: MASt3R, features: list[PairFeatures]) -> torch.Tensor:
    """``(B, 4, 2)`` logits of the four predictions per pair (:attr:`PairFeatures.SLOTS` order).

    Pairs are batched per slot by token count (the heads need one sequence length per call).
    """
    hooks = model.config.hooks
    logits = [[None] * len(PairFeatures.SLOTS) for _ in features]
    for s, (head_name, enc_name, dec_name) in enumerate(PairFeatures.SLOTS):
        head: DoppelgangerHead = getattr(model, head_name)
        groups: dict[int, list[int]] = {}
        for k, f in enumerate(features):
            groups.setdefault(getattr(f, enc_name).shape[0], []).append(k)
        for members in groups.values():
            enc = torch.stack([getattr(features[k], enc_name) for k in members])
            dec = torch.stack([getattr(features[k], dec_name) for k in members])
            out = head(_hook_list(hooks, enc, dec))
            for r, k in enumerate(members):
                logits[k][s] = out[r]
    return torch.stack([torch.stack(row) for row in logits])


# ---------------------------------------------------------------------- feature cache
class FeatureCache:
    """Per-pair frozen-backbone features on disk, keyed by content (never by path)."""

    def __init__(self, root: str | Path, backbone_id: str, preprocess_id: str, dtype: str = "float32"):
        self.root = Path(root)
        self.dtype = getattr(torch, dtype)
        self.producer = f"v{CACHE_VERSION}|{backbone_id}|{preprocess_id}|{dtype}"
        self._hashes: dict[Path, str] = {}

    def key(self, pair: LabelledPair) -> str:
        """Key of the ordered pair (image 1, image 2)."""
        h1, h2 = (self._hash(p) for p in (pair.image1, pair.image2))
        return hashlib.sha256(f"{h1}|{h2}|{self.producer}".encode()).hexdigest()[:40]

    def _hash(self, path: Path) -> str:
        if path not in self._hashes:
            self._hashes[path] = file_sha256(path)
        return self._hashes[path]

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.pt"

    def load(self, key: str) -> PairFeatures | None:
        """Cached features, or ``None`` if absent or unreadable (then recomputed)."""
        path = self.path(key)
        if not path.is_file():
            return None
        try:
            values = torch.load(path, map_location="cpu", weights_only=True)
            return PairFeatures(**{f.name: values[f.name] for f in fields(PairFeatures)})
        except Exception as exc:  # damaged entry: recompute rather than fail the run
            log.warning("feature cache entry %s unreadable (%s): recomputing", path, exc)
            return None

    def save(self, key: str, features: PairFeatures) -> None:
        values = features.to("cpu", self.dtype).to_dict()
        atomic_write_bytes(self.path(key), lambda f: torch.save(values, f))


