"""Scene graphs: which image pairs the pairwise stage runs.

Pairs are unordered index pairs ``(i, j)`` with ``i < j``, sorted and unique (the pairwise stage runs
both orders of a pair in one symmetric forward). Graph strings follow MASt3R's syntax (:data:`SYNTAX`),
with stricter parsing than the official code: a missing or unparsable number is an error (the official
code silently uses 3), a window larger than the set is clamped (never duplicating pairs), and an
unknown string lists the accepted forms.

``retrieval-Na-k`` departs from the official graph in two documented ways: the first key image of the
farthest-point sampling is drawn from a *seeded* generator (the official pick is unseeded, so runs
differ), and ``k`` counts true neighbours: image ``i`` is linked to the ``k`` most similar *other*
images (the official k-NN includes the image itself and so yields ``k - 1`` neighbours).
"""
from __future__ import annotations

import io
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes

log = logging.getLogger(__name__)

Pair = tuple[int, int]

SYNTAX = """\
  complete                  every pair
  swin-N[-noncyclic]        each image with the next N (cyclic by default: wraps around the end)
  logwin-N[-noncyclic]      each image with the images at offsets 1, 2, 4, ..., 2**(N-1) (cyclic by default)
  oneref-K                  image K (0-based) with every other image
  retrieval-Na-k            Na key images by farthest-point sampling on retrieval similarity, all key pairs,
                            each other image with its nearest key, and each image with its k nearest neighbours"""
"""The accepted graph strings, with their meaning."""

GRAPH_FORMS = tuple(line.split()[0] for line in SYNTAX.splitlines() if not line.startswith("   "))
"""The forms of :data:`SYNTAX` alone (named in error messages, which are one line)."""

COMPLETE_MAX_IMAGES = 30
"""Largest set for which :func:`default_graph` chooses ``complete``."""

_PATTERNS = {
    "complete": re.compile(r"complete"),
    "swin": re.compile(r"swin-(\d+)(-noncyclic)?"),
    "logwin": re.compile(r"logwin-(\d+)(-noncyclic)?"),
    "oneref": re.compile(r"oneref-(\d+)"),
    "retrieval": re.compile(r"retrieval-(\d+)-(\d+)"),
}


def default_graph(n: int) -> str:
    """``complete`` for up to :data:`COMPLETE_MAX_IMAGES` images, else ``retrieval-20-10``."""
    return "complete" if n <= COMPLETE_MAX_IMAGES else "retrieval-20-10"


def sequential_graph(n: int) -> str:
    """The graph of a video's ``n`` frames: ``logwin-K-noncyclic`` with offsets 1, 2, 4, ... up to the length
    of the sequence (a window of close frames plus log-spaced loop candidates, about ``n log2 n`` pairs)."""
    return f"logwin-{max(1, (n - 1).bit_length())}-noncyclic"


def make_pairs(n: int, graph: str, sim: np.ndarray | None = None, seed: int = 0) -> list[Pair]:
    """Pairs of ``n`` images for a graph string (:data:`SYNTAX`).

    Args:
        n: number of images.
        graph: graph string, e.g. ``'swin-3'``, ``'retrieval-20-10'``.
        sim: (n, n) similarity matrix (higher = more similar), required by ``retrieval``. Row ``i`` is
            image ``i`` as query; it need not be symmetric.
        seed: seed of the first key image in ``retrieval``.

    Returns:
        Sorted unique pairs ``(i, j)``, ``i < j``.

    Raises:
        UserError: unparsable string, ``oneref`` index out of range, or ``retrieval`` without ``sim``.
    """
    kind, args, noncyclic = parse_graph(graph)
    if kind == "complete":
        pairs = {(i, j) for i in range(n) for j in range(i + 1, n)}
    elif kind == "swin":
        pairs = _offset_pairs(n, range(1, min(args[0], n - 1) + 1), cyclic=not noncyclic)
    elif kind == "logwin":
        pairs = _offset_pairs(n, [2 ** e for e in range(min(args[0], n.bit_length())) if 2 ** e < n],
                              cyclic=not noncyclic)
    elif kind == "oneref":
        ref = args[0]
        if ref >= n:
            raise UserError(f"scene graph {graph!r}: reference image {ref} does not exist ({n} images, 0-based)")
        pairs = {(min(ref, j), max(ref, j)) for j in range(n) if j != ref}
    else:
        if sim is None:
            raise UserError(f"scene graph {graph!r} needs a retrieval similarity matrix")
        sim = np.asarray(sim, dtype=np.float64)
        if sim.shape != (n, n):
            raise ValueError(f"similarity matrix of shape {sim.shape} for {n} images")
        pairs = retrieval_pairs(sim, args[0], args[1], seed)
    return sorted(pairs)


def parse_graph(graph: str) -> tuple[str, tuple[int, ...], bool]:
    """Split a graph string into ``(kind, integer arguments, noncyclic)``; :class:`UserError` if invalid."""
    text = graph.strip()
    for kind, pattern in _PATTERNS.items():
        m = pattern.fullmatch(text)
        if m:
            noncyclic = kind in ("swin", "logwin") and m.group(2) is not None
            nums = tuple(int(g) for g in m.groups() if g is not None and g.isdigit())
            if kind in ("swin", "logwin") and nums[0] < 1:
                raise UserError(f"scene graph {graph!r}: the window must be at least 1")
            if kind == "retrieval" and nums[0] < 1:
                raise UserError(f"scene graph {graph!r}: Na must be at least 1")
            return kind, nums, noncyclic
    raise UserError(f"unknown scene graph {graph!r}; expected one of {', '.join(GRAPH_FORMS)} (see --help)")


