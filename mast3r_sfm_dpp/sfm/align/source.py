"""Where the alignment reads its pairs from: any sequence of pair artefacts, loaded one at a time.

The alignment only indexes its source (``len``, ``source[k]``) and reads each pair a few times in
streaming passes, never holding more than one pair's full-resolution maps: a plain list works, and so
does :class:`StoredArtefacts`, which loads every access from an
:class:`~mast3r_sfm_dpp.sfm.pairwise.artefact.ArtefactStore` and keeps nothing. A source may also offer
``header(k)`` (:class:`PairHeader`: names, shapes and match statistics without the maps), which the
first pass uses when present.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mast3r_sfm_dpp.core.npz import NpzError, read_npz
from mast3r_sfm_dpp.sfm.pairwise.artefact import (
    MAX_META_BYTES,
    ArtefactError,
    ArtefactStore,
    PairArtefact,
    member_limits,
    read_meta,
)


@dataclass(frozen=True)
class PairHeader:
    """What the alignment needs to know about a pair before reading its maps."""

    image_i: str
    image_j: str
    shape_i: tuple[int, int]
    shape_j: tuple[int, int]
    num_matches: int
    weight: float
    """Matches x mean match confidence (the spanning-tree and averaging weight)."""
    has_geometry: bool
    partner_stride: int = 8


def header_of(art: PairArtefact) -> PairHeader:
    """The :class:`PairHeader` of a loaded artefact."""
    conf = art.geometry["match_conf"] if art.has_geometry else np.zeros(0)
    return PairHeader(art.image_i, art.image_j, tuple(art.shape_i), tuple(art.shape_j), len(conf),
                      _weight(conf), art.has_geometry, int(art.partner_stride))


def _weight(conf: np.ndarray) -> float:
    """:attr:`PairHeader.weight` of the (M,) match confidences."""
    return float(len(conf) * conf.astype(np.float64).mean()) if len(conf) else 0.0


def pair_header(source: Sequence[PairArtefact], k: int) -> PairHeader:
    """``source.header(k)`` when the source has it, else the header of ``source[k]``."""
    header = getattr(source, "header", None)
    return header(k) if callable(header) else header_of(source[k])


class Subset(Sequence):
    """The pairs ``indices`` of a source (a view: nothing is loaded)."""

    def __init__(self, source: Sequence[PairArtefact], indices: Sequence[int]):
        self.source, self.indices = source, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return Subset(self.source, self.indices[k])
        return self.source[self.indices[k]]

    def header(self, k: int) -> PairHeader:
        return pair_header(self.source, self.indices[k])


class StoredArtefacts(Sequence):
    """Artefacts of a store, each access loaded from disk (nothing is cached).

    ``keys``: the artefact keys, in the order of the sequence (default: all of the store, sorted).
    """

    def __init__(self, store: ArtefactStore, keys: Sequence[str] | None = None):
        self.store = store
        self.keys = list(store.keys() if keys is None else keys)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return StoredArtefacts(self.store, self.keys[k])
        return self.store.load(self.keys[k])

    def header(self, k: int) -> PairHeader:
        """Names, shapes and match statistics, reading only the small arrays of the file (with the bounds
        and checks of :meth:`ArtefactStore.load`: the full load validates the rest)."""
        path = self.store.path(self.keys[k])
        try:
            meta = read_meta(read_npz(path, lambda name: MAX_META_BYTES, names=["meta"]).get("meta"), str(path))
            conf = np.zeros(0)
            if meta["has_geometry"]:
                limit = member_limits(meta)["match_conf"]
                conf = read_npz(path, lambda name: limit, names=["match_conf"])["match_conf"]
        except (NpzError, KeyError) as exc:
            raise ArtefactError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from None
        return PairHeader(meta["image_i"], meta["image_j"], tuple(meta["shape_i"]), tuple(meta["shape_j"]),
                          len(conf), _weight(conf), meta["has_geometry"], meta["partner_stride"])
