"""Scene-graph filtering at ``tau`` and connected components (docs/method.md §6.3).

An edge is kept iff (with the filter enabled) its score is ``>= tau`` -- a NaN score (no classifier) is
dropped unless the filter is disabled -- and it has at least ``min_matches`` matches (when the count is
known). Components of the kept graph are found by union-find, ranked largest first (ties: by first image
name); images left alone are reported with the reason. Every evaluated edge is recorded
(:class:`SceneGraphRecord`, written as JSON or CSV).
"""
from __future__ import annotations

import csv
import io
import math
import numbers
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from heads.vote import DEFAULT_TAU, keep
from mast3r_sfm_dpp.core.checks import check_sequence, check_type
from mast3r_sfm_dpp.core.errors import UserError
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import read_json, write_json
from mast3r_sfm_dpp.core.pair_columns import PAIR_COLUMNS
from mast3r_sfm_dpp.sfm.layout import OutputLayout
from mast3r_sfm_dpp.sfm.pairwise.artefact import PairArtefact
from mast3r_sfm_dpp.sfm.scene_graph.graphs import write_pairs_file

DEFAULT_MIN_MATCHES = 16
"""Pairs with fewer matches are dropped."""


@dataclass
class Edge:
    """An evaluated pair, whatever produced it."""

    image_i: str
    image_j: str
    score: float
    """Doppelganger score (NaN: no classifier)."""
    num_matches: int | None = None
    """Number of matches; ``None`` if unknown (then never dropped for it)."""
    probs: tuple[float, float, float, float] = (math.nan,) * 4
    """The four head probabilities (see :mod:`mast3r_sfm_dpp.sfm.pairwise.artefact`)."""
    branch: str = ""
    """Vote branch that produced the score."""

    @classmethod
    def of(cls, item: EdgeLike) -> Edge:
        """An :class:`Edge` from an edge, a :class:`PairArtefact` or a tuple ``(i, j, score[, num_matches])``
        (names converted with ``str``)."""
        if isinstance(item, Edge):
            return item
        if isinstance(item, PairArtefact):
            return cls(item.image_i, item.image_j, float(item.score), item.num_matches,
                       tuple(float(p) for p in item.probs), item.branch)
        i, j, score, *rest = item
        return cls(str(i), str(j), float(score), int(rest[0]) if rest else None)


EdgeLike = Edge | PairArtefact | tuple

SCENE_GRAPH_COLUMNS = (*PAIR_COLUMNS, "num_matches", "keep", "reason")
"""Columns of ``scene_graph.csv``: those of the scores CSV for the pair, its matches, the decision, and why a
dropped edge was dropped ('' if kept)."""


def _edge(k: int, item: object) -> Edge:
    """``Edge.of(item)``, or a ``TypeError`` naming ``edges[k]``."""
    if not isinstance(item, (Edge, PairArtefact)) and not (
            isinstance(item, (tuple, list)) and len(item) in (3, 4) and not isinstance(item[2], bool)
            and isinstance(item[2], numbers.Real)):
        raise TypeError(f"edges[{k}] must be an Edge, a PairArtefact or a tuple (name_i, name_j, score"
                        f"[, num_matches]), got {type(item).__name__} {item!r:.80}")
    return Edge.of(item)


@dataclass
class EdgeRecord:
    """One evaluated edge and what the filter did with it."""

    image_i: str
    image_j: str
    probs: list[float]
    score: float
    branch: str
    num_matches: int | None
    kept: bool
    reason: str
    """Why it was dropped ('' if kept)."""


