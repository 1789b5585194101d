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
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Literal, get_args

import numpy as np
import torch

from backbone.inference import PairInference, PairResult
from backbone.model import MASt3R
from backbone.preprocess import PreprocessConfig, PreprocessedImage
from heads.vote import (
    DEFAULT_TAU,
    VOTE_RULES,
    VoteRule,
    keep,
    vote_probs,
)
from mast3r_sfm_dpp.core.checks import check_batch_size, check_finite, check_int, check_tau
from mast3r_sfm_dpp.core.config import check_field_types
from mast3r_sfm_dpp.core.device import resolve_device
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import file_sha256
from mast3r_sfm_dpp.core.progress import progress_bar
from mast3r_sfm_dpp.sfm.images import ImageFile

from .artefact import FORMAT_VERSION, ArtefactStore, PairArtefact, pair_key
from .encodings import DEFAULT_BUDGET_MB, EncodingCache, pair_order
from .matching import MatchingConfig, PassDescriptors, match_pair_symmetric
from .precision import guarded_runner, positive_probs
from .resources import log_disk_estimate

log = logging.getLogger(__name__)

GeometryPolicy = Literal["kept", "all", "none"]
GEOMETRY_POLICIES: tuple[str, ...] = get_args(GeometryPolicy)


@dataclass(frozen=True)
class PairwiseConfig:
    """Parameters of :func:`compute_artefacts` (the threshold ``tau`` is the run's: :attr:`RunConfig.tau
    <mast3r_sfm_dpp.sfm.pipeline.RunConfig.tau>`, passed to the stage)."""

    vote: VoteRule = "four"
    """'four': the paper's vote over both orders and both heads (default); 'two': the official
    MASt3R-SfM rule over the i->j order only."""
    geometry: GeometryPolicy = "kept"
    """Which pairs get point maps and matches: 'kept' (kept at the run's tau; default), 'all', 'none'."""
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
    fast_cpu: bool = False
    """Opt-in int8 fast CPU mode (encoder, decoder and classifier feed-forward linears), used only if a probe
    of the first pairs keeps every score within 0.01 of float32 and on the same side of tau; else float32."""
    encoding_budget_mb: float | None = DEFAULT_BUDGET_MB
    """Memory budget (MiB) of the cached encoder outputs (about 3 MiB per 512x384 image with ViT-L);
    pairs are ordered so that each image is encoded about once, and an image is encoded again only
    when its encoding had to be forgotten (counted in :class:`PairwiseStats`). ``None``: keep all."""

    def __post_init__(self) -> None:
        if self.vote not in VOTE_RULES:
            raise ValueError(f"vote must be one of {VOTE_RULES}, got {self.vote!r}")
        if self.geometry not in GEOMETRY_POLICIES:
            raise ValueError(f"geometry must be one of {GEOMETRY_POLICIES}, got {self.geometry!r}")
        if self.precision not in ("float16", "float32"):
            raise ValueError(f"precision must be 'float16' or 'float32', got {self.precision!r}")
        check_batch_size(self.batch_size)
        check_int("partner_stride", "stride of the stored partner point maps", self.partner_stride, 1, 256)
        if self.encoding_budget_mb is not None:
            check_finite("encoding_budget_mb", "a memory budget in MiB", self.encoding_budget_mb, 0.0, 1e9)
        check_field_types(self)
        resolve_device(self.device)

    def producer_id(self, weights_id: str, preprocess: PreprocessConfig) -> str:
        """Everything an artefact's content depends on besides the two images."""
        parts = dict(weights=weights_id, preprocess=preprocess.id(), precision=self.precision,
                     stride=self.partner_stride, matching=asdict(self.matching), format=FORMAT_VERSION)
        # reduced-precision network outputs are other outputs: never reused for (or from) a float32 run
        # (only added when set, so that float32 artefacts keep their keys)
        if self.fast_cpu:
            parts["compute"] = "int8"
        elif self.autocast:
            parts["compute"] = self.autocast
        return hashlib.sha256(repr(sorted(parts.items())).encode()).hexdigest()[:16]


def __getattr__(name: str):
    if name == "run_pairwise":  # the old name of compute_artefacts
        warnings.warn("mast3r_sfm_dpp.sfm.pairwise.stage.run_pairwise is now compute_artefacts (the pairwise entry "
                      "point of a run is mast3r_sfm_dpp.sfm.pipeline.run_pairwise)", DeprecationWarning, stacklevel=2)
        return compute_artefacts
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def autocast_dtype(name: str | None) -> torch.dtype | None:
    return {None: None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]


