"""Similarity transforms (Sim(3)): closed-form fit and RANSAC with a least-squares refit on the inliers."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.geometry import umeyama

log = logging.getLogger(__name__)

WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""


class DegenerateConfiguration(UserError):
    """Too few or collinear points: a similarity transform is not determined."""


# ---------------------------------------------------------------------------------------------- Sim(3)
@dataclass
class Sim3:
    """Similarity ``x -> scale * rotation @ x + translation``."""

    scale: float
    rotation: np.ndarray
    """(3, 3) proper rotation."""
    translation: np.ndarray
    """(3,)"""

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) transformed points of (N, 3) ``x``."""
        return self.scale * np.asarray(x, np.float64) @ self.rotation.T + self.translation

    def to_json(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist()}


# Relative size of the second singular value of the centred points under which they count as collinear.
_COLLINEAR_TOL = 1e-6


def _collinear(x: np.ndarray) -> bool:
    """Whether the (N, 3) points are (numerically) collinear or coincident."""
    sv = np.linalg.svd(x - x.mean(0), compute_uv=False)
    return bool(sv[1] <= _COLLINEAR_TOL * max(sv[0], 1e-300))


def fit_sim3(src: np.ndarray, dst: np.ndarray) -> Sim3:
    """Least-squares Sim(3) with ``dst ~= s R src + t`` for (N, 3) correspondences (N >= 3, not collinear)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    _check_configuration(src, dst)
    return Sim3(*umeyama(src, dst))


def _check_configuration(src: np.ndarray, dst: np.ndarray) -> None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two (N, 3) arrays of equal shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise DegenerateConfiguration(f"a similarity transform needs at least 3 correspondences, got {len(src)}")
    for what, pts in (("source", src), ("target", dst)):
        if _collinear(pts):
            raise DegenerateConfiguration(f"the {len(pts)} {what} points are collinear: a similarity transform "
                                          "is not determined (rotation about their line is free)")


@dataclass(frozen=True)
class Sim3RansacConfig:
    """RANSAC over Sim(3) with the 3-point Umeyama minimal solver."""

    threshold: float = 10.0
    """Inlier distance in target units (metres for geotags). 10 m: about twice the typical error of
    consumer GPS in the open; use the same value for every method compared on a scene."""
    confidence: float = 0.999
    """Stop once a better hypothesis is this unlikely: ``n_iter = log(1 - conf) / log(1 - w**3)``."""
    max_iterations: int = 10_000
    """Cap on the number of hypotheses; when there are at most this many distinct triples, all are tried
    (deterministic and exhaustive)."""
    seed: int = 0
    """Seed of the triple sampler."""
    refine_rounds: int = 10
    """At most this many rounds of refit-on-inliers / re-classification after the best hypothesis."""


@dataclass
class Sim3RansacResult:
    """Outcome of :func:`ransac_sim3`."""

    transform: Sim3
    """Final similarity, refitted on the inliers."""
    inliers: np.ndarray
    """(N,) bool, residual < threshold under ``transform``."""
    residuals: np.ndarray
    """(N,) distances ``|s R src + t - dst|``."""
    hypotheses: int
    """Number of minimal-sample hypotheses evaluated."""

    @property
    def inlier_ratio(self) -> float:
        return float(self.inliers.mean())


def _required_iterations(inlier_fraction: float, confidence: float) -> float:
    if inlier_fraction >= 1.0:
        return 0.0
    if inlier_fraction <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - inlier_fraction ** 3)


def ransac_sim3(src: np.ndarray, dst: np.ndarray, config: Sim3RansacConfig | None = None) -> Sim3RansacResult:
    """Robust ``dst ~= s R src + t`` for (N, 3) correspondences with gross outliers.

    Hypotheses from non-degenerate triples (all triples when there are few enough, else seeded random
    ones with the adaptive stopping rule of :class:`Sim3RansacConfig`), scored by inlier
    count (ties: smaller summed inlier residual), then refitted on the inliers until the set is stable.
    Raises :class:`DegenerateConfiguration` for fewer than 3 points or collinear points.
    """
    config = config or Sim3RansacConfig()
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    _check_configuration(src, dst)
    if config.max_iterations < 1:
        raise ValueError("max_iterations must be >= 1")
    n = len(src)
    rng = np.random.default_rng(config.seed)
    exhaustive = math.comb(n, 3) <= config.max_iterations
    all_triples = np.array(list(combinations(range(n), 3))) if exhaustive else None

    best, best_count, best_cost = None, -1, math.inf
    total = len(all_triples) if exhaustive else config.max_iterations
    needed, done = total, 0
    while done < min(needed, total):
        idx = all_triples[done] if exhaustive else rng.choice(n, 3, replace=False)
        done += 1
        if _collinear(src[idx]) or _collinear(dst[idx]):
            continue
        hypothesis = Sim3(*umeyama(src[idx], dst[idx]))
        res = np.linalg.norm(hypothesis.apply(src) - dst, axis=1)
        inl = res < config.threshold
        count, cost = int(inl.sum()), float(res[inl].sum())
        if count > best_count or (count == best_count and cost < best_cost):
            best, best_count, best_cost = hypothesis, count, cost
            if not exhaustive:
                needed = _required_iterations(best_count / n, config.confidence)
    if best is None:
        raise DegenerateConfiguration(f"all {done} sampled triples of the {n} points are collinear")
    transform, inliers, residuals = _refine(src, dst, best, config)
    return Sim3RansacResult(transform, inliers, residuals, done)


def _refine(src: np.ndarray, dst: np.ndarray, hypothesis: Sim3,
            config: Sim3RansacConfig) -> tuple[Sim3, np.ndarray, np.ndarray]:
    """Refit on inliers while that keeps or grows the inlier set (and the set changes)."""
    residuals = np.linalg.norm(hypothesis.apply(src) - dst, axis=1)
    inliers, transform = residuals < config.threshold, hypothesis
    for _ in range(config.refine_rounds):
        if inliers.sum() < 3 or _collinear(src[inliers]) or _collinear(dst[inliers]):
            break
        candidate = Sim3(*umeyama(src[inliers], dst[inliers]))
        cand_res = np.linalg.norm(candidate.apply(src) - dst, axis=1)
        cand_inl = cand_res < config.threshold
        if cand_inl.sum() < inliers.sum():
            break
        changed = not np.array_equal(cand_inl, inliers)
        transform, residuals, inliers = candidate, cand_res, cand_inl
        if not changed:
            break
    return transform, inliers, residuals