def _offset_pairs(n: int, offsets, cyclic: bool) -> set[Pair]:
    """Pairs ``{i, i + d}`` for every image ``i`` and offset ``d`` (mod ``n`` when ``cyclic``)."""
    pairs = set()
    for d in offsets:
        for i in range(n):
            j = i + d
            if j >= n:
                if not cyclic:
                    continue
                j %= n
            if i != j:
                pairs.add((min(i, j), max(i, j)))
    return pairs


def retrieval_pairs(sim: np.ndarray, num_keys: int, k: int, seed: int = 0) -> set[Pair]:
    """The ``retrieval-Na-k`` graph on an (n, n) similarity matrix (distance ``1 - sim``).

    1. ``num_keys`` key images by farthest-point sampling: the first drawn with
       ``numpy.random.default_rng(seed)``, each next one maximising its smallest distance from the
       keys chosen so far (ties: lowest index).
    2. All pairs among the keys.
    3. Each other image with its nearest key.
    4. Each image with its ``k`` nearest other images (stable order on ties).
    ``num_keys`` is clamped to ``n`` and ``k`` to ``n - 1``.
    """
    n = len(sim)
    if sim.shape != (n, n) or not np.isfinite(sim).all():
        raise ValueError(f"similarity matrix must be a finite (n, n) array, got shape {sim.shape}")
    if n < 2:
        return set()
    dist = 1.0 - sim
    keys = [int(np.random.default_rng(seed).integers(n))]
    is_key = np.zeros(n, bool)
    is_key[keys[0]] = True
    min_dist = dist[keys[0]].copy()
    for _ in range(min(num_keys, n) - 1):
        keys.append(int(np.argmax(np.where(is_key, -np.inf, min_dist))))
        is_key[keys[-1]] = True
        min_dist = np.minimum(min_dist, dist[keys[-1]])
    pairs = {(min(a, b), max(a, b)) for a in keys for b in keys if a != b}
    key_arr = np.array(keys)
    others = np.flatnonzero(~is_key)
    nearest = key_arr[np.argmin(dist[np.ix_(others, key_arr)], axis=1)]  # first minimum: key order, as before
    pairs.update((int(min(i, j)), int(max(i, j))) for i, j in zip(others, nearest))
    k = min(k, n - 1)
    if k > 0:
        pairs.update(_nearest_pairs(dist, k))
    return pairs


def _nearest_pairs(dist: np.ndarray, k: int, block: int = 1024) -> set[Pair]:
    """Each row's ``k`` smallest off-diagonal entries as pairs, ties to the lowest index (the result of a
    stable argsort), by partial selection: O(n^2) time in blocks of rows instead of one sort per row."""
    n = len(dist)
    out: set[Pair] = set()
    for start in range(0, n, block):
        rows = np.arange(start, min(start + block, n))
        d = dist[rows].copy()
        d[np.arange(len(rows)), rows] = np.inf
        kth = np.partition(d, k - 1, axis=1)[:, k - 1:k]
        below = d < kth
        ties = d == kth
        need = k - below.sum(1)  # how many of the tied values each row takes, lowest index first
        take = below | (ties & (np.cumsum(ties, axis=1) <= need[:, None]))
        r, c = np.nonzero(take)
        i = rows[r]
        out.update(zip(np.minimum(i, c).tolist(), np.maximum(i, c).tolist()))
    return out


# ---------------------------------------------------------------------- pairs files
def read_pairs_file(path: str | os.PathLike, names: list[str]) -> list[Pair]:
    """Read an hloc/COLMAP pairs file (``name1 name2`` per line) into index pairs of ``names``.

    A line with a tab is split on the tab (names with spaces, as :func:`write_pairs_file` writes them), any
    other line on white space. Blank lines and lines starting with ``#`` are ignored; self pairs and
    duplicates (in either order) are dropped.

    Raises:
        UserError: missing file, a line without exactly two names, or a name not in ``names``.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read pairs file ({exc})") from None
    index = {name: i for i, name in enumerate(names)}
    pairs = set()
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in line.split("\t")] if "\t" in line else line.split()
        if len(fields) != 2:
            raise UserError(f"{path}:{lineno}: expected 'name1 name2' (or 'name 1<TAB>name 2' for names with "
                            f"spaces), got {line!r}")
        for name in fields:
            if name not in index:
                raise UserError(f"{path}:{lineno}: unknown image {name!r} (not among the {len(names)} input images)")
        i, j = index[fields[0]], index[fields[1]]
        if i != j:
            pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


def write_pairs_file(path: str | os.PathLike, pairs: Sequence[tuple[str, str]]) -> None:
    """Write ``(name1, name2)`` pairs as ``name1 name2`` lines (atomically); a pair with a space in a name is
    written ``name 1<TAB>name 2``, which :func:`read_pairs_file` reads back.

    Raises:
        UserError: a name that no line format can hold (a tab, a line break, white space at either end).
    """
    buf = io.StringIO()
    for a, b in pairs:
        for name in (a, b):
            if not name.isprintable() or name != name.strip():
                raise UserError(f"{path}: image name {name!r} has a tab, a line break or white space at one end "
                                "and cannot go into a pairs file")
        buf.write(f"{a}\t{b}\n" if " " in a or " " in b else f"{a} {b}\n")
    atomic_write_bytes(Path(path), lambda f: f.write(buf.getvalue().encode("utf-8")))
    log.info("wrote %d pairs to %s", len(pairs), path)