@dataclass
class PairwiseStats:
    """What a run of the stage did."""

    loaded: int = 0
    computed: int = 0
    with_geometry: int = 0
    encoded: int = 0
    """Encoder runs of this stage (images; encodings made for retrieval are not counted)."""
    recomputed: int = 0
    """Of :attr:`encoded`, images encoded again after their encoding was forgotten (memory budget)."""


def compute_artefacts(images: Sequence[ImageFile], pairs: Sequence[tuple[int, int]], model: MASt3R,
                      weights_id: str, store: ArtefactStore, config: PairwiseConfig | None = None,
                      preprocess: PreprocessConfig | None = None, progress: bool = True,
                      inference: PairInference | None = None, prepared: Sequence[PreprocessedImage] | None = None,
                      *, tau: float = DEFAULT_TAU) -> tuple[list[PairArtefact], PairwiseStats]:
    """Artefacts for ``pairs`` (indices into ``images``), computing only what the store lacks.

    The stage's core on images already found and paired; a run calls it through
    :func:`mast3r_sfm_dpp.sfm.pipeline.run_pairwise` (the pairwise entry point: inputs, pairs, manifest).
    ``config`` and ``preprocess`` default (None) to ``PairwiseConfig()`` and ``PreprocessConfig()``;
    ``tau``: the run's threshold (which pairs are kept, for ``geometry='kept'`` and the fast CPU mode's probe).
    ``inference``: a runner that may already hold encodings (keyed by image index) to reuse;
    ``prepared``: the images already preprocessed with ``preprocess`` (same order as ``images``).

    Returns the artefacts in the order of ``pairs`` (oriented as given) and run statistics.
    """
    check_tau(tau)
    config = PairwiseConfig() if config is None else config
    preprocess = PreprocessConfig() if preprocess is None else preprocess
    hashes = [im.sha256 or file_sha256(im.path) for im in images]
    producer = config.producer_id(weights_id, preprocess)
    results: dict[int, PairArtefact] = {}
    todo: list[int] = []
    stats = PairwiseStats()
    for k, (i, j) in enumerate(pairs):
        art = store.load_valid(pair_key(hashes[i], hashes[j], producer), hashes[i], hashes[j], need_geometry=False)
        if art is not None and _geometry_ok(art, config, tau):
            # content-keyed: identical images share files, so the names are those of the request
            art = replace(art, image_i=images[i].name, image_j=images[j].name)
            art.score, art.branch = (v.item() for v in vote_probs(art.probs, config.vote))
            results[k] = art
        else:
            todo.append(k)
    stats.loaded = len(results)
    if todo:
        log.info("pairwise: %d of %d pairs cached, computing %d", len(results), len(pairs), len(todo))
        ordered = [todo[o] for o in pair_order([pairs[k] for k in todo])]

        def load(i: int) -> PreprocessedImage:
            return prepared[i] if prepared is not None else preprocess.load(images[i].path)

        runner = inference or stage_runner(model, config, load, [pairs[k] for k in ordered], tau)
        chunk = 4 * config.batch_size  # pairs per batch of the cache (the decoder batches within it)
        batches = [[pairs[k] for k in ordered[start:start + chunk]] for start in range(0, len(ordered), chunk)]
        first = pairs[ordered[0]][0]
        shape = runner.encodings[first].shape if first in runner.encodings else load(first).shape
        log_disk_estimate(store.root, len(todo), tuple(shape), config.partner_stride, config.precision,
                          config.geometry)
        cache = EncodingCache(runner, load, config.encoding_budget_mb)
        cache.plan(batches)
        cache.forget_unneeded()  # e.g. retrieval encodings of images whose pairs are all on disk
        index = {pairs[k]: k for k in todo}
        wants = _geometry_rule(config, model.has_dg_heads, tau)
        log.info("pairwise: %d pair(s) to compute at %dx%d; a time estimate follows the first pair", len(todo),
                 shape[1], shape[0])
        to_encode = len({v for k in todo for v in pairs[k]} - set(runner.encodings))
        with progress_bar(total=len(todo), enabled=progress, desc="pairs", unit="pair") as bar:
            for batch in batches:
                started, encoded = time.perf_counter(), cache.encoded
                cache.ensure(batch)
                decoding = time.perf_counter()
                for res in runner.iter_pairs(batch, geometry=wants):
                    if stats.computed == 0:  # the first decoder call of this machine: time the rest
                        per_encoding = (decoding - started) / max(cache.encoded - encoded, 1)
                        per_pair = (time.perf_counter() - decoding) / min(config.batch_size, len(batch))
                        log_time_estimate(per_pair, per_encoding, len(todo), to_encode)
                    k = index[(res.i, res.j)]
                    shapes = runner.encodings[res.i].shape, runner.encodings[res.j].shape
                    art = _artefact(res, shapes, images, hashes, producer, weights_id, preprocess, config)
                    store.save(pair_key(hashes[res.i], hashes[res.j], producer), art)
                    results[k] = art
                    stats.computed += 1
                    stats.with_geometry += art.has_geometry
                    bar.update()
                cache.forget_unneeded()
        stats.encoded, stats.recomputed = cache.encoded, cache.recomputed
        log.info("pairwise: %s", cache.summary())
    return [results[k] for k in range(len(pairs))], stats


