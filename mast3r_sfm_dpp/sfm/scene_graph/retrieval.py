"""Image retrieval for the ``retrieval-Na-k`` scene graph: an (n, n) similarity matrix from encoder tokens.

Two methods, both on the cached MASt3R encoder tokens of each image ((N, 1024), after ``enc_norm``):

* :func:`global_descriptor` + :func:`similarity_matrix` (default, no extra weights or packages): the
  ``top_k`` highest-norm tokens, each L2-normalised, averaged with their norms as weights, then
  L2-normalised; similarity = cosine. Deterministic (float64, stable sorting). Its weakness against
  ASMK (docs/method.md §2.4): one pooled vector per image is dominated by large uniform regions
  (sky, road, walls) and misses pairs with only *partial* overlap, so long-range and loop-closure edges
  go missing and generic scenes give more false positives. There is no whitening either: all
  descriptors share a common component, so the values are high and only their ranking is meaningful.
* :class:`AsmkRetriever` (optional, ``pip install .[retrieval]``, package ``asmk`` + faiss): the
  MASt3R-SfM retrieval. PCA whitening from ``*_retrieval_trainingfree.pth``, the 300 tokens of largest
  whitened norm as local descriptors, ASMK against the ``*_retrieval_codebook.pkl`` centroids (binary
  residuals, no idf, 1 word per database descriptor, 5 per query descriptor, alpha 3, threshold 0, CPU
  faiss). The whitening key names and the codebook layout are inferred from docs/method.md §2.4 and have
  not been checked against the released files.
"""
from __future__ import annotations

import argparse
import logging
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.core.unpickle import load_allowed

log = logging.getLogger(__name__)

TOP_K = 300
"""Tokens kept per image (largest norm first), for both methods."""


