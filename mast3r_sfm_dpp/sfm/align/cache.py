"""On-disk cache of aligned components: a rerun with the same inputs does not optimise again.

Key (:func:`component_key`): a hash of the package version, the alignment config (all fields but
``num_threads`` and ``device``, which change the result by round-off only), the content of every pair
of the component (names, image hashes, network shapes, partner stride and the bytes of every geometry
array, each pair taken in name order so that the order of the pairs does not matter; scores are not
part of it: they do not enter the alignment) and the metadata of its images (sizes, original sizes,
``to_orig``, known ``K``, colours, mask). Anything that changes the result changes the key, so entries are
never invalidated in place: a new key is a new file.

File: ``<folder>/<key>.npz`` (no pickles), written atomically, holding the cameras, intrinsics, dense
depths and confidences, sparse points with their observations, the edges and the stats, plus a digest
of all arrays. A file is never trusted: on reading, the format version, the key, the digest, the shapes
and the finiteness of the cameras are checked, and a file that fails any check is reported and
recomputed (then overwritten). It is read through the bounded reader of :mod:`mast3r_sfm_dpp.core.npz`
(no member may be larger than the file itself: the cache is written uncompressed), so a damaged or hostile
file costs no more memory than its size. Image colours are not stored: they come back from the image metadata
(which the key covers).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from mast3r_sfm_dpp.core import __version__
from mast3r_sfm_dpp.core.files import atomic_write_bytes
from mast3r_sfm_dpp.core.jsonsafe import json_safe
from mast3r_sfm_dpp.core.npz import archive_size_limit, meta_array, read_meta_array, read_npz
from mast3r_sfm_dpp.core.types import AlignedComponent, RegisteredImage, SparsePoints
from mast3r_sfm_dpp.sfm.align.config import AlignConfig
from mast3r_sfm_dpp.sfm.align.inputs import ImageMeta
from mast3r_sfm_dpp.sfm.pairwise.artefact import GEOMETRY_KEYS, PairArtefact

log = logging.getLogger(__name__)

FORMAT = "mast3r_sfm_dpp/align-cache"
VERSION = 1
_NOT_IN_KEY = ("num_threads", "device")
"""Config fields that do not change the result beyond round-off."""


def _hasher():
    return hashlib.blake2b(digest_size=20)


def _update_array(h, a: np.ndarray | None) -> None:
    if a is None:
        h.update(b"none")
        return
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.view(np.uint8).reshape(-1) if a.size else b"")


def pair_digest(art: PairArtefact) -> str:
    """Content hash of what the alignment reads from one pair (independent of its orientation)."""
    art = art if art.image_i <= art.image_j else art.swapped()
    h = _hasher()
    h.update(json.dumps([art.image_i, art.image_j, art.hash_i, art.hash_j, list(art.shape_i), list(art.shape_j),
                         int(art.partner_stride), art.has_geometry]).encode())
    for key in GEOMETRY_KEYS if art.has_geometry else ():
        _update_array(h, art.geometry[key])
    return h.hexdigest()


def _meta_digest(meta: ImageMeta | None, name: str) -> str:
    h = _hasher()
    h.update(name.encode())
    if meta is not None:
        h.update(json.dumps([list(meta.size), None if meta.orig_size is None else list(meta.orig_size)]).encode())
        for a in (meta.to_orig, meta.K, meta.colors):
            _update_array(h, None if a is None else np.asarray(a))
        if meta.mask is not None:  # only when set: keys without masks are those of earlier releases
            h.update(b"mask")
            _update_array(h, np.asarray(meta.mask, bool))
        for label, value in ((b"cam2world", meta.cam2world), (b"focal_prior", meta.focal_prior)):
            if value is not None:  # likewise
                h.update(label)
                _update_array(h, np.asarray(value, np.float64))
    return h.hexdigest()


def config_dict(cfg: AlignConfig) -> dict:
    """The config fields that enter the key."""
    return {k: v for k, v in sorted(asdict(cfg).items()) if k not in _NOT_IN_KEY}


def component_key(artefacts: Sequence[PairArtefact], images: Mapping[str, ImageMeta] | None,
                  cfg: AlignConfig) -> str:
    """The cache key of aligning ``artefacts`` with ``images`` and ``cfg`` (one pass over the pairs)."""
    digests, names = [], set()
    for k in range(len(artefacts)):
        art = artefacts[k]
        digests.append(pair_digest(art))
        names.update((art.image_i, art.image_j))
    h = _hasher()
    h.update(f"{FORMAT} v{VERSION} | package {__version__} | ".encode())
    h.update(json.dumps(config_dict(cfg), default=str).encode())
    for d in sorted(digests):
        h.update(d.encode())
    for name in sorted(names):
        h.update(_meta_digest((images or {}).get(name), name).encode())
    return h.hexdigest()


class CacheError(ValueError):
    """A cache file that cannot be used."""


def _payload(comp: AlignedComponent) -> dict[str, np.ndarray]:
    ims = comp.images
    nan3 = np.full((3, 3), np.nan)
    obs = comp.sparse.observations
    counts = np.array([len(o) for o in obs], np.int64)
    flat = np.array([t for o in obs for t in o], np.float64).reshape(-1, 3)
    return {
        "cam2world": np.stack([im.cam2world for im in ims]).astype(np.float64),
        "K": np.stack([im.K for im in ims]).astype(np.float64),
        "K_orig": np.stack([nan3 if im.K_orig is None else im.K_orig for im in ims]).astype(np.float64),
        "depth": np.concatenate([np.zeros(0, np.float32) if im.depth is None else im.depth.ravel() for im in ims])
        .astype(np.float32),
        "depth_conf": np.concatenate([np.zeros(0, np.float32) if im.depth_conf is None else im.depth_conf.ravel()
                                      for im in ims]).astype(np.float32),
        "sparse_xyz": np.asarray(comp.sparse.xyz, np.float32).reshape(-1, 3),
        "sparse_rgb": np.asarray(comp.sparse.rgb, np.uint8).reshape(-1, 3),
        "obs_start": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "obs": flat,
    }


def _digest(arrays: Mapping[str, np.ndarray]) -> str:
    h = _hasher()
    for key in sorted(arrays):
        h.update(key.encode())
        _update_array(h, arrays[key])
    return h.hexdigest()


class AlignCache:
    """A folder of cached component alignments (see the module docstring)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.hits = 0
        self.misses = 0

    def path(self, key: str) -> Path:
        return self.root / f"{key}.npz"

    def save(self, key: str, comp: AlignedComponent) -> Path:
        arrays = _payload(comp)
        meta = {
            "format": FORMAT, "version": VERSION, "key": key, "digest": _digest(arrays),
            "names": comp.names, "edges": [list(e) for e in comp.edges], "stats": json_safe(comp.stats),
            "sizes": [list(map(int, im.size)) for im in comp.images],
            "orig_sizes": [None if im.orig_size is None else list(map(int, im.orig_size)) for im in comp.images],
            "depth_shapes": [None if im.depth is None else list(im.depth.shape) for im in comp.images],
        }
        path = self.path(key)
        atomic_write_bytes(path, lambda f: np.savez(f, meta=meta_array(meta), **arrays))
        log.debug("alignment cached in %s", path)
        return path

    def load(self, key: str, images: Mapping[str, ImageMeta] | None = None) -> AlignedComponent | None:
        """The cached component of ``key``, or ``None`` when absent or unusable (reported, then recomputed)."""
        path = self.path(key)
        if not path.is_file():
            self.misses += 1
            return None
        try:
            comp = self._read(path, key, images)
        except (CacheError, OSError, ValueError, KeyError, TypeError, IndexError, MemoryError) as exc:
            log.warning("alignment cache %s unusable (%s): aligning again", path, exc)
            self.misses += 1
            return None
        self.hits += 1
        return comp

    def _read(self, path: Path, key: str, images: Mapping[str, ImageMeta] | None) -> AlignedComponent:
        arrays = read_npz(path, archive_size_limit(path))  # NpzError is a ValueError
        meta = read_meta_array(arrays.pop("meta", None))  # NpzError is a ValueError
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise CacheError(f"format {meta.get('format')} v{meta.get('version')}, expected {FORMAT} v{VERSION}")
        if meta.get("key") != key:
            raise CacheError("the file holds another key")
        if _digest(arrays) != meta.get("digest"):
            raise CacheError("content digest mismatch (truncated or edited file)")
        names = meta["names"]
        n = len(names)
        for name, shape in (("cam2world", (n, 4, 4)), ("K", (n, 3, 3)), ("K_orig", (n, 3, 3))):
            if arrays[name].shape != shape:
                raise CacheError(f"{name} has shape {arrays[name].shape}, expected {shape}")
        if not (np.isfinite(arrays["cam2world"]).all() and np.isfinite(arrays["K"]).all()):
            raise CacheError("non-finite cameras")
        shapes = meta["depth_shapes"]
        sizes = [0 if s is None else int(np.prod(s)) for s in shapes]
        if sum(sizes) != len(arrays["depth"]) or sum(sizes) != len(arrays["depth_conf"]):
            raise CacheError("depth maps do not match their shapes")
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        ims = []
        for k, name in enumerate(names):
            meta_k = (images or {}).get(name)
            depth = conf = None
            if shapes[k] is not None:
                depth = arrays["depth"][offsets[k]:offsets[k + 1]].reshape(shapes[k])
                conf = arrays["depth_conf"][offsets[k]:offsets[k + 1]].reshape(shapes[k])
            K_orig = arrays["K_orig"][k]
            ims.append(RegisteredImage(
                name=name, cam2world=arrays["cam2world"][k], K=arrays["K"][k], size=tuple(meta["sizes"][k]),
                K_orig=None if np.isnan(K_orig).all() else K_orig,
                orig_size=None if meta["orig_sizes"][k] is None else tuple(meta["orig_sizes"][k]),
                depth=depth, depth_conf=conf, colors=None if meta_k is None else meta_k.colors))
        start, obs = arrays["obs_start"], arrays["obs"]
        P = len(arrays["sparse_xyz"])
        if len(start) != P + 1 or start[-1] != len(obs) or len(arrays["sparse_rgb"]) != P:
            raise CacheError("sparse points do not match their observations")
        tuples = [(int(i), float(x), float(y)) for i, x, y in obs]
        observations = [tuples[start[p]:start[p + 1]] for p in range(P)]
        sparse = SparsePoints(xyz=arrays["sparse_xyz"], rgb=arrays["sparse_rgb"], observations=observations)
        stats = dict(meta["stats"], from_cache=True)
        return AlignedComponent(images=ims, sparse=sparse, edges=[tuple(e) for e in meta["edges"]], stats=stats)