def log_time_estimate(per_pair_s: float, per_encoding_s: float, num_pairs: int, num_encodings: int) -> float:
    """Log (and return) the expected seconds of the stage: ``num_pairs`` decoder passes and ``num_encodings``
    image encodings at the rates measured on this machine's first batch (encodings recomputed when the
    encoding budget is small come on top)."""
    total = num_pairs * per_pair_s + num_encodings * per_encoding_s
    log.info("pairwise: ~%.0f s for %d pairs (measured on the first batch: %.2f s per pair, %.2f s per image "
             "encoding, %d encodings)", total, num_pairs, per_pair_s, per_encoding_s, num_encodings)
    return total


def stage_runner(model: MASt3R, config: PairwiseConfig, load: Callable[[int], PreprocessedImage],
                 pairs: Sequence[tuple[int, int]], tau: float = DEFAULT_TAU,
                 exact: PairInference | None = None) -> PairInference:
    """The runner of the stage in ``config``'s precision (:func:`~.precision.guarded_runner`: the fast CPU
    mode is probed on the first ``pairs``, no score may change side of ``tau``; ``exact`` is a float32 runner
    to reuse)."""
    return guarded_runner(model, load, pairs, score=lambda p: vote_probs(p, config.vote)[0], tau=tau,
                          device=config.device, batch_size=config.batch_size, autocast=autocast_dtype(config.autocast),
                          fast_cpu=config.fast_cpu, exact=exact)[0]


def _geometry_ok(art: PairArtefact, config: PairwiseConfig, tau: float) -> bool:
    """Whether a cached artefact has all the current policy asks for."""
    if art.has_geometry or config.geometry == "none":
        return True
    if config.geometry == "all":
        return False
    return not keep(vote_probs(art.probs, config.vote)[0][0], tau)


def _geometry_rule(config: PairwiseConfig, has_dg_heads: bool, tau: float):
    """``geometry`` argument of :meth:`PairInference.iter_pairs`: a bool or a per-pair decision."""
    if config.geometry == "all" or (config.geometry == "kept" and not has_dg_heads):
        return True
    if config.geometry == "none":
        return False

    def kept(logits: torch.Tensor) -> bool:
        return bool(keep(vote_probs(_probs(logits), config.vote)[0][0], tau))

    return kept


def _probs(logits: torch.Tensor | None) -> np.ndarray:
    """(2 orders, 2 heads, 2) logits -> (4,) positive-class probabilities (NaN without heads)."""
    if logits is None:
        return np.full(4, np.nan, np.float32)
    return positive_probs(logits)


def _artefact(res: PairResult, shapes: tuple[tuple[int, int], tuple[int, int]], images: Sequence[ImageFile],
              hashes: Sequence[str], producer: str, weights_id: str, preprocess: PreprocessConfig,
              config: PairwiseConfig) -> PairArtefact:
    probs = _probs(res.logits)
    if res.logits is not None and not np.isfinite(probs).all():
        raise UserError(f"the network's classifier output for {images[res.i].name} / {images[res.j].name} is not "
                        f"finite (weights {weights_id[:12]}): damaged weights"
                        + (f" or {config.autocast} overflow (run without autocast)" if config.autocast else ""))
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