def _as_numpy(tokens: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(tokens, torch.Tensor):
        tokens = tokens.detach().cpu().numpy()
    tokens = np.asarray(tokens, dtype=np.float64)
    if tokens.ndim == 3 and tokens.shape[0] == 1:
        tokens = tokens[0]
    if tokens.ndim != 2 or len(tokens) == 0:
        raise ValueError(f"expected (N, C) encoder tokens, got shape {tokens.shape}")
    return tokens


def top_norm(tokens: np.ndarray, k: int) -> np.ndarray:
    """Indices of the ``k`` rows of largest L2 norm of (N, C) ``tokens`` (stable on ties)."""
    norms = np.linalg.norm(tokens, axis=1)
    return np.argsort(-norms, kind="stable")[:k]


# ---------------------------------------------------------------------- global descriptor
def global_descriptor(tokens: np.ndarray | torch.Tensor, top_k: int = TOP_K) -> np.ndarray:
    """Norm-weighted mean of the L2-normalised ``top_k`` largest-norm tokens, L2-normalised.

    Args:
        tokens: (N, C) (or (1, N, C)) encoder tokens of one image.
        top_k: tokens kept (default :data:`TOP_K`).

    Returns:
        (C,) float32 unit vector.
    """
    t = _as_numpy(tokens)
    t = t[top_norm(t, top_k)]
    norms = np.linalg.norm(t, axis=1, keepdims=True)
    units = t / np.maximum(norms, 1e-12)
    desc = (units * norms).sum(0) / max(norms.sum(), 1e-12)
    return (desc / max(np.linalg.norm(desc), 1e-12)).astype(np.float32)


def similarity_matrix(descriptors: np.ndarray) -> np.ndarray:
    """(n, D) unit descriptors -> (n, n) float64 cosine similarities (symmetric, diagonal 1)."""
    d = np.asarray(descriptors, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"expected (n, D) descriptors, got shape {d.shape}")
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    sim = np.clip(d @ d.T, -1.0, 1.0)
    np.fill_diagonal(sim, 1.0)
    return sim


# ---------------------------------------------------------------------- ASMK path
@dataclass(frozen=True)
class Whitening:
    """PCA whitening ``(x - mean) @ proj``."""

    mean: np.ndarray
    """(1, C) float64."""
    proj: np.ndarray
    """(C, C') float64."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(N, C) -> (N, C')."""
        return (x - self.mean) @ self.proj


@dataclass(frozen=True)
class AsmkParams:
    """ASMK settings of the MASt3R retrieval (defaults = the official values)."""

    multiple_assignment_db: int = 1
    """Visual words per database descriptor. Default 1."""
    multiple_assignment_query: int = 5
    """Visual words per query descriptor. Default 5."""
    alpha: float = 3.0
    """Exponent of the selective kernel. Default 3."""
    threshold: float = 0.0
    """Word similarities below this are ignored. Default 0."""
    binary: bool = True
    """Binarised residuals (Hamming similarity). Default True."""


def _require_asmk():
    try:
        import asmk.codebook
        import asmk.index
        import asmk.inverted_file
        import asmk.kernel
    except ImportError as exc:
        raise UserError(f"ASMK retrieval needs the 'asmk' package and faiss ({exc}); "
                        "install them with: pip install .[retrieval]") from None
    return asmk


def load_codebook(path: str | os.PathLike) -> np.ndarray:
    """(K, C) float32 centroids from a ``*_retrieval_codebook.pkl`` (NumPy-only pickle, checked)."""
    try:
        with open(path, "rb") as f:
            obj = load_allowed(f)
    except (OSError, pickle.UnpicklingError, EOFError, ValueError) as exc:
        raise UserError(f"{path}: cannot load the retrieval codebook ({exc})") from None
    if isinstance(obj, dict):
        arrays = [v for v in obj.values() if isinstance(v, np.ndarray) and v.ndim == 2]
        obj = arrays[0] if len(arrays) == 1 else obj
    if not isinstance(obj, np.ndarray) or obj.ndim != 2:
        raise UserError(f"{path}: expected a (K, C) array of centroids, got {type(obj).__name__}")
    return np.ascontiguousarray(obj, dtype=np.float32)


def codebook_path_for(checkpoint: str | os.PathLike) -> Path:
    """The codebook next to a retrieval checkpoint: last ``_`` token of the name -> ``codebook.pkl``."""
    p = Path(checkpoint)
    return p.with_name(p.stem.rsplit("_", 1)[0] + "_codebook.pkl")


def load_whitenings(checkpoint: str | os.PathLike) -> tuple[Whitening | None, Whitening | None, dict]:
    """Pre- and post-whitening (``None`` when absent) and the training arguments of a retrieval checkpoint.

    The file is loaded with ``weights_only=True`` (``argparse.Namespace`` allow-listed). A state-dict
    pair ``<name>.m`` (mean) / ``<name>.p`` (projection) whose name contains ``prewhiten`` or
    ``postwhiten`` is that stage; a projector with hidden layers (``args.hdims``) is not supported.
    """
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            ckpt = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, OSError... for unusable files
        raise UserError(f"{checkpoint}: cannot load the retrieval checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or "model" not in ckpt:
        raise UserError(f"{checkpoint}: not a retrieval checkpoint (no 'model' entry)")
    args = vars(ckpt["args"]) if isinstance(ckpt.get("args"), argparse.Namespace) else dict(ckpt.get("args") or {})
    if args.get("hdims"):
        raise UserError(f"{checkpoint}: retrieval projector with hidden layers {args['hdims']} is not supported "
                        "(only the training-free whitening head)")
    sd = {k: v.detach().double().numpy() for k, v in ckpt["model"].items() if isinstance(v, torch.Tensor)}
    stages: dict[str, Whitening] = {}
    for stage in ("prewhiten", "postwhiten"):
        means = [k for k in sd if stage in k and k.endswith(".m")]
        if means:
            m, p = means[0], means[0][:-2] + ".p"
            if p not in sd:
                raise UserError(f"{checkpoint}: whitening mean {m} has no projection {p}")
            stages[stage] = Whitening(sd[m].reshape(1, -1), sd[p])
    if not stages:
        raise UserError(f"{checkpoint}: no whitening found (state-dict keys: {', '.join(sorted(sd)) or 'none'})")
    return stages.get("prewhiten"), stages.get("postwhiten"), args


class AsmkRetriever:
    """ASMK similarity of images from their encoder tokens (see module docstring)."""

    def __init__(self, codebook: np.ndarray, prewhiten: Whitening | None = None, postwhiten: Whitening | None = None,
                 top_k: int = TOP_K, params: AsmkParams = AsmkParams()):
        """
        Args:
            codebook: (K, C') float32 centroids.
            prewhiten: applied to all tokens; the norm after it ranks the tokens (the official "attention").
            postwhiten: applied to the kept tokens.
            top_k: local descriptors per image.
            params: ASMK settings.
        """
        self.codebook = np.ascontiguousarray(codebook, dtype=np.float32)
        self.prewhiten, self.postwhiten = prewhiten, postwhiten
        self.top_k = top_k
        self.params = params

    @classmethod
    def from_checkpoint(cls, checkpoint: str | os.PathLike, codebook: str | os.PathLike | None = None,
                        params: AsmkParams = AsmkParams()) -> AsmkRetriever:
        """Build from a ``*_retrieval_trainingfree.pth`` and its codebook (default: next to it)."""
        _require_asmk()
        pre, post, args = load_whitenings(checkpoint)
        centroids = load_codebook(codebook or codebook_path_for(checkpoint))
        return cls(centroids, pre, post, int(args.get("nfeat") or TOP_K), params)

    def local_descriptors(self, tokens: np.ndarray | torch.Tensor) -> np.ndarray:
        """(N, C) tokens -> (min(N, top_k), C') float32 local descriptors."""
        x = _as_numpy(tokens)
        if self.prewhiten is not None:
            x = self.prewhiten(x)
        x = x[np.sort(top_norm(x, self.top_k))]
        if self.postwhiten is not None:
            x = self.postwhiten(x)
        return x.astype(np.float32)

    def similarity_matrix(self, tokens: list[np.ndarray | torch.Tensor], progress: bool = True) -> np.ndarray:
        """(n, n) ASMK scores: row = query image, column = database image (not symmetric)."""
        asmk = _require_asmk()
        descs = [self.local_descriptors(t) for t in progress_bar(tokens, enabled=progress, desc="retrieval descriptors",
                                                                      unit="img")]
        vecs = np.concatenate(descs)
        imids = np.concatenate([np.full(len(d), i) for i, d in enumerate(descs)])
        if vecs.shape[1] != self.codebook.shape[1]:
            raise ValueError(f"descriptor width {vecs.shape[1]} != codebook width {self.codebook.shape[1]}")
        size = len(self.codebook)
        cdb = asmk.codebook.Codebook(asmk.index.initialize_index(gpu_id=None), size=size)
        cdb.index(self.codebook)
        kernel = asmk.kernel.ASMKKernel(cdb, binary=self.params.binary)
        ivf = asmk.inverted_file.IVF.initialize_empty(codebook_size=size, use_idf=False)
        ivf.add(*kernel.aggregate(*cdb.quantize(vecs, imids, multiple_assignment=min(
            self.params.multiple_assignment_db, size))))
        n = len(descs)
        sim = np.zeros((n, n))
        ma = min(self.params.multiple_assignment_query, size)
        for i, d in enumerate(progress_bar(descs, enabled=progress, desc="retrieval queries", unit="img")):
            _, words = cdb.quantize(d, multiple_assignment=ma)
            ranks, scores = ivf.search(*kernel.aggregate_image(d, words), topk=n,
                                       similarity_func=lambda q, v, ids: kernel.similarity(
                                           q, v, ids, alpha=self.params.alpha,
                                           similarity_threshold=self.params.threshold))
            sim[i, ranks] = scores
        return sim
