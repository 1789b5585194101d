"""Pair artefacts: the on-disk contract between the pairwise stage and everything after it.

One file per *unordered* image pair, written atomically, keyed by content (the two images'
bytes, the preprocessing parameters and the weights), never by path. Any pairwise predictor can
write these files and use the later stages (filtering, alignment, export).

Format (version :data:`FORMAT_VERSION`): an uncompressed ``.npz`` without pickles holding

=================  ==================  ==========================================================
key                shape / dtype       meaning
=================  ==================  ==========================================================
``meta``           0-d str (JSON)      version, names, hashes, network shapes, producer info
``probs``          (4,) float32        positive-class ("same surface") probabilities
                                       ``[head3(i,j), head4(i,j), head3(j,i), head4(j,i)]``;
                                       NaN when the producer has no classifier
``pts_ii``         (Hi, Wi, 3)         view i's points in camera i (pass i->j), full resolution
``conf_ii``        (Hi, Wi)            their confidence (>= 1)
``pts_jj``         (Hj, Wj, 3)         view j's points in camera j (pass j->i)
``conf_jj``        (Hj, Wj)
``pts_ji``         (Hj/s, Wj/s, 3)     view j's points in camera i (pass i->j), stride ``s``
                                       (``meta['partner_stride']``) sampled at pixels
                                       ``s//2 + k*s``
``conf_ji``        (Hj/s, Wj/s)
``pts_ij``         (Hi/s, Wi/s, 3)     view i's points in camera j (pass j->i), same sampling
``conf_ij``        (Hi/s, Wi/s)
``xy_i``, ``xy_j`` (M, 2) int32        matched pixels ``(x, y)`` at network resolution
``match_conf``     (M,) float32        match confidence
=================  ==================  ==========================================================

Geometry keys (``pts_*``, ``conf_*``, matches) are absent when only scores were computed
(``meta['has_geometry'] = false``), e.g. for pairs the classifier dropped. Point maps are stored
as float16 unless the producer asked for float32; confidences as float32. At 512x384 with the
default stride 8 a pair with geometry takes about 4.0 MB (float16 points; 6.4 MB with float32
points) plus 20 bytes per match; a score-only pair about 1 KB.

Conventions: OpenCV camera frame (x right, y down, z forward); pixel ``(x, y)`` has its centre at
integer coordinates.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from backbone.preprocess import MAX_SIZE
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.npz import HEADER_SLACK, NpzError, meta_array, read_meta_array, read_npz

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
GEOMETRY_KEYS = ("pts_ii", "conf_ii", "pts_jj", "conf_jj", "pts_ji", "conf_ji", "pts_ij", "conf_ij",
                 "xy_i", "xy_j", "match_conf")


MAX_META_BYTES = 1 << 20
"""Largest ``meta`` member accepted (a genuine one is about 1 KB)."""


class ArtefactError(RuntimeError):
    """An artefact file that cannot be used (corrupt, stale or of another version)."""


def pair_key(hash_a: str, hash_b: str, producer_id: str) -> str:
    """Key of an unordered pair: independent of the order of the two image hashes.

    ``producer_id`` must capture everything else the artefact depends on (weights hash,
    preprocessing parameters, matching parameters, precision).
    """
    lo, hi = sorted((hash_a, hash_b))
    return hashlib.sha256(f"v{FORMAT_VERSION}|{lo}|{hi}|{producer_id}".encode()).hexdigest()[:40]


@dataclass
class PairArtefact:
    """Everything later stages need to know about one unordered pair (i, j)."""

    image_i: str
    image_j: str
    hash_i: str
    hash_j: str
    shape_i: tuple[int, int]
    """Network-resolution (H, W) of image i."""
    shape_j: tuple[int, int]
    probs: np.ndarray
    """(4,) positive-class probabilities, see module docstring."""
    score: float
    """Final doppelganger score of the pair (higher = more likely a true match)."""
    branch: str = ""
    """Vote branch that produced ``score`` ('max', 'min', 'mean'; '' if external)."""
    geometry: dict[str, np.ndarray] | None = None
    """Geometry arrays (keys :data:`GEOMETRY_KEYS`) or ``None`` when only scored."""
    partner_stride: int = 8
    producer: dict[str, Any] = field(default_factory=dict)
    """Free-form description of what produced the file (model, weights hash, parameters)."""

    @property
    def has_geometry(self) -> bool:
        return self.geometry is not None

    @property
    def num_matches(self) -> int:
        return 0 if self.geometry is None else int(len(self.geometry["xy_i"]))

    def swapped(self) -> PairArtefact:
        """The same pair seen as (j, i)."""
        g = self.geometry
        if g is not None:
            g = {"pts_ii": g["pts_jj"], "conf_ii": g["conf_jj"], "pts_jj": g["pts_ii"], "conf_jj": g["conf_ii"],
                 "pts_ji": g["pts_ij"], "conf_ji": g["conf_ij"], "pts_ij": g["pts_ji"], "conf_ij": g["conf_ji"],
                 "xy_i": g["xy_j"], "xy_j": g["xy_i"], "match_conf": g["match_conf"]}
        probs = np.asarray(self.probs)[[2, 3, 0, 1]]
        return replace(self, image_i=self.image_j, image_j=self.image_i, hash_i=self.hash_j, hash_j=self.hash_i,
                       shape_i=self.shape_j, shape_j=self.shape_i, probs=probs, geometry=g)

    # ------------------------------------------------------------------ (de)serialisation
    def to_arrays(self) -> dict[str, np.ndarray]:
        meta = {
            "format_version": FORMAT_VERSION,
            "image_i": self.image_i, "image_j": self.image_j,
            "hash_i": self.hash_i, "hash_j": self.hash_j,
            "shape_i": list(map(int, self.shape_i)), "shape_j": list(map(int, self.shape_j)),
            "score": float(self.score), "branch": self.branch,
            "has_geometry": self.has_geometry, "partner_stride": int(self.partner_stride),
            "producer": self.producer,
        }
        arrays = {"meta": meta_array(meta), "probs": np.asarray(self.probs, dtype=np.float32).reshape(4)}
        if self.geometry is not None:
            missing = set(GEOMETRY_KEYS) - set(self.geometry)
            if missing:
                raise ArtefactError(f"geometry lacks {sorted(missing)}")
            arrays.update({k: np.asarray(self.geometry[k]) for k in GEOMETRY_KEYS})
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], source: str = "<memory>") -> PairArtefact:
        """The artefact of :meth:`to_arrays` output, every field checked (:class:`ArtefactError` if not)."""
        meta = read_meta(arrays.get("meta"), source)
        shape_i, shape_j, stride = tuple(meta["shape_i"]), tuple(meta["shape_j"]), meta["partner_stride"]
        probs = _check_probs(arrays.get("probs"), source)
        geometry = None
        if meta["has_geometry"]:
            missing = [k for k in GEOMETRY_KEYS if k not in arrays]
            if missing:
                raise ArtefactError(f"{source}: geometry arrays missing: {missing}")
            geometry = {k: np.asarray(arrays[k]) for k in GEOMETRY_KEYS}
            _check_geometry(geometry, shape_i, shape_j, stride, source)
        return cls(image_i=meta["image_i"], image_j=meta["image_j"], hash_i=meta["hash_i"], hash_j=meta["hash_j"],
                   shape_i=shape_i, shape_j=shape_j, probs=probs, score=float(meta["score"]),
                   branch=meta.get("branch", ""), geometry=geometry, partner_stride=stride,
                   producer=meta.get("producer", {}))


_META_FIELDS: dict[str, tuple[type, ...]] = {
    "format_version": (int,), "image_i": (str,), "image_j": (str,), "hash_i": (str,), "hash_j": (str,),
    "shape_i": (list,), "shape_j": (list,), "score": (int, float), "has_geometry": (bool,),
    "partner_stride": (int,),
}
"""Required keys of the ``meta`` record and their JSON types (``branch`` and ``producer`` are optional)."""


def read_meta(value: Any, source: str) -> dict[str, Any]:
    """The ``meta`` record of an artefact, with every key :meth:`PairArtefact.from_arrays` uses checked."""
    try:
        meta = read_meta_array(value)
    except NpzError as exc:
        raise ArtefactError(f"{source}: {exc}") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise ArtefactError(f"{source}: format version {meta.get('format_version')!r} (expected {FORMAT_VERSION})")
    for key, types in _META_FIELDS.items():
        if key not in meta:
            raise ArtefactError(f"{source}: 'meta' lacks {key!r}")
        value = meta[key]
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            expected = " or ".join(t.__name__ for t in types)
            raise ArtefactError(f"{source}: 'meta' {key!r} is {value!r}, expected {expected}")
    for key in ("shape_i", "shape_j"):
        shape = meta[key]
        if len(shape) != 2 or not all(type(d) is int and 1 <= d <= MAX_SIZE for d in shape):
            raise ArtefactError(f"{source}: 'meta' {key!r} is {shape!r}, expected [H, W] in 1..{MAX_SIZE}")
    smallest = min(*meta["shape_i"], *meta["shape_j"])
    if not 1 <= meta["partner_stride"] <= smallest:
        raise ArtefactError(f"{source}: 'meta' partner_stride {meta['partner_stride']} not in 1..{smallest}")
    if not isinstance(meta.get("branch", ""), str) or not isinstance(meta.get("producer", {}), dict):
        raise ArtefactError(f"{source}: 'meta' branch must be a string and producer an object")
    return meta


def member_limits(meta: dict[str, Any]) -> dict[str, int]:
    """Upper bound (bytes, 8 per element) of every array of an artefact with this ``meta``."""
    (hi, wi), (hj, wj), s = meta["shape_i"], meta["shape_j"], meta["partner_stride"]
    matches = min(hi * wi, hj * wj)
    elements = {"probs": 4, "pts_ii": hi * wi * 3, "conf_ii": hi * wi, "pts_jj": hj * wj * 3, "conf_jj": hj * wj,
                "pts_ji": (hj // s) * (wj // s) * 3, "conf_ji": (hj // s) * (wj // s),
                "pts_ij": (hi // s) * (wi // s) * 3, "conf_ij": (hi // s) * (wi // s),
                "xy_i": 2 * matches, "xy_j": 2 * matches, "match_conf": matches}
    return {name: 8 * n + HEADER_SLACK for name, n in elements.items()}


def _check_probs(probs: Any, source: str) -> np.ndarray:
    """(4,) probabilities in [0, 1], or all NaN (a producer without classifier)."""
    if not isinstance(probs, np.ndarray) or probs.shape != (4,) or probs.dtype.kind != "f":
        raise ArtefactError(f"{source}: 'probs' must be 4 floats, got "
                            f"{getattr(probs, 'shape', None)} {getattr(probs, 'dtype', type(probs).__name__)}")
    probs = probs.astype(np.float32)
    if not (np.isnan(probs).all() or ((probs >= 0) & (probs <= 1)).all()):
        raise ArtefactError(f"{source}: 'probs' {probs.tolist()} are not probabilities in [0, 1]")
    return probs


def _check_geometry(g: dict[str, np.ndarray], shape_i: tuple, shape_j: tuple, s: int, source: str) -> None:
    """Shapes, dtypes and value ranges of the geometry arrays."""
    expected = {
        "pts_ii": shape_i + (3,), "conf_ii": shape_i, "pts_jj": shape_j + (3,), "conf_jj": shape_j,
        "pts_ji": (shape_j[0] // s, shape_j[1] // s, 3), "conf_ji": (shape_j[0] // s, shape_j[1] // s),
        "pts_ij": (shape_i[0] // s, shape_i[1] // s, 3), "conf_ij": (shape_i[0] // s, shape_i[1] // s),
    }
    for key, shape in expected.items():
        if tuple(g[key].shape) != shape:
            raise ArtefactError(f"{source}: {key} has shape {tuple(g[key].shape)}, expected {shape}")
        if g[key].dtype not in (np.float16, np.float32):
            raise ArtefactError(f"{source}: {key} has dtype {g[key].dtype}, expected float16 or float32")
        values = g[key]
        if not (np.isfinite(values).all() if key.startswith("pts") else (values >= 1).all()):
            raise ArtefactError(f"{source}: {key} has values that cannot be there "
                                f"({'non-finite points' if key.startswith('pts') else 'confidence < 1 or NaN'})")
    m = g["match_conf"].shape[0] if g["match_conf"].ndim == 1 else -1
    if g["xy_i"].shape != (m, 2) or g["xy_j"].shape != (m, 2) or g["match_conf"].shape != (m,):
        raise ArtefactError(f"{source}: inconsistent match arrays")
    if g["xy_i"].dtype.kind not in "iu" or g["xy_j"].dtype.kind not in "iu" or g["match_conf"].dtype.kind != "f":
        raise ArtefactError(f"{source}: matches must be integer pixels with float confidences")
    for key, (h, w) in (("xy_i", shape_i), ("xy_j", shape_j)):
        xy = g[key]
        if m and not ((xy >= 0).all() and (xy[:, 0] < w).all() and (xy[:, 1] < h).all()):
            raise ArtefactError(f"{source}: {key} has pixels outside the {w}x{h} image")
    if not np.isfinite(g["match_conf"]).all():
        raise ArtefactError(f"{source}: match_conf has non-finite values")


class ArtefactStore:
    """A folder of pair artefacts, ``root/<key[:2]>/<key>.npz``."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npz"

    def exists(self, key: str) -> bool:
        return self.path(key).is_file()

    def save(self, key: str, artefact: PairArtefact) -> Path:
        path = self.path(key)
        arrays = artefact.to_arrays()
        atomic_write_bytes(path, lambda f: np.savez(f, **arrays))
        return path

    def load(self, key: str) -> PairArtefact:
        """Load one artefact; raises :class:`ArtefactError` if it is corrupt, stale or implausible.

        Member sizes are checked against the shapes of the ``meta`` record before any array is read,
        so a damaged or hostile file costs no more memory than a genuine one.
        """
        path = self.path(key)
        if not path.is_file():
            raise FileNotFoundError(path)
        try:
            head = read_npz(path, lambda name: MAX_META_BYTES, names=["meta"])
            limits = member_limits(read_meta(head.get("meta"), str(path)))
            arrays = read_npz(path, lambda name: limits[name], names=list(limits))
        except NpzError as exc:
            raise ArtefactError(f"{path}: {exc}") from None
        return PairArtefact.from_arrays({**head, **arrays}, source=str(path))

    def load_valid(self, key: str, hash_i: str, hash_j: str, need_geometry: bool) -> PairArtefact | None:
        """The artefact for (i, j) oriented as asked, or ``None`` if it must be (re)computed.

        Corrupt or stale files are logged and treated as missing.
        """
        if not self.exists(key):
            return None
        try:
            art = self.load(key)
        except ArtefactError as exc:
            log.warning("recomputing pair: %s", exc)
            return None
        if {art.hash_i, art.hash_j} != {hash_i, hash_j}:
            log.warning("recomputing pair: %s belongs to other images", self.path(key))
            return None
        if need_geometry and not art.has_geometry:
            return None
        return art if art.hash_i == hash_i else art.swapped()

    def keys(self) -> list[str]:
        return sorted(p.stem for p in self.root.glob("*/*.npz"))
