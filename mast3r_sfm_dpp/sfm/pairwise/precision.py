"""The pair runner of a run: float32 (default), or the opt-in int8 fast CPU mode behind an accuracy guard.

Fast CPU mode (``PairwiseConfig.fast_cpu``, ``--fast-cpu`` of ``score``, ``pairwise`` and ``run``): the
linear layers of the encoder, the decoders and the Doppelgangers++ feed-forward layers run as int8
dynamic-quantised linears (:func:`backbone.quantize.quantized_copy`); everything else stays float32.

Bound and check: int8 rounding moves scores by an amount that depends on the weights and the images,
so it is measured on the run's own data before it is used. :func:`probe_count` pairs (:data:`PROBE_FRACTION` of
the run, at least :data:`PROBE_MIN`, all of them for small runs), spread evenly over the run's pair list
(:func:`probe_pairs`), are scored in both precisions; the fast mode is used only if every probed score moves by at
most :data:`MAX_SCORE_DEVIATION` **and** no probed pair changes side of tau. Otherwise the run falls back to
float32 with a warning (the float32 encodings of the probe are kept). The mode is CPU-only: asking for it
with another device, or together with autocast, is an error.

What the guard promises: the bound holds on the probed pairs as the probe scored them. The other pairs are not
re-checked (that would cost the float32 run the mode saves); their deviation is of the same order but can exceed
the bound (the scoring benchmark prints the largest deviation over all its pairs next to it). Even a probed pair
is scored again by the run, and int8 activations are quantised per batch, so its score depends on the pairs it
is batched with: on the benchmark's small network at 64x48 a probed pair moved by at most 7.3e-3 in the probe and
by 1.08e-2 in the run. Measured: the reference pair
with the tiny reference checkpoint moves by 1e-3 (224) and 4e-3 (512); the full-size architecture with random
weights moved 12 example pairs at 512x384 by up to 1.3e-2, while the first 2 of them (the probe before) moved
less than 1e-2 (issue 26). The probe's cost, which sets :data:`PROBE_FRACTION`: a probed pair is scored in both
precisions with its images encoded in both (the run reuses the int8 encodings and decodes the pair again), so
it costs about 1.4 float32 pairs of the run plus an int8 one at full size (FLOP split of issue 26: 0.48 TFLOP
per encoding, 1.64 for both decoder passes and the DG heads); on the scoring benchmark's small network at 224
the probe of 4 pairs took 26 s where the float32 run of the same 4 pairs took 14 s (loaded machine). At 5 % the
probe costs some 7-10 % of a float32 run, a third to a half of what the int8 mode saves at full size on an
AVX2 CPU (about 20 %): checking more pairs would leave no saving.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from backbone.inference import PairInference
from backbone.model import MASt3R
from backbone.quantize import quantization_available, quantized_copy
from heads.vote import keep, softmax_probs
from mast3r_sfm_dpp.core.errors import UserError

log = logging.getLogger(__name__)

MAX_SCORE_DEVIATION = 0.01
"""Largest accepted |score(int8) - score(float32)| on a probed pair."""
PROBE_FRACTION = 0.05
"""Share of a run's pairs scored in both precisions before the fast mode is accepted."""
PROBE_MIN = 4
"""Fewest probed pairs (every pair of a run with fewer)."""

Loader = Callable[[Hashable], Any]
"""Image id -> prepared image (anything :meth:`PairInference.encode_images` takes)."""
ScoreFn = Callable[[np.ndarray], np.ndarray]
"""``(P, 4)`` positive-class probabilities -> ``(P,)`` scores under the run's vote rule."""


@dataclass(frozen=True)
class FastModeCheck:
    """Outcome of the fast-mode guard on the probe pairs."""

    probed: int
    """Number of pairs scored in both precisions."""
    max_deviation: float
    """Largest |score difference| among them."""
    flipped: int
    """Probed pairs on the other side of tau in int8."""
    accepted: bool
    """Whether the run uses the fast mode."""


def positive_probs(logits: torch.Tensor | np.ndarray) -> np.ndarray:
    """(..., 2 orders, 2 heads, 2) logits -> (..., 4) positive-class probabilities."""
    probs = softmax_probs(logits)[..., 1]
    return probs.reshape(*probs.shape[:-2], 4)


