"""The pairwise stage: one network pass per unordered pair feeds scores, point maps and matches.

For every unordered pair (i, j) both orders go through the decoder once (encoder outputs cached per
image); the Doppelgangers++ heads score the pair from the same decoder tokens (4-vote by default),
and only for pairs kept at ``tau`` (or all pairs, if asked) the 3D/descriptor heads run and the
reciprocal-NN matches are extracted. Each pair is written to the :class:`ArtefactStore` as soon as it
is done, so an interrupted run loses nothing; a rerun loads what exists (corrupt or stale files are
recomputed) and computes only what is missing.
"""
from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Literal, get_args

import numpy as np
import torch
from tqdm.auto import tqdm

from backbone.inference import PairInference, PairResult
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.vote import (
    DEFAULT_TAU,
    VOTE_RULES,
    VoteRule,
    keep,
    softmax_probs,
    vote_probs,
)
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.sfm.images import ImageFile

from .artefact import FORMAT_VERSION, ArtefactStore, PairArtefact, pair_key
from .matching import MatchingConfig, PassDescriptors, match_pair_symmetric

log = logging.getLogger(__name__)

GeometryPolicy = Literal["kept", "all", "none"]
GEOMETRY_POLICIES: tuple[str, ...] = get_args(GeometryPolicy)


@dataclass
class PairwiseConfig:
    """Parameters of :func:`run_pairwise`."""

    tau: float = DEFAULT_TAU
    """A pair is kept iff its score >= tau (higher = stricter). Default 0.8."""
    vote: VoteRule = "four"
    """'four': the paper's vote over both orders and both heads (default); 'two': the official
    MASt3R-SfM rule over the i->j order only."""
    geometry: GeometryPolicy = "kept"
    """Which pairs get point maps and matches: 'kept' (score >= tau; default), 'all', 'none'."""
    batch_size: int = 4
    """Unordered pairs per decoder call (two rows each) and images per encoder call."""
    precision: Literal["float16", "float32"] = "float16"
    """Storage precision of point maps in artefacts: 'float16' (default, ~3.3 MB/pair at 512x384) or
    'float32'."""
    partner_stride: int = 8
    """Stride of the stored partner point maps (X_ji, X_ij)."""
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    """Reciprocal-NN matching parameters."""
    device: str | None = None
    """'cuda', 'mps', 'cpu' or None (auto)."""
    autocast: Literal["bf16", "fp16"] | None = None
    """CUDA only: 'bf16' or 'fp16' autocast for encoder/decoder (heads stay float32); None = float32."""

    def __post_init__(self) -> None:
        if self.vote not in VOTE_RULES:
            raise ValueError(f"vote must be one of {VOTE_RULES}, got {self.vote!r}")
        if self.geometry not in GEOMETRY_POLICIES:
            raise ValueError(f"geometry must be one of {GEOMETRY_POLICIES}, got {self.geometry!r}")
        if self.precision not in ("float16", "float32"):
            raise ValueError(f"precision must be 'float16' or 'float32', got {self.precision!r}")

    def producer_id(self, weights_id: str, preprocess: PreprocessConfig) -> str:
        """Everything an artefact's content depends on besides the two images."""
        parts = dict(weights=weights_id, preprocess=preprocess.id(), precision=self.precision,
                     stride=self.partner_stride, matching=asdict(self.matching), format=FORMAT_VERSION)
        return hashlib.sha256(repr(sorted(parts.items())).encode()).hexdigest()[:16]


def autocast_dtype(name: str | None) -> torch.dtype | None:
    return {None: None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]


@dataclass
class PairwiseStats:
    """What a run of the stage did."""

    loaded: int = 0
    computed: int = 0
    with_geometry: int = 0


def run_pairwise(images: Sequence[ImageFile], pairs: Sequence[tuple[int, int]], model: MASt3R,
                 weights_id: str, store: ArtefactStore, config: PairwiseConfig = PairwiseConfig(),
                 preprocess: PreprocessConfig = PreprocessConfig(), progress: bool = True,
                 inference: PairInference | None = None, prepared: Sequence[PreprocessedImage] | None = None
                 ) -> tuple[list[PairArtefact], PairwiseStats]:
    """Artefacts for ``pairs`` (indices into ``images``), computing only what the store lacks.

    ``inference``: a runner that may already hold encodings (keyed by image index) to reuse;
    ``prepared``: the images already preprocessed with ``preprocess`` (same order as ``images``).

    Returns the artefacts in the order of ``pairs`` (oriented as given) and run statistics.
    """
    hashes = [im.sha256 or file_sha256(im.path) for im in images]
    producer = config.producer_id(weights_id, preprocess)
    results: dict[int, PairArtefact] = {}
    todo: list[int] = []
    stats = PairwiseStats()
    for k, (i, j) in enumerate(pairs):
        art = store.load_valid(pair_key(hashes[i], hashes[j], producer), hashes[i], hashes[j], need_geometry=False)
        if art is not None and _geometry_ok(art, config):
            art.score, art.branch = (v.item() for v in vote_probs(art.probs, config.vote))
            results[k] = art
        else:
            todo.append(k)
    stats.loaded = len(results)
    if todo:
        log.info("pairwise: %d of %d pairs cached, computing %d", len(results), len(pairs), len(todo))
        runner = inference or PairInference(model, device=config.device, batch_size=config.batch_size,
                                            autocast_dtype=autocast_dtype(config.autocast), progress=False)
        needed = sorted({i for k in todo for i in pairs[k]})
        runner.encode_images({i: prepared[i] if prepared is not None else preprocess.load(images[i].path)
                              for i in tqdm(needed, desc="load images", unit="img", disable=not progress,
                                            leave=False) if i not in runner.encodings})
        index = {pairs[k]: k for k in todo}
        wants = _geometry_rule(config, model.has_dg_heads)
        with tqdm(total=len(todo), desc="pairs", unit="pair", disable=not progress) as bar:
            for res in runner.iter_pairs([pairs[k] for k in todo], geometry=wants):
                k = index[(res.i, res.j)]
                shapes = runner.encodings[res.i].shape, runner.encodings[res.j].shape
                art = _artefact(res, shapes, images, hashes, producer, weights_id, preprocess, config)
                store.save(pair_key(hashes[res.i], hashes[res.j], producer), art)
                results[k] = art
                stats.computed += 1
                stats.with_geometry += art.has_geometry
                bar.update()
    return [results[k] for k in range(len(pairs))], stats


