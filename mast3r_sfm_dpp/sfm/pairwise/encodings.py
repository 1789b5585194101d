"""A bounded cache of encoder outputs and a pair order that encodes each image about once.

The decoder of a pair needs the encoder tokens of both images. Keeping every image's tokens for the
whole stage costs about 3 MB per image at 512x384 (ViT-L: 768 tokens x 1024 floats), 15 GB for 5,000
images. Instead:

* :func:`pair_order` sorts the pairs so that each image's pairs come close together: images are put in
  reverse Cuthill-McKee order of the pair graph (which keeps the graph's *bandwidth* small: for window
  and retrieval graphs, only a few tens of images are "open" at a time), then pairs run in the order
  of their later image.
* :class:`EncodingCache` drives :class:`backbone.inference.PairInference` through its public methods only
  (``encode_images``, ``forget``, ``encodings``): before each batch of pairs it encodes what is
  missing and, when the cached encodings exceed the memory budget, forgets first those not needed
  again, then those needed furthest in the future (Belady's rule, optimal when the order is known).
  It counts the encodings and how many of them were recomputations of an image encoded before.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Hashable, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import reverse_cuthill_mckee

log = logging.getLogger(__name__)

DEFAULT_BUDGET_MB = 4096.0
"""Default memory budget of the cached encodings (MiB)."""


def pair_order(pairs: Sequence[tuple[int, int]]) -> list[int]:
    """Indices of ``pairs`` in an order that finishes images early (see the module docstring).

    Deterministic; ties keep the input order.
    """
    if not pairs:
        return []
    nodes = sorted({v for p in pairs for v in p})
    local = {v: k for k, v in enumerate(nodes)}
    i = np.array([local[a] for a, _ in pairs])
    j = np.array([local[b] for _, b in pairs])
    n = len(nodes)
    graph = coo_matrix((np.ones(2 * len(pairs)), (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    perm = reverse_cuthill_mckee(graph, symmetric_mode=True)
    pos = np.empty(n, np.int64)
    pos[perm] = np.arange(n)
    later, earlier = np.maximum(pos[i], pos[j]), np.minimum(pos[i], pos[j])
    return [int(k) for k in np.lexsort((np.arange(len(pairs)), earlier, later))]


def bandwidth(pairs: Sequence[tuple[int, int]], order: Sequence[int]) -> int:
    """Largest number of images with pairs both done and still to do, along ``order`` (the working set
    an unbounded cache would hold)."""
    last = {}
    for t, k in enumerate(order):
        for v in pairs[k]:
            last[v] = t
    open_, best = set(), 0
    for t, k in enumerate(order):
        open_.update(pairs[k])
        best = max(best, len(open_))
        open_ -= {v for v in pairs[k] if last[v] == t}
    return best


class EncodingCache:
    """Encoder outputs of a :class:`~backbone.inference.PairInference` kept within a memory budget.

    ``load(i)``: the preprocessed image ``i`` (anything ``encode_images`` accepts); ``budget_mb``:
    ``None`` = unbounded. :meth:`plan` announces the sequence of pair batches so that eviction can look
    ahead; :meth:`ensure` makes the encodings of one batch available.
    """

    def __init__(self, runner, load: Callable[[Hashable], object], budget_mb: float | None = DEFAULT_BUDGET_MB):
        self.runner = runner
        self.load = load
        self.budget = None if budget_mb is None else float(budget_mb) * 2**20
        self.encoded = 0
        """Encoder runs so far (images)."""
        self.recomputed = 0
        """Of :attr:`encoded`, images that had been encoded before and were forgotten."""
        self.peak_bytes = 0
        self._seen: set = set()
        self._uses: dict[Hashable, list[int]] = defaultdict(list)
        self._step = 0

    # -------------------------------------------------------------- bookkeeping
    def _bytes(self, key) -> int:
        enc = self.runner.encodings[key]
        return enc.tokens.element_size() * enc.tokens.numel() + enc.pos.element_size() * enc.pos.numel()

    def cached_bytes(self) -> int:
        return sum(self._bytes(k) for k in self.runner.encodings)

    def note_encoded(self, keys) -> None:
        """Record encodings made outside :meth:`ensure` (e.g. for retrieval descriptors)."""
        for key in keys:
            self.encoded += 1
            self.recomputed += key in self._seen
            self._seen.add(key)
        self.peak_bytes = max(self.peak_bytes, self.cached_bytes())

    def plan(self, batches: Sequence[Sequence[tuple[Hashable, Hashable]]]) -> None:
        """Announce the batches of pairs that :meth:`ensure` will be called with, in order."""
        self._uses = defaultdict(list)
        for t, batch in enumerate(batches):
            for key in {v for p in batch for v in p}:
                self._uses[key].append(t)
        self._step = 0

    def _next_use(self, key) -> float:
        uses = self._uses.get(key, [])
        k = np.searchsorted(uses, self._step)
        return uses[k] if k < len(uses) else np.inf

    # -------------------------------------------------------------- work
    def evict(self, keep: set) -> None:
        """Forget encodings, never those in ``keep``, until the cache fits the budget (unneeded first)."""
        if self.budget is None:
            return
        cached = list(self.runner.encodings)
        total = sum(self._bytes(k) for k in cached)
        if total <= self.budget:
            return
        victims = sorted((k for k in cached if k not in keep), key=lambda k: -self._next_use(k))
        drop = []
        for key in victims:
            if total <= self.budget:
                break
            total -= self._bytes(key)
            drop.append(key)
        self.runner.forget(drop)

    def ensure(self, pairs: Sequence[tuple[Hashable, Hashable]]) -> None:
        """Encodings of every image of ``pairs`` (one planned batch) are in the runner after this."""
        need = {v for p in pairs for v in p}
        missing = [k for k in sorted(need, key=repr) if k not in self.runner.encodings]
        if missing:
            # make room first (the new encodings count too), then encode what is missing
            self.evict(need)
            self.runner.encode_images({k: self.load(k) for k in missing})
            self.note_encoded(missing)
            self.evict(need)
        self.peak_bytes = max(self.peak_bytes, self.cached_bytes())
        self._step += 1

    def forget_unneeded(self) -> None:
        """Forget every encoding with no use left in the plan."""
        self.runner.forget([k for k in list(self.runner.encodings) if self._next_use(k) == np.inf])

    def summary(self) -> str:
        return (f"{self.encoded} encodings, {self.recomputed} recomputed, peak "
                f"{self.peak_bytes / 2**20:.0f} MiB of encodings"
                + ("" if self.budget is None else f" (budget {self.budget / 2**20:.0f} MiB)"))
