"""One column vocabulary for the per-pair CSV files: ``score``'s scores CSV and an output folder's ``scene_graph.csv``.

Both start with :data:`PAIR_COLUMNS` (the two names, the four positive-class probabilities -- head3/head4 for
the order image1->image2, then image2->image1 --, the voted score and the vote branch) and name the decision
at tau ``keep`` (1 = kept). Files written before this vocabulary (``scene_graph.csv`` with ``image_i``,
``image_j``, ``prob_0``..``prob_3``, ``kept``) are read through :func:`current_names`.
"""
from __future__ import annotations

from collections.abc import Sequence

PAIR_COLUMNS = ("image1", "image2", "p_head3_12", "p_head4_12", "p_head3_21", "p_head4_21", "score", "branch")
"""The leading columns of every per-pair CSV."""

OLD_NAMES = {"image_i": "image1", "image_j": "image2", "prob_0": "p_head3_12", "prob_1": "p_head4_12",
             "prob_2": "p_head3_21", "prob_3": "p_head4_21", "kept": "keep"}
"""Column names of earlier releases -> the current ones."""


def current_names(header: Sequence[str]) -> list[str]:
    """``header`` with the old column names (:data:`OLD_NAMES`) replaced by the current ones."""
    return [OLD_NAMES.get(name.strip(), name.strip()) for name in header]
