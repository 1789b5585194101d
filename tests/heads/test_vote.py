"""Vote rules on hand-made predictions (every branch, ties, the threshold convention)."""
import numpy as np
import pytest

from heads.vote import four_score_vote, keep, two_score_vote, vote_many


def sm(p):
    return np.array([1 - p, p], dtype=np.float32)


def test_four_score_branches():
    assert four_score_vote(sm(0.9), sm(0.7), sm(0.6), sm(0.2)).branch == "max"
    r = four_score_vote(sm(0.9), sm(0.7), sm(0.6), sm(0.2))
    assert (r.votes_pos, r.votes_neg) == (3, 1) and r.score == pytest.approx(0.9)
    r = four_score_vote(sm(0.1), sm(0.3), sm(0.6), sm(0.2))
    assert (r.branch, r.votes_pos, r.votes_neg) == ("min", 1, 3) and r.score == pytest.approx(0.1)
    r = four_score_vote(sm(0.9), sm(0.7), sm(0.1), sm(0.2))
    assert r.branch == "mean" and r.score == pytest.approx(np.mean([0.9, 0.7, 0.1, 0.2]))


def test_exact_tie_votes_for_nobody():
    r = two_score_vote(sm(0.5), sm(0.9))
    assert (r.votes_pos, r.votes_neg, r.branch) == (1, 0, "max") and r.score == pytest.approx(0.9)
    r = two_score_vote(sm(0.5), sm(0.5))
    assert (r.votes_pos, r.votes_neg, r.branch) == (0, 0, "mean") and r.score == pytest.approx(0.5)


def test_vectorised_matches_scalar():
    rng = np.random.default_rng(0)
    p = rng.uniform(size=(50, 4)).astype(np.float32)
    s = np.stack([1 - p, p], -1)
    score, branch, pos, neg = vote_many(s)
    for k in range(50):
        r = four_score_vote(*s[k])
        assert (r.score, r.branch, r.votes_pos, r.votes_neg) == (pytest.approx(score[k]), branch[k], pos[k], neg[k])


def test_keep_is_inclusive_and_higher_tau_is_stricter():
    assert keep(0.8, 0.8) and not keep(0.7999, 0.8)
    scores = np.linspace(0, 1, 101)
    assert keep(scores, 0.9).sum() < keep(scores, 0.5).sum()