def pair_runner(model: MASt3R, *, device: str | None = None, batch_size: int = 4, autocast: torch.dtype | None = None,
                fast_cpu: bool = False) -> PairInference:
    """A runner in the requested precision (no guard): float32 / autocast, or int8 on the CPU."""
    if not fast_cpu:
        return PairInference(model, device=device, batch_size=batch_size, autocast_dtype=autocast, progress=False)
    if device is not None and torch.device(device).type != "cpu":
        raise UserError(f"the fast CPU mode (int8) runs on the CPU only, not on {device!r}: drop --fast-cpu "
                        "or use --device cpu")
    if autocast is not None:
        raise UserError("the fast CPU mode (int8) and autocast cannot be combined")
    if not quantization_available():
        raise UserError("this PyTorch build has no CPU quantisation engine: the fast CPU mode is unavailable")
    return PairInference(quantized_copy(model.cpu()), device="cpu", batch_size=batch_size, progress=False)


def probe_count(num_pairs: int) -> int:
    """Pairs probed in a run of ``num_pairs``: :data:`PROBE_FRACTION` of them (rounded up), at least
    :data:`PROBE_MIN`, at most all."""
    return min(num_pairs, max(PROBE_MIN, math.ceil(PROBE_FRACTION * num_pairs)))


def probe_pairs(pairs: Sequence[tuple[Hashable, Hashable]]) -> list[tuple[Hashable, Hashable]]:
    """The :func:`probe_count` pairs of ``pairs`` the guard checks, evenly spread over the list (first and last
    included), so that the probe sees images from the whole run rather than its first few."""
    n = probe_count(len(pairs))
    if n == 0:
        return []
    return [pairs[k] for k in sorted({round(x) for x in np.linspace(0, len(pairs) - 1, n)})]


def probe_scores(runner: PairInference, load: Loader, pairs: Sequence[tuple[Hashable, Hashable]],
                 score: ScoreFn) -> np.ndarray:
    """(P,) scores of ``pairs`` with ``runner`` (encoding the images it lacks, from ``load``)."""
    runner.encode_images({i: load(i) for i in {i for pair in pairs for i in pair} - set(runner.encodings)})
    logits = np.stack([res.logits.numpy() for res in runner.run_pairs(pairs)])
    return score(positive_probs(logits))


def check_fast_mode(fast: PairInference, exact: PairInference, load: Loader,
                    pairs: Sequence[tuple[Hashable, Hashable]], score: ScoreFn, tau: float) -> FastModeCheck:
    """Score ``pairs`` with both runners and apply the bound (:data:`MAX_SCORE_DEVIATION`, no side change)."""
    s_fast, s_exact = probe_scores(fast, load, pairs, score), probe_scores(exact, load, pairs, score)
    deviation = float(np.abs(s_fast - s_exact).max())
    flipped = int((keep(s_fast, tau) != keep(s_exact, tau)).sum())
    return FastModeCheck(len(pairs), deviation, flipped, deviation <= MAX_SCORE_DEVIATION and flipped == 0)


def guarded_runner(model: MASt3R, load: Loader, pairs: Sequence[tuple[Hashable, Hashable]], *,
                   score: ScoreFn, tau: float, device: str | None = None, batch_size: int = 4,
                   autocast: torch.dtype | None = None, fast_cpu: bool = False, exact: PairInference | None = None
                   ) -> tuple[PairInference, FastModeCheck | None]:
    """The runner for a run over ``pairs`` (image ids; ``load(id)`` gives the prepared image) and, in fast mode,
    the guard's outcome.

    Without ``fast_cpu`` this is the plain float32 (or autocast) runner and ``None``. With it, the pairs of
    :func:`probe_pairs` are probed (:func:`check_fast_mode`) and the int8 runner is returned if they pass,
    else the float32 one (with a warning). Without DG heads there is no score to check: the fast mode is refused.
    ``exact``: a float32 runner to use (and to probe with), e.g. one that already holds encodings.
    """
    if not fast_cpu:
        return exact or pair_runner(model, device=device, batch_size=batch_size, autocast=autocast), None
    if not model.has_dg_heads:
        raise UserError("the fast CPU mode is checked on classifier scores: it needs Doppelgangers++ weights")
    fast = pair_runner(model, device=device, batch_size=batch_size, autocast=autocast, fast_cpu=True)
    exact = exact or pair_runner(model, device="cpu", batch_size=batch_size)
    check = check_fast_mode(fast, exact, load, probe_pairs(list(pairs)), score, tau)
    if check.accepted:
        exact.forget(list(exact.encodings))
        log.info("fast CPU mode (int8): probe of %d pairs, max score deviation %.2g (bound %.2g), none across tau",
                 check.probed, check.max_deviation, MAX_SCORE_DEVIATION)
        return fast, check
    log.warning("fast CPU mode refused: on %d probe pairs the int8 scores differ by up to %.3g (bound %.2g) and %d "
                "pair(s) change side of tau=%.3g; continuing in float32", check.probed, check.max_deviation,
                MAX_SCORE_DEVIATION, check.flipped, tau)
    fast.forget(list(fast.encodings))
    return exact, check