def _geometry_ok(art: PairArtefact, config: PairwiseConfig) -> bool:
    """Whether a cached artefact has all the current policy asks for."""
    if art.has_geometry or config.geometry == "none":
        return True
    if config.geometry == "all":
        return False
    return not keep(vote_probs(art.probs, config.vote)[0][0], config.tau)


def _geometry_rule(config: PairwiseConfig, has_dg_heads: bool):
    """``geometry`` argument of :meth:`PairInference.iter_pairs`: a bool or a per-pair decision."""
    if config.geometry == "all" or (config.geometry == "kept" and not has_dg_heads):
        return True
    if config.geometry == "none":
        return False

    def kept(logits: torch.Tensor) -> bool:
        return bool(keep(vote_probs(_probs(logits), config.vote)[0][0], config.tau))

    return kept


def _probs(logits: torch.Tensor | None) -> np.ndarray:
    """(2 orders, 2 heads, 2) logits -> (4,) positive-class probabilities (NaN without heads)."""
    if logits is None:
        return np.full(4, np.nan, np.float32)
    return softmax_probs(logits)[..., 1].reshape(4)


def _artefact(res: PairResult, shapes: tuple[tuple[int, int], tuple[int, int]], images: Sequence[ImageFile],
              hashes: Sequence[str], producer: str, weights_id: str, preprocess: PreprocessConfig,
              config: PairwiseConfig) -> PairArtefact:
    probs = _probs(res.logits)
    if res.logits is None:
        score, branch = np.float32(np.nan), ""
    else:
        s, b = vote_probs(probs, config.vote)
        score, branch = s[0], str(b[0])
    geometry = None if res.geometry is None else _geometry_arrays(res.geometry, config)
    return PairArtefact(
        image_i=images[res.i].name, image_j=images[res.j].name, hash_i=hashes[res.i], hash_j=hashes[res.j],
        shape_i=tuple(shapes[0]), shape_j=tuple(shapes[1]), probs=probs, score=float(score),
        branch=branch, geometry=geometry, partner_stride=config.partner_stride,
        producer={"id": producer, "weights": weights_id, "preprocess": preprocess.id(), "vote": config.vote,
                  "precision": config.precision},
    )


def _geometry_arrays(g, config: PairwiseConfig) -> dict[str, np.ndarray]:
    """Artefact geometry from the four views: self maps at full resolution, partner maps at the stride.

    Point maps use ``config.precision``; confidences stay float32 (``1 + exp(x)`` overflows float16).
    """
    s, dtype = config.partner_stride, np.dtype(config.precision)

    def sub(t: torch.Tensor) -> np.ndarray:
        h, w = t.shape[0] // s, t.shape[1] // s
        return t[s // 2::s, s // 2::s][:h, :w].numpy()

    xy_i, xy_j, conf = match_pair_symmetric(
        [PassDescriptors(g.ii.desc, g.ji.desc, g.ii.desc_conf, g.ji.desc_conf),
         PassDescriptors(g.ij.desc, g.jj.desc, g.ij.desc_conf, g.jj.desc_conf)], config.matching)
    return {
        "pts_ii": g.ii.pts3d.numpy().astype(dtype), "conf_ii": g.ii.conf.numpy(),
        "pts_jj": g.jj.pts3d.numpy().astype(dtype), "conf_jj": g.jj.conf.numpy(),
        "pts_ji": sub(g.ji.pts3d).astype(dtype), "conf_ji": sub(g.ji.conf),
        "pts_ij": sub(g.ij.pts3d).astype(dtype), "conf_ij": sub(g.ij.conf),
        "xy_i": xy_i.numpy(), "xy_j": xy_j.numpy(), "match_conf": conf.numpy().astype(np.float32),
    }