@dataclass
class SceneGraphRecord:
    """Every evaluated edge, the components and the isolated images of one filtering run."""

    tau: float
    filter_enabled: bool
    min_matches: int
    edges: list[EdgeRecord] = field(default_factory=list)
    components: list[list[str]] = field(default_factory=list)
    """Image names of each component with >= 2 images, largest first."""
    isolated: dict[str, str] = field(default_factory=dict)
    """Image name -> why it is in no component."""

    def to_dict(self) -> dict:
        """JSON-ready dict (NaN written as ``null``)."""
        d = asdict(self)
        for e in d["edges"]:
            e["score"] = _finite_or_none(e["score"])
            e["probs"] = [_finite_or_none(p) for p in e["probs"]]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SceneGraphRecord:
        nan = lambda x: math.nan if x is None else float(x)  # noqa: E731
        edges = [EdgeRecord(**{**e, "score": nan(e["score"]), "probs": [nan(p) for p in e["probs"]]})
                 for e in d["edges"]]
        return cls(d["tau"], d["filter_enabled"], d["min_matches"], edges, d["components"], d["isolated"])

    def write_json(self, path: str | Path) -> None:
        """Write :meth:`to_dict` atomically."""
        write_json(path, self.to_dict())

    @classmethod
    def read_json(cls, path: str | Path) -> SceneGraphRecord:
        """The record written by :meth:`write_json` (:class:`~mast3r_sfm_dpp.core.jsonsafe.JsonFileError` if the
        file is unreadable, :class:`UserError` if it is not a scene-graph record)."""
        data = read_json(path, "scene graph record")
        try:
            return cls.from_dict(data)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise UserError(f"{path}: not a scene graph record ({type(exc).__name__}: {exc})") from None

    def write_csv(self, path: str | Path) -> None:
        """One row per edge (atomic): :data:`SCENE_GRAPH_COLUMNS`, the scores CSV's vocabulary."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(SCENE_GRAPH_COLUMNS)
        for e in self.edges:
            w.writerow([e.image_i, e.image_j, *[f"{p:.6g}" for p in e.probs], f"{e.score:.6g}", e.branch,
                        "" if e.num_matches is None else e.num_matches, int(e.kept), e.reason])
        data = buf.getvalue().encode()
        atomic_write_bytes(Path(path), lambda f: f.write(data))


@dataclass
class FilteredGraph:
    """Result of :func:`filter_graph`."""

    edges: list[Edge]
    """The evaluated edges in input order."""
    kept: list[bool]
    """Per edge, whether it was kept."""
    components: list[list[str]]
    """Image names of each component with >= 2 images (sorted), largest first."""
    isolated: dict[str, str]
    """Image name -> reason, for images in no component."""
    record: SceneGraphRecord

    def component_edges(self, k: int) -> list[int]:
        """Indices (into :attr:`edges`) of the kept edges of component ``k``."""
        names = set(self.components[k])
        return [n for n, (e, keep) in enumerate(zip(self.edges, self.kept)) if keep and e.image_i in names]


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else x


def drop_reason(edge: Edge, tau: float, min_matches: int, filter_enabled: bool) -> str:
    """Why ``edge`` is dropped, or '' if it is kept (keep iff score >= tau and enough matches)."""
    if edge.image_i == edge.image_j:
        return "self pair"
    if filter_enabled and math.isnan(edge.score):
        return "no doppelganger score (NaN)"
    if filter_enabled and not keep(edge.score, tau):
        return f"doppelganger filter: score {edge.score:.3f} < tau {tau:g}"
    if edge.num_matches is not None and edge.num_matches < min_matches:
        return f"too few matches ({edge.num_matches} < {min_matches})"
    return ""


class _UnionFind:
    def __init__(self, items: Iterable[str]):
        self.parent = {x: x for x in items}

    def find(self, x: str) -> str:
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a: str, b: str) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


def _isolation_reason(dropped: list[tuple[Edge, str]]) -> str:
    if not dropped:
        return "in no evaluated pair"
    by_filter = [e for e, why in dropped if why.startswith(("doppelganger", "no doppelganger"))]
    others = len(dropped) - len(by_filter)
    scores = [e.score for e in by_filter if not math.isnan(e.score)]
    best = f"best score {max(scores):.2f}" if scores else "no score"
    if by_filter and not others:
        return f"all edges dropped by the doppelganger filter ({best})"
    matches = [e.num_matches or 0 for e, why in dropped if why.startswith("too few")]
    if not by_filter:
        return "no pair with matches" if max(matches, default=0) == 0 else \
            f"no pair with enough matches (best {max(matches)})"
    return f"all edges dropped: {len(by_filter)} by the doppelganger filter ({best}), {others} for other reasons"


def filter_graph(edges: Iterable[EdgeLike], tau: float = DEFAULT_TAU, min_matches: int = DEFAULT_MIN_MATCHES,
                 filter_enabled: bool = True, images: Iterable[str] | None = None) -> FilteredGraph:
    """Filter ``edges`` and split the kept graph into connected components.

    ``images`` lists every input image (so that images in no pair are reported too); images that only
    appear in ``edges`` are added. A repeated unordered pair is evaluated once (later copies dropped).
    Raises ``TypeError`` naming the argument for anything else than a list of edges / artefacts /
    ``(name_i, name_j, score[, num_matches])`` tuples, or ``images`` that is not a list of names.
    """
    edges = [_edge(k, e) for k, e in enumerate(check_sequence("edges", edges, "edges, PairArtefacts or tuples"))]
    if images is not None:
        images = check_sequence("images", images, "image names")
        for k, name in enumerate(images):
            check_type(f"images[{k}]", name, str, "an image name")
    names = list(dict.fromkeys([*(images or []), *(n for e in edges for n in (e.image_i, e.image_j))]))
    uf = _UnionFind(names)
    seen: set[frozenset] = set()
    kept, records, dropped_of = [], [], {n: [] for n in names}
    for e in edges:
        key = frozenset((e.image_i, e.image_j))
        why = "duplicate pair" if key in seen else drop_reason(e, tau, min_matches, filter_enabled)
        seen.add(key)
        kept.append(not why)
        records.append(EdgeRecord(e.image_i, e.image_j, list(e.probs), e.score, e.branch, e.num_matches,
                                  not why, why))
        if why:
            for n in (e.image_i, e.image_j):
                dropped_of[n].append((e, why))
        else:
            uf.union(e.image_i, e.image_j)
    groups: dict[str, list[str]] = {}
    for n in names:
        groups.setdefault(uf.find(n), []).append(n)
    comps = sorted((sorted(g) for g in groups.values() if len(g) >= 2), key=lambda g: (-len(g), g[0]))
    isolated = {g[0]: _isolation_reason(dropped_of[g[0]]) for g in groups.values() if len(g) == 1}
    record = SceneGraphRecord(tau, filter_enabled, min_matches, records, comps, isolated)
    return FilteredGraph(edges=edges, kept=kept, components=comps, isolated=isolated, record=record)


def pairwise_edges(artefacts: Sequence[PairArtefact]) -> list[Edge]:
    """Edges of the scene-graph record; a score-only artefact has an unknown match count (not zero)."""
    return [replace(Edge.of(a), num_matches=a.num_matches if a.has_geometry else None) for a in artefacts]


def write_scene_graph(record: SceneGraphRecord, out: str | os.PathLike) -> None:
    """``scene_graph.json``, ``scene_graph.csv`` and ``pairs.txt`` (the kept edges) of ``record`` into ``out``."""
    layout = OutputLayout(Path(out))
    record.write_json(layout.scene_graph_json)
    record.write_csv(layout.scene_graph_csv)
    write_pairs_file(layout.pairs, [(e.image_i, e.image_j) for e in record.edges if e.kept])
