"""Pair-score vote rules over Doppelgangers++ head predictions.

Each head prediction is a 2-way softmax ``s = (p_doppelganger, p_true)``. A prediction votes
*positive* if ``s[1] > s[0]`` and *negative* if ``s[0] > s[1]`` (an exact tie votes for nobody).
The pair score is the **max** of the positive-class probabilities when positive votes win, the
**min** when negative votes win, and the **mean** on a tie.

* :func:`four_score_vote` (default, the paper's symmetrised test-time vote and the official
  COLMAP integration): the pair in both orders, head3 and head4 each -> 4 predictions.
* :func:`two_score_vote` (the official MASt3R-SfM integration): one order only -> 2 predictions.

Threshold convention for the whole package: a pair is kept iff ``score >= tau`` (default
``tau = 0.8``; higher tau = stricter). The official MASt3R-SfM script keeps ``score > tau`` and the
official COLMAP script drops ``score < tau``; the two only differ for a score exactly at tau.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
import torch

DEFAULT_TAU = 0.8
"""Default doppelganger threshold of the whole package (keep iff score >= tau), as in the paper."""
BRANCHES = ("max", "min", "mean")
VoteRule = Literal["four", "two"]
"""'four': both pair orders x both heads (the paper's test-time vote); 'two': order i->j only (official MASt3R-SfM)."""
VOTE_RULES: tuple[str, ...] = get_args(VoteRule)


@dataclass(frozen=True)
class VoteResult:
    """Score of one pair and how it was obtained."""

    score: float
    branch: str
    """'max' (positive votes won), 'min' (negative votes won) or 'mean' (tie)."""
    votes_pos: int
    votes_neg: int


def softmax_probs(logits: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(..., 2)`` logits -> ``(..., 2)`` float32 softmax (computed in float32 like the official code)."""
    t = torch.as_tensor(np.asarray(logits, dtype=np.float32) if not torch.is_tensor(logits) else logits)
    return torch.softmax(t.detach().float().cpu(), dim=-1).numpy()


def vote_many(softmaxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised vote over ``(P, K, 2)`` softmaxes (P pairs, K predictions each).

    Returns ``(score (P,) float32, branch (P,) str, votes_pos (P,) int, votes_neg (P,) int)``.
    """
    s = np.asarray(softmaxes, dtype=np.float32)
    if s.ndim != 3 or s.shape[-1] != 2:
        raise ValueError(f"expected softmaxes of shape (P, K, 2), got {s.shape}")
    pos = (s[..., 1] > s[..., 0]).sum(-1)
    neg = (s[..., 0] > s[..., 1]).sum(-1)
    p = s[..., 1]
    score = np.where(pos > neg, p.max(-1), np.where(pos < neg, p.min(-1), p.mean(-1))).astype(np.float32)
    branch = np.where(pos > neg, "max", np.where(pos < neg, "min", "mean"))
    return score, branch, pos, neg


def vote(softmaxes: np.ndarray) -> VoteResult:
    """Vote over ``(K, 2)`` softmaxes of one pair."""
    score, branch, pos, neg = vote_many(np.asarray(softmaxes)[None])
    return VoteResult(float(score[0]), str(branch[0]), int(pos[0]), int(neg[0]))


def four_score_vote(softmax_pq_head3, softmax_pq_head4, softmax_qp_head3, softmax_qp_head4) -> VoteResult:
    """The paper's rule: both pair orders, both heads (4 predictions, each a ``(2,)`` softmax)."""
    return vote(np.stack([np.reshape(s, 2) for s in (softmax_pq_head3, softmax_pq_head4,
                                                      softmax_qp_head3, softmax_qp_head4)]))


def two_score_vote(softmax_head3, softmax_head4) -> VoteResult:
    """The official MASt3R-SfM rule: one pair order, both heads (2 predictions)."""
    return vote(np.stack([np.reshape(softmax_head3, 2), np.reshape(softmax_head4, 2)]))


def vote_rule(softmaxes: np.ndarray, rule: str = "four") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`vote_many` of ``(P, 4, 2)`` softmaxes ordered ``[head3(i,j), head4(i,j), head3(j,i), head4(j,i)]``
    under ``rule`` ('four': all four; 'two': the two of order i->j)."""
    if rule not in VOTE_RULES:
        raise ValueError(f"vote must be one of {VOTE_RULES}, got {rule!r}")
    s = np.asarray(softmaxes, np.float32).reshape(-1, 4, 2)
    return vote_many(s if rule == "four" else s[:, :2])


def vote_probs(probs: np.ndarray, rule: str = "four") -> tuple[np.ndarray, np.ndarray]:
    """Scores and branches of ``(P, 4)`` positive-class probabilities (same order) under ``rule``."""
    p = np.asarray(probs, np.float32).reshape(-1, 4)
    score, branch, _, _ = vote_rule(np.stack([1.0 - p, p], -1), rule)
    return score, branch


def keep(score: float | np.ndarray, tau: float = DEFAULT_TAU) -> bool | np.ndarray:
    """The package-wide decision: keep iff ``score >= tau`` (higher tau = stricter)."""
    return np.asarray(score) >= tau
